"""The paper's protocol on any dataset: a tuning grid on tuning seeds, then frozen evaluation.

:func:`run_protocol` runs it end to end on a dataset folder (``torchrl_tdqc.data.save_dataset``
format: MetaWorld rollouts, a VLA's imported rollouts, or synthetic episodes) and returns a
:class:`ProtocolResult`; :mod:`torchrl_tdqc.experiment.report` turns its evaluation results into tables.
Its steps are plain functions of (dataset, method, hyperparameters, seed) jobs:

1. :func:`tuning_jobs`: every learned method x every grid point x every tuning seed
   (val-seen numbers only);
2. :func:`select_hparams`: per method, the grid point with the best mean val-seen
   selection metric over the tuning seeds (Brier at stop time, lower; ROC-AUC for SAFE-MLP,
   higher); ties go to the first grid point;
3. :func:`eval_jobs`: every method x every evaluation seed with its frozen
   hyperparameters, plus the failed-episode ablation's variants.
"""
from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from torchrl_tdqc.experiment.jobs import Job, JobResult, failed_fraction_variant, run_job
from torchrl_tdqc.experiment.launchers import Launcher, LocalLauncher
from torchrl_tdqc.experiment.methods import Method, check_methods, selection_metric

__all__ = ["ProtocolResult", "run_protocol", "grid_points", "tuning_jobs", "select_hparams", "eval_jobs", "longest_first"]


def grid_points(grid: Mapping[str, Sequence[Any]] | None) -> list[dict[str, Any]]:
    """The product of a ``{name: [values]}`` grid, in order (``[{}]`` for an empty grid).

    Examples:
        >>> grid_points({"lr": [1e-3, 3e-3], "batch_episodes": [32]})
        [{'lr': 0.001, 'batch_episodes': 32}, {'lr': 0.003, 'batch_episodes': 32}]
    """
    if not grid:
        return [{}]
    names = list(grid)
    for name in names:
        if isinstance(grid[name], (str, bytes)) or not isinstance(grid[name], Sequence) or not grid[name]:
            raise ValueError(f"tuning.grid.{name}={grid[name]!r}; expected a non-empty list of values")
    return [dict(zip(names, values)) for values in itertools.product(*(list(grid[n]) for n in names))]


def tuning_jobs(
    specs: Sequence[Method], seeds: Sequence[int], grid: Mapping[str, Sequence[Any]] | None, **common: Any
) -> list[Job]:
    """Jobs of the tuning phase: learned methods only, one per (seed, method, grid point).

    A method whose ``hparams_from`` source is also listed is not tuned: it reuses the source's choice.
    """
    points = grid_points(grid)
    names = {s.name for s in specs}
    return [
        Job(phase="tune", seed=int(seed), method=spec, hparams=dict(point), **common)
        for seed in seeds
        for spec in specs
        if spec.trained and spec.hparams_from not in names
        for point in points
    ]


def select_hparams(
    specs: Sequence[Method], results: Sequence[JobResult], default: Mapping[str, Any],
    select_by: str | None = None,
) -> tuple[dict[str, dict[str, Any]], list[dict[str, Any]]]:
    """Frozen hyperparameters per method, and the tuning table (every grid point's mean score).

    Methods without tuning results (untrained ones, or tuning disabled) get ``default`` for
    learned methods and ``{}`` otherwise. ``select_by`` (``train.select_by``) replaces each
    method's own metric, as it does for early stopping (``"brier"`` only for methods with a Brier).
    """
    chosen: dict[str, dict[str, Any]] = {}
    table: list[dict[str, Any]] = []
    names = {s.name for s in specs}
    for spec in sorted(specs, key=lambda s: s.hparams_from in names):
        if not spec.trained:
            chosen[spec.name] = {}
            continue
        if spec.hparams_from in names:
            chosen[spec.name] = dict(chosen[spec.hparams_from])
            continue
        rows = [r for r in results if r.method == spec.name]
        if not rows:
            chosen[spec.name] = dict(default)
            continue
        metric = selection_metric(spec, select_by)
        points: list[dict[str, Any]] = []
        for r in rows:
            if r.hparams not in points:
                points.append(r.hparams)
        means = []
        for point in points:
            values = [metric.of(r.splits["val_seen"]) for r in rows if r.hparams == point]
            finite = [v for v in values if not math.isnan(v)]
            means.append(float(np.mean(finite)) if finite else math.nan)
            table.append({"method": spec.name, "hparams": dict(point), "metric": f"val_seen {metric.key}",
                          "mean": means[-1], "seeds": [int(r.seed) for r in rows if r.hparams == point]})
        best = metric.best(means)
        chosen[spec.name] = dict(points[best if best is not None else 0])
    return {spec.name: chosen[spec.name] for spec in specs}, table


