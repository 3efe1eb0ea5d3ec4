"""One (seed, method) job of the calibration experiment: split, fit, evaluate.

A :class:`Job` is a plain, picklable description; :func:`run_job` is a pure function of it
(it seeds torch from the job and uses one thread), so the local and the Ray launcher give
the same numbers. It returns a :class:`JobResult` with every number of the job, which the
driver aggregates (:mod:`torchrl_tdqc.experiment.report`), logs, and serialises once at the end
(:func:`torchrl_tdqc.experiment.report.write_json`).

The steps follow the paper's protocol (its section 6 and appendix; the protocol is laid out
in the documentation's Architecture page and :mod:`torchrl_tdqc.experiment.protocol`):

1. ``split_by_task(dataset, seed)``: seen/unseen tasks, train/val-seen episodes, the same
   split for every method of a seed; optionally keep only a fraction of the failed
   training episodes (the failed-episode ablation);
2. fit the method on the training episodes only (:meth:`~torchrl_tdqc.experiment.methods.Method.fit`;
   constant: the train success rate; static scorers: an isotonic map; learned: its loss,
   early-stopped on the val-seen Brier at stop time, or val-seen ROC-AUC for SAFE-MLP which
   has no probability);
3. evaluate on val-seen, unseen and any cross-suite dataset; in the evaluation phase, fit
   the functional conformal band on the val-seen successes and measure TPR/FPR on unseen.
"""
from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_tdqc.conformal import FIT_FRACTION
from torchrl_tdqc.data import keep_failed_fraction, load_dataset, split_by_task, to_padded_episodes
from torchrl_tdqc.experiment.evaluation import (
    ConformalResult,
    conformal_metrics,
    evaluation_conventions,
    split_arrays,
    split_metrics,
)
from torchrl_tdqc.experiment.methods import FitContext, Method, Scorer, Scores, resolve_methods
from torchrl_tdqc.metrics import task_min_lengths

__all__ = ["SplitName", "failed_fraction_variant", "Job", "JobResult", "run_job", "job_seed", "dataset_cache_clear"]

_CONTRACT_KEYS = (
    "episode",
    "task_id",
    "is_init",
    "success",
    ("next", "reward"),
    ("next", "done"),
    ("next", "terminated"),
    ("next", "truncated"),
)
_DATASETS: dict[str, TensorDictBase] = {}
_MIN_LENGTHS: dict[str, dict] = {}


@dataclass(frozen=True, kw_only=True)
class SplitName:
    """The name of an evaluated set: val-seen, unseen, or another suite's dataset (evaluated whole).

    Its string is the key of :attr:`JobResult.splits`, ``results.json`` and the tables
    (``"val_seen"``, ``"unseen"``, ``"cross:<suite>"``); :meth:`parse` reads one back, so no
    caller builds or splits the ``"cross:"`` prefix itself.

    Attributes:
        kind: ``"val_seen"``, ``"unseen"`` or ``"cross"``.
        suite: the other suite's name (``kind="cross"`` only).

    Examples:
        >>> str(SplitName(kind="cross", suite="mt5x")), SplitName.parse("cross:mt5x").suite
        ('cross:mt5x', 'mt5x')
        >>> SplitName.parse("unseen").other_suite, SplitName.parse("cross:mt5x").other_suite
        (False, True)
        >>> SplitName.parse("cross")
        Traceback (most recent call last):
        ...
        ValueError: split name 'cross'; expected 'val_seen', 'unseen' or 'cross:<suite>'
    """

    kind: Literal["val_seen", "unseen", "cross"]
    suite: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("val_seen", "unseen", "cross"):
            raise ValueError(f"SplitName: kind={self.kind!r}; expected 'val_seen', 'unseen' or 'cross'")
        # a suite exactly for "cross": a cross set without one would print as "cross:None"
        if (self.kind == "cross") != (isinstance(self.suite, str) and self.suite != ""):
            raise ValueError(f"SplitName: kind={self.kind!r}, suite={self.suite!r}; expected a suite name "
                             "with kind='cross' and none with the others")

    def __str__(self) -> str:
        return f"cross:{self.suite}" if self.kind == "cross" else self.kind

    @classmethod
    def parse(cls, name: str) -> SplitName:
        """The :class:`SplitName` whose string is ``name`` (``str(SplitName.parse(name)) == name``).

        Raises:
            ValueError: ``name`` is none of ``"val_seen"``, ``"unseen"``, ``"cross:<suite>"``.
        """
        kind, colon, suite = name.partition(":") if isinstance(name, str) else ("", "", "")
        if (kind in ("val_seen", "unseen") and not colon) or (kind == "cross" and suite):
            return cls(kind=kind, suite=suite or None)
        raise ValueError(f"split name {name!r}; expected 'val_seen', 'unseen' or 'cross:<suite>'")

    @property
    def other_suite(self) -> bool:
        """Whether it is another suite's set: its task ids name other tasks, so no seen task's
        fit, rate or minimum length applies to them."""
        return self.kind == "cross"