def eval_jobs(
    specs: Sequence[Method],
    seeds: Sequence[int],
    hparams: Mapping[str, Mapping[str, Any]],
    *,
    failed_fractions: Sequence[float] = (1.0,),
    failed_methods: Sequence[str] = (),
    **common: Any,
) -> list[Job]:
    """Jobs of the evaluation phase, seed-major; ablation variants after the main jobs of a seed."""
    jobs = []
    for seed in seeds:
        for spec in specs:
            jobs.append(Job(phase="eval", seed=int(seed), method=spec, hparams=dict(hparams[spec.name]), **common))
        for fraction in failed_fractions:
            if float(fraction) >= 1.0:
                continue
            for spec in specs:
                if spec.name in failed_methods:
                    jobs.append(
                        Job(phase="eval", seed=int(seed), method=spec, hparams=dict(hparams[spec.name]),
                            failed_fraction=float(fraction), variant=failed_fraction_variant(fraction), **common)
                    )
    return jobs


def longest_first(jobs: Sequence[Job]) -> list[int]:
    """The order in which a pool should start ``jobs``: the costliest methods first
    (:attr:`~torchrl_tdqc.experiment.methods.Method.relative_cost`).

    Started in list order, the last seed's GRU jobs run alone at the end while the other
    workers idle; started longest first, the cheap jobs fill the tail. Only the start order
    changes: every job is a pure function of itself, so the numbers are the same.

    Examples:
        >>> from torchrl_tdqc.experiment.jobs import Job
        >>> jobs = [Job(phase="eval", seed=1, method=m, hparams={}, dataset="d", split={}, train={}, evaluation={})
        ...         for m in ("constant", "SAFE-MLP-TDQC", "RNN-TDQC", "SAFE-RNN")]
        >>> longest_first(jobs)
        [2, 3, 1, 0]
    """
    return sorted(range(len(jobs)), key=lambda i: -float(jobs[i].method.relative_cost))


def _map_longest_first(launcher: Launcher, jobs: Sequence[Job], *, desc: str) -> list[JobResult]:
    """``launcher.map(run_job, jobs)`` started longest first on a pool; results in ``jobs``' order."""
    if launcher.in_process:
        return launcher.map(run_job, jobs, desc=desc)
    order = longest_first(jobs)
    results: list[Any] = [None] * len(jobs)
    for index, result in zip(order, launcher.map(run_job, [jobs[i] for i in order], desc=desc)):
        results[index] = result
    return results


@dataclass
class ProtocolResult:
    """What :func:`run_protocol` returns.

    Attributes:
        hparams: ``{method: frozen hyperparameters}`` chosen on the tuning seeds.
        tuning_table: every grid point's mean selection metric (:func:`select_hparams`).
        tune_results: the tuning jobs' results (val-seen only).
        eval_results: the evaluation jobs' results (:func:`~torchrl_tdqc.experiment.jobs.run_job`).
    """

    hparams: dict[str, dict[str, Any]]
    tuning_table: list[dict[str, Any]] = field(default_factory=list)
    tune_results: list[JobResult] = field(default_factory=list)
    eval_results: list[JobResult] = field(default_factory=list)