def failed_fraction_variant(fraction: float) -> str | None:
    """The :attr:`Job.variant` of the failed-episode ablation that keeps ``fraction`` of the failed
    training episodes; ``None`` at 1.0 (every failed episode kept: the main experiment).

    The protocol names its jobs and the report finds their results by this one string.

    Examples:
        >>> failed_fraction_variant(0.3), failed_fraction_variant(1.0)
        ('failed_fraction=0.3', None)
    """
    return None if float(fraction) >= 1.0 else f"failed_fraction={float(fraction):g}"


@dataclass(frozen=True)
class Job:
    """A (seed, method, hyperparameters) job.

    Attributes:
        phase: ``"tune"`` (val-seen numbers only, for hyperparameter selection) or ``"eval"``.
        seed: the split seed (also seeds the network initialisation and batch sampling).
        method: the :class:`~torchrl_tdqc.experiment.methods.Method` itself (a registry name is resolved to
            its :class:`~torchrl_tdqc.experiment.methods.MethodSpec`); it travels with the job to a worker.
        hparams: the method's hyperparameters (``lr``, ...); empty for untrained methods.
        dataset: path of the dataset (``torchrl_tdqc.data.save_dataset`` format).
        cross_datasets: ``{suite: path}`` of datasets evaluated whole as extra unseen sets.
        split: ``split_by_task`` keyword arguments (``unseen_fraction``, ``train_fraction``).
        train: training settings (epochs, patience, batch size, model sizes, optimiser).
        evaluation: quantiles, ECE bins, conformal alphas, conventions, the first-step references' folds
            (``reference_folds``: ``"stratified"``, the default, or ``"unstratified"``).
        failed_fraction: share of the failed training episodes kept (1.0: all).
        variant: name of the ablation variant (``None``: the main experiment; the failed-episode
            ablation's: :func:`failed_fraction_variant`).
        progress: show an epoch bar.
    """

    phase: str
    seed: int
    method: Method
    hparams: dict[str, Any]
    dataset: str
    split: dict[str, float]
    train: dict[str, Any]
    evaluation: dict[str, Any]
    cross_datasets: dict[str, str] = field(default_factory=dict)
    failed_fraction: float = 1.0
    variant: str | None = None
    progress: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.method, str):
            object.__setattr__(self, "method", resolve_methods([self.method])[0])

    @property
    def label(self) -> str:
        hp = ",".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in sorted(self.hparams.items()))
        extra = f" [{self.variant}]" if self.variant else ""
        return f"{self.method.name}{' ' + hp if hp else ''}{extra}"


@dataclass
class JobResult:
    """What one (seed, method) job measured.

    Attributes:
        phase, seed, hparams, variant, failed_fraction: the :class:`Job`'s.
        method: the job's method's name.
        seen_tasks, unseen_tasks: the split's task ids.
        num_train_episodes: training episodes (after the failed-episode ablation's cut).
        train_success_rate: their success rate.
        splits: ``{split: metrics}``: :func:`~torchrl_tdqc.experiment.evaluation.split_metrics` of
            ``"val_seen"``, and in the evaluation phase ``"unseen"`` and ``"cross:<suite>"``.
        training: the fit's summary (learned methods: per-epoch ``history``, ``best_epoch``,
            ``epochs_run``, ``selected_by``, ``best_val``; others what they fitted).
        conformal: ``{split: ConformalResult}`` of the functional band on every split but
            val-seen (main evaluation jobs only).
        seconds: wall time of the job.
    """

    phase: str
    seed: int
    method: str
    hparams: dict[str, Any]
    variant: str | None
    failed_fraction: float
    seen_tasks: list[int]
    unseen_tasks: list[int]
    num_train_episodes: int
    train_success_rate: float
    splits: dict[str, dict[str, Any]]
    training: dict[str, Any]
    conformal: dict[str, ConformalResult] = field(default_factory=dict)
    seconds: float = 0.0


def dataset_cache_clear() -> None:
    """Forgets the datasets this process has loaded."""
    _DATASETS.clear()
    _MIN_LENGTHS.clear()


def _dataset(path: str) -> TensorDictBase:
    # validated once by the driver before any job starts
    if path not in _DATASETS:
        _DATASETS[path] = load_dataset(path, validate=False)[0]
    return _DATASETS[path]


def _dataset_min_lengths(path: str) -> dict:
    """SAFE's T_k: each task's shortest rollout over the whole dataset, before the split (once per dataset)."""
    if path not in _MIN_LENGTHS:
        every = split_arrays(to_padded_episodes(_dataset(path).select(*_CONTRACT_KEYS).to_tensordict()))
        _MIN_LENGTHS[path] = task_min_lengths(every["mask"], every["task_id"])
    return _MIN_LENGTHS[path]


def _padded(td: TensorDictBase, method: Method) -> TensorDictBase:
    """``[B, T]`` episodes with the contract's keys and the method's
    :attr:`~torchrl_tdqc.experiment.methods.Method.signal_keys`."""
    return to_padded_episodes(td.select(*_CONTRACT_KEYS, *method.signal_keys).to_tensordict())


def job_seed(seed: int, method: str) -> int:
    """The torch seed of a job: a stable function of (split seed, method), shared by its grid points."""
    return zlib.crc32(f"{seed}/{method}".encode()) & 0x7FFFFFFF


def _task_min_length(name: str, min_length: dict[int, int] | None) -> dict[int, int] | None:
    """The per-task minimum lengths a set is read at: this suite's, or (another suite) its own."""
    return None if SplitName.parse(name).other_suite else min_length


def _score_sets(method: Method, scorer: Scorer, sets: dict) -> dict[str, Scores]:
    """``{set name: scorer's Scores}``, each checked: ``[B, T]`` arrays, a probability where the
    method has a Brier. A user's method that returns anything else is named here, not deep in a metric."""
    out = {}
    for name, (padded, _) in sets.items():
        scores = scorer(padded, other_suite=SplitName.parse(name).other_suite)
        shape = tuple(padded.batch_size)
        if not isinstance(scores, Scores):
            raise ValueError(f"method {method.name!r}: its scorer returned a {type(scores).__name__} on {name}; "
                             "expected torchrl_tdqc.experiment.methods.Scores(success_prob, failure_score)")
        if scores.success_prob is None and method.has_brier:
            raise ValueError(f"method {method.name!r}: success_prob is None on {name}, but has_brier=True "
                             "(set has_brier = False for a method without a probability)")
        for what in ("success_prob", "failure_score"):
            value = getattr(scores, what)
            if value is not None and np.shape(value) != shape:
                raise ValueError(f"method {method.name!r}: {what} has shape {tuple(np.shape(value))} on {name}; "
                                 f"expected [B, T] = {list(shape)}, one value per episode and step")
        out[name] = scores
    return out