def run_protocol(
    specs: Sequence[Method],
    dataset: str,
    *,
    tuning_seeds: Sequence[int],
    eval_seeds: Sequence[int],
    split: Mapping[str, float],
    train: Mapping[str, Any],
    evaluation: Mapping[str, Any],
    grid: Mapping[str, Sequence[Any]] | None = None,
    cross_datasets: Mapping[str, str] | None = None,
    failed_fractions: Sequence[float] = (1.0,),
    failed_methods: Sequence[str] = (),
    launcher: Launcher | None = None,
    progress: bool = False,
) -> ProtocolResult:
    """Tunes every learned method on the tuning seeds, freezes it, evaluates every method on the evaluation seeds.

    Args:
        specs: the methods: :class:`~torchrl_tdqc.experiment.methods.Method` objects, the registry's
            (:func:`~torchrl_tdqc.experiment.methods.resolve_methods`) or a user's own; each job carries its
            method object, so a method need not be in the registry.
        dataset: a dataset folder; check it first with :func:`torchrl_tdqc.experiment.inputs.check_dataset`
            and :func:`~torchrl_tdqc.experiment.inputs.check_protocol`.

    Keyword Args:
        tuning_seeds, eval_seeds: disjoint split seeds (empty ``tuning_seeds``: no tuning,
            every learned method uses ``train["lr"]``).
        split: ``split_by_task`` keyword arguments (``unseen_fraction``, ``train_fraction``).
        train: training settings (``epochs``, ``patience``, ``batch_episodes``, ``lr``,
            ``weight_decay``, ``target_update_interval``, ``grad_clip``, ``class_weights``,
            ``select_by``, ``task_input``, ``model`` sizes).
        evaluation: ``quantiles``, ``ece_bins``, ``alphas``, ``fit_fraction``, ``example_alpha``,
            ``conventions``, ``reference_folds`` (the first-step references' folds, default ``"stratified"``).
        grid: the tuning grid ``{setting: [values]}`` (``None``: no tuning).
        cross_datasets: ``{suite: folder}`` evaluated whole as extra unseen sets.
        failed_fractions, failed_methods: the failed-episode ablation's variants.
        launcher: where the jobs run (default: one after the other in this process).
        progress: per-epoch bars inside in-process jobs.

    Raises:
        ValueError: before any job starts, naming a method that is not a
            :class:`~torchrl_tdqc.experiment.methods.Method`, is listed twice, or (a pool or Ray launcher) does not pickle.

    Examples:
        >>> import tempfile
        >>> from torchrl_tdqc.data import save_dataset
        >>> from torchrl_tdqc.data.synthetic import HiddenProgressTask
        >>> from torchrl_tdqc.experiment.methods import resolve_methods
        >>> folder = save_dataset(HiddenProgressTask(num_tasks=4).sample(80, seed=0), tempfile.mkdtemp() + "/d", {})
        >>> result = run_protocol(
        ...     resolve_methods(["constant", "RNN-TDQC"]), str(folder), tuning_seeds=[0], eval_seeds=[1],
        ...     split={"unseen_fraction": 0.25, "train_fraction": 0.6}, grid={"lr": [1e-3]},
        ...     train={"epochs": 1, "patience": 1, "batch_episodes": 16, "lr": 1e-3, "weight_decay": 0.0,
        ...            "target_update_interval": 2, "model": {"rnn_hidden": 8, "head_hidden": 8}},
        ...     evaluation={"quantiles": [0.0, 1.0], "alphas": [0.3]})
        >>> result.hparams, [r.method for r in result.eval_results]
        ({'constant': {}, 'RNN-TDQC': {'lr': 0.001}}, ['constant', 'RNN-TDQC'])
    """
    launcher = launcher if launcher is not None else LocalLauncher(progress=False)
    specs = list(specs)
    check_methods(specs, in_process=launcher.in_process)
    common = dict(
        dataset=str(dataset),
        cross_datasets=dict(cross_datasets or {}),
        split=dict(split),
        train=dict(train),
        evaluation=dict(evaluation),
        progress=bool(progress) and launcher.in_process,
    )
    tune_results = []
    if grid is not None and len(tuning_seeds):
        tune_results = _map_longest_first(launcher, tuning_jobs(specs, tuning_seeds, grid, **common), desc="tuning")
    hparams, table = select_hparams(specs, tune_results, default={"lr": float(train["lr"])},
                                    select_by=train.get("select_by"))
    jobs = eval_jobs(specs, eval_seeds, hparams, failed_fractions=failed_fractions, failed_methods=failed_methods,
                     **common)
    results = _map_longest_first(launcher, jobs, desc="evaluation")
    return ProtocolResult(hparams=hparams, tuning_table=table, tune_results=tune_results, eval_results=results)