def run_job(job: Job) -> JobResult:
    """Runs one job: split, fit on the training episodes, evaluate; see :class:`JobResult`."""
    start = time.perf_counter()
    torch.set_num_threads(1)
    method = job.method
    network_seed = job_seed(job.seed, method.network_from or method.name)
    torch.manual_seed(network_seed)
    quantiles = [float(q) for q in job.evaluation["quantiles"]]
    ece_bins = int(job.evaluation.get("ece_bins", 12))

    split = split_by_task(_dataset(job.dataset), job.seed, **job.split)
    train_td = split.train
    if job.failed_fraction < 1.0:
        train_td = keep_failed_fraction(train_td, job.failed_fraction, seed=job.seed)
    # the one-hot spans every task id of the dataset, so seen and unseen tasks get distinct entries
    num_tasks = int(_dataset(job.dataset).get("task_id").max()) + 1 if job.train.get("task_input") else 0
    train, val = _padded(train_td, method), _padded(split.val_seen, method)
    val_arrays = split_arrays(val)
    conventions = evaluation_conventions(job.evaluation.get("conventions"))
    min_length = _dataset_min_lengths(job.dataset) if conventions["task_min_length"] == "dataset" else None
    # the seen-train per-task rates; unseen tasks are not in them (their skill uses the oracle rate)
    train_labels, train_tasks = train.get("success")[:, 0].reshape(-1).float(), train.get("task_id")[:, 0].reshape(-1)
    seen_rates = {int(k): float(train_labels[train_tasks == k].mean()) for k in torch.unique(train_tasks).tolist()}

    context = FitContext(
        seed=int(job.seed), network_seed=network_seed, hparams=dict(job.hparams), settings=dict(job.train),
        evaluation=dict(job.evaluation), val=val, val_arrays=val_arrays, num_tasks=num_tasks, seen_rates=seen_rates,
        min_length=min_length, time_index=conventions["time_index"], progress=job.progress,
        desc=f"seed {job.seed} {job.label}",
    )
    scorer = method.fit(train, context)
    training: dict[str, Any] = dict(getattr(scorer, "summary", None) or {})

    sets = {"val_seen": (val, val_arrays)}
    if job.phase == "eval":
        unseen = _padded(split.unseen, method)
        sets["unseen"] = (unseen, split_arrays(unseen))
        for suite, path in sorted(job.cross_datasets.items()):
            cross = _padded(_dataset(path), method)
            sets[str(SplitName(kind="cross", suite=suite))] = (cross, split_arrays(cross))

    scored = _score_sets(method, scorer, sets)
    splits = {
        name: split_metrics(scored[name].success_prob, scored[name].failure_score, arrays, quantiles=quantiles,
                            ece_bins=ece_bins, base_rate=seen_rates if name == "val_seen" else None,
                            task_min_length=_task_min_length(name, min_length),
                            time_index=conventions["time_index"])
        for name, (_, arrays) in sets.items()
    }
    result = JobResult(
        phase=job.phase, seed=int(job.seed), method=method.name, hparams=dict(job.hparams), variant=job.variant,
        failed_fraction=float(job.failed_fraction), seen_tasks=[int(k) for k in split.seen_tasks],
        unseen_tasks=[int(k) for k in split.unseen_tasks], num_train_episodes=int(train.batch_size[0]),
        train_success_rate=float(train.get("success")[:, 0].float().mean()), splits=splits, training=training,
    )
    if job.phase == "eval" and job.variant is None:
        for name in [n for n in sets if n != "val_seen"]:
            result.conformal[name] = conformal_metrics(
                scored["val_seen"].failure_score, val_arrays, scored[name].failure_score, sets[name][1],
                alphas=[float(a) for a in job.evaluation["alphas"]],
                fit_fraction=float(job.evaluation.get("fit_fraction", FIT_FRACTION)), seed=job.seed,
                example_alpha=float(job.evaluation.get("example_alpha", 0.1)),
                horizon=conventions["detection_horizon"],
                test_task_min_length=_task_min_length(name, min_length),
            )
    result.seconds = time.perf_counter() - start
    return result
