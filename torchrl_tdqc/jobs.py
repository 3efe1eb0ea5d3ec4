"""One (seed, method) job of the calibration experiment: split, fit, evaluate.

A :class:`Job` is a plain, picklable description; :func:`run_job` is a pure function of it
(it seeds torch from the job and uses one thread), so the local and the Ray launcher give
the same numbers. It returns a :class:`JobResult` with every number of the job, which the
driver aggregates (:mod:`torchrl_tdqc.report`), logs, and serialises once at the end
(:func:`torchrl_tdqc.report.write_json`).

The steps follow the paper's protocol (its section 6 and appendix; the protocol is laid out
in the documentation's Architecture page and :mod:`torchrl_tdqc.protocol`):

1. ``split_by_task(dataset, seed)``: seen/unseen tasks, train/val-seen episodes, the same
   split for every method of a seed; optionally keep only a fraction of the failed
   training episodes (the failed-episode ablation);
2. fit the method on the training episodes only (constant: the train success rate; static
   scorers: an isotonic map; learned: its loss, early-stopped on the val-seen Brier at
   stop time, or val-seen ROC-AUC for SAFE-MLP which has no probability);
3. evaluate on val-seen, unseen and any cross-suite dataset; in the evaluation phase, fit
   the functional conformal band on the val-seen successes and measure TPR/FPR on unseen.
"""
from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_tdqc.data import keep_failed_fraction, load_dataset, split_by_task, to_padded_episodes
from torchrl_tdqc.evaluation import (
    ConformalResult,
    conformal_metrics,
    cumulative_score,
    evaluation_conventions,
    split_arrays,
    split_metrics,
)
from torchrl_tdqc.methods import METHODS, MethodSpec
from torchrl_tdqc.metrics import task_min_lengths
from torchrl_tdqc.metrics.indexing import time_indices
from torchrl_tdqc.reference import (
    fit_first_step_reference,
    fit_pooled_first_step_reference,
    fit_task_rate_reference,
    reference_folds,
)
from torchrl_tdqc.task_level import (
    cross_fitted_task_levels,
    online_task_levels,
    shift_to_task_levels,
    task_level_shifts,
)
from torchrl_tdqc.training import fit_learned, predict_padded

__all__ = ["Job", "JobResult", "run_job", "job_seed", "dataset_cache_clear"]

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


@dataclass(frozen=True)
class Job:
    """A (seed, method, hyperparameters) job.

    Attributes:
        phase: ``"tune"`` (val-seen numbers only, for hyperparameter selection) or ``"eval"``.
        seed: the split seed (also seeds the network initialisation and batch sampling).
        method: a registry name of :data:`~torchrl_tdqc.methods.METHODS`.
        hparams: the method's hyperparameters (``lr``, ...); empty for untrained methods.
        dataset: path of the dataset (``torchrl_tdqc.data.save_dataset`` format).
        cross_datasets: ``{suite: path}`` of datasets evaluated whole as extra unseen sets.
        split: ``split_by_task`` keyword arguments (``unseen_fraction``, ``train_fraction``).
        train: training settings (epochs, patience, batch size, model sizes, optimiser).
        evaluation: quantiles, ECE bins, conformal alphas, conventions, the first-step references' folds
            (``reference_folds``: ``"stratified"``, the default, or ``"unstratified"``).
        failed_fraction: share of the failed training episodes kept (1.0: all).
        variant: name of the ablation variant (``None``: the main experiment).
        progress: show an epoch bar.
    """

    phase: str
    seed: int
    method: str
    hparams: dict[str, Any]
    dataset: str
    split: dict[str, float]
    train: dict[str, Any]
    evaluation: dict[str, Any]
    cross_datasets: dict[str, str] = field(default_factory=dict)
    failed_fraction: float = 1.0
    variant: str | None = None
    progress: bool = False

    @property
    def label(self) -> str:
        hp = ",".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in sorted(self.hparams.items()))
        extra = f" [{self.variant}]" if self.variant else ""
        return f"{self.method}{' ' + hp if hp else ''}{extra}"


@dataclass
class JobResult:
    """What one (seed, method) job measured.

    Attributes:
        phase, seed, method, hparams, variant, failed_fraction: the :class:`Job`'s.
        seen_tasks, unseen_tasks: the split's task ids.
        num_train_episodes: training episodes (after the failed-episode ablation's cut).
        train_success_rate: their success rate.
        splits: ``{split: metrics}``: :func:`~torchrl_tdqc.evaluation.split_metrics` of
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


def _keys_for(spec: MethodSpec) -> list:
    return list(_CONTRACT_KEYS) + list(spec.signal_keys)


def _padded(td: TensorDictBase, spec: MethodSpec, num_tasks: int = 0, other_suite: bool = False) -> TensorDictBase:
    """``[B, T]`` episodes with the method's keys; with ``num_tasks`` > 0 a learned method's input
    gains the task one-hot (flattened input, then ``num_tasks`` entries): the task a monitor is
    asked about is known at deployment, and the predictors otherwise share one model across tasks.
    Another suite's ids mean other tasks: its episodes get an all-zero one-hot."""
    padded = to_padded_episodes(td.select(*_keys_for(spec)).to_tensordict())
    if num_tasks and spec.trained:
        x = padded.get(spec.in_key)
        onehot = torch.nn.functional.one_hot(padded.get("task_id").clamp(0, num_tasks - 1), num_tasks).to(x.dtype)
        if other_suite:
            onehot = torch.zeros_like(onehot)
        padded.set(spec.in_key, torch.cat([x.flatten(2), onehot], dim=-1))
    return padded


def job_seed(seed: int, method: str) -> int:
    """The torch seed of a job: a stable function of (split seed, method), shared by its grid points."""
    return zlib.crc32(f"{seed}/{method}".encode()) & 0x7FFFFFFF


class _Scored:
    """A fitted method's outputs on a split: ``success_prob`` (or None) and ``failure_score``, ``[B, T]`` numpy."""

    def __init__(self, success_prob: np.ndarray | None, failure_score: np.ndarray) -> None:
        self.success_prob = success_prob
        self.failure_score = failure_score


def _fit_untrained(spec: MethodSpec, train: TensorDictBase):
    """The constant predictor or a static scorer, fitted on the training episodes."""
    if spec.family == "constant":
        labels = train.get("success")[:, 0].reshape(-1)
        rate = float(labels.float().mean())

        def score(padded: TensorDictBase, *, other_suite: bool = False) -> _Scored:
            shape = padded.batch_size
            return _Scored(np.full(tuple(shape), rate), np.full(tuple(shape), 1.0 - rate))

        return score, {"train_success_rate": rate}
    from torchrl_tdqc.modules import StaticSuccessScorer

    scorer = StaticSuccessScorer(kind=spec.static_kind).fit(train)

    @torch.no_grad()
    def score(padded: TensorDictBase, *, other_suite: bool = False) -> _Scored:
        out = scorer(padded.clone(False))
        # ROC-AUC and bands use the raw uncertainty (higher = more likely to fail, as in the
        # paper); the Brier uses the fitted monotone map to P(success).
        return _Scored(
            out.get("state_value").squeeze(-1).double().numpy(), out.get("uncertainty_score").double().numpy()
        )

    return score, {}


def _fit_reference(spec: MethodSpec, train: TensorDictBase, seed: int, folds: str):
    """A reference fitted on the training episodes (see :mod:`torchrl_tdqc.reference`): the
    first-step classifiers, one per task (a task without training episodes cross-validated on
    ``folds``) or one across the training tasks, or the task-rate line across tasks."""
    if spec.reference_model == "task_rate":
        predict = fit_task_rate_reference(spec.in_key, train)
        what = f"a line across the training tasks from their mean early {spec.in_key} to their rate"
    elif spec.reference_pooled:
        predict = fit_pooled_first_step_reference(spec.reference_model, spec.in_key, train, seed=seed)
        what = f"{spec.reference_model} on step-0 {spec.in_key}, one classifier across the training tasks"
    else:
        predict = fit_first_step_reference(spec.reference_model, spec.in_key, train, seed=seed, folds=folds)
        what = f"{spec.reference_model} on step-0 {spec.in_key}, one classifier per task ({folds} folds)"

    def score(padded: TensorDictBase, *, other_suite: bool = False) -> _Scored:
        prob = predict(padded, other_suite=other_suite)
        return _Scored(prob, 1.0 - prob)

    return score, {"reference": what}


def _learned_scorer(spec: MethodSpec, predictor: torch.nn.Module):
    def score(padded: TensorDictBase, *, other_suite: bool = False) -> _Scored:
        # another suite's episodes already read an all-zero task one-hot (see _padded)
        value = predict_padded(predictor, padded)
        if spec.has_brier:
            prob = value.double().numpy()
            return _Scored(prob, 1.0 - prob)
        return _Scored(None, cumulative_score(value, padded).double().numpy())

    return score


def _other_suite(name: str) -> bool:
    """Whether an evaluated set is another suite's (``"cross:<suite>"``): its task ids name other
    tasks, so no seen task's fit, rate or minimum length applies to them."""
    return name.startswith("cross:")


def _task_min_length(name: str, min_length: dict[int, int] | None) -> dict[int, int] | None:
    """The per-task minimum lengths a set is read at: this suite's, or (another suite) its own."""
    return None if _other_suite(name) else min_length


def _anchored(spec: MethodSpec, scored: dict, sets: dict, train: TensorDictBase, seen_rates: dict, min_length,
              time_index: str, seed: int) -> dict:
    """Each evaluated task's outputs moved to its level (see ``MethodSpec.level_anchor``): a
    seen task's training rate, for any other task the task-rate reference's guess, fitted on
    the training episodes (after any failed-episode cut) and read from the evaluated episodes'
    inputs (never their labels). With ``MethodSpec.online_level_std`` that level is the prior
    centre of a level learned online: each episode's probability is moved by the offset fitted
    to the outcomes of its task's episodes before it in the split's order (never its own), while
    its failure score (ranking, bands) stays at the anchored level; ``MethodSpec.online_slope_std``
    learns a slope per task as well. With ``MethodSpec.level_folds``
    the offset is fitted on the task's other folds instead (:func:`cross_fitted_task_levels`, folds
    shuffled with ``seed``). Another suite's task ids name other tasks: every task of a ``cross:``
    set gets the guess, and its own minimum lengths."""
    guess = fit_task_rate_reference(METHODS["task_rate_entropy"].in_key, train)
    out = {}
    for name, (padded, arrays) in sets.items():
        other_suite = _other_suite(name)
        tasks = arrays["task_id"]
        other = guess(padded, other_suite=other_suite)[:, 0]
        known = {} if other_suite else seen_rates
        levels = {int(k): known.get(int(k), float(other[tasks == k][0])) for k in np.unique(tasks)}
        read = time_indices(arrays["mask"].sum(1), tasks, "stop", _task_min_length(name, min_length),
                            "level anchor: ", time_index)
        raw = scored[name].success_prob
        anchored = shift_to_task_levels(raw, tasks, read, levels)
        prob = anchored
        if spec.online_level_std is not None:
            centres = task_level_shifts(raw, tasks, read, levels)
            if spec.level_folds is not None:
                prob = cross_fitted_task_levels(raw, tasks, read, arrays["success"], prior_std=spec.online_level_std,
                                                prior_shift=centres, folds=spec.level_folds, seed=seed,
                                                slope_std=spec.online_slope_std)
            else:
                prob = online_task_levels(raw, tasks, read, arrays["success"], prior_std=spec.online_level_std,
                                          prior_shift=centres, slope_std=spec.online_slope_std)
        # the failure score stays at the anchored level: an offset that moves from episode to
        # episode would rank a task's episodes by when they were played, not by how they go
        out[name] = _Scored(prob, 1.0 - anchored)
    return out


def run_job(job: Job) -> JobResult:
    """Runs one job: split, fit on the training episodes, evaluate; see :class:`JobResult`."""
    start = time.perf_counter()
    torch.set_num_threads(1)
    spec = METHODS[job.method]
    network_seed = job_seed(job.seed, spec.network_from or job.method)
    torch.manual_seed(network_seed)
    quantiles = [float(q) for q in job.evaluation["quantiles"]]
    ece_bins = int(job.evaluation.get("ece_bins", 12))

    split = split_by_task(_dataset(job.dataset), job.seed, **job.split)
    train_td = split.train
    if job.failed_fraction < 1.0:
        train_td = keep_failed_fraction(train_td, job.failed_fraction, seed=job.seed)
    # the one-hot spans every task id of the dataset, so seen and unseen tasks get distinct entries
    num_tasks = int(_dataset(job.dataset).get("task_id").max()) + 1 if job.train.get("task_input") else 0
    train, val = _padded(train_td, spec, num_tasks), _padded(split.val_seen, spec, num_tasks)
    val_arrays = split_arrays(val)
    conventions = evaluation_conventions(job.evaluation.get("conventions"))
    min_length = _dataset_min_lengths(job.dataset) if conventions["task_min_length"] == "dataset" else None

    training: dict[str, Any] = {}
    if spec.trained:
        predictor, training = fit_learned(
            spec, train, val, val_arrays, hparams=job.hparams, settings=job.train, seed=network_seed,
            progress=job.progress, desc=f"seed {job.seed} {job.label}",
        )
        score = _learned_scorer(spec, predictor)
    elif spec.family == "reference":
        score, training = _fit_reference(spec, train, seed=job.seed,
                                         folds=reference_folds(job.evaluation.get("reference_folds")))
    else:
        score, training = _fit_untrained(spec, train)

    sets = {"val_seen": (val, val_arrays)}
    if job.phase == "eval":
        unseen = _padded(split.unseen, spec, num_tasks)
        sets["unseen"] = (unseen, split_arrays(unseen))
        for suite, path in sorted(job.cross_datasets.items()):
            cross = _padded(_dataset(path), spec, num_tasks, other_suite=True)
            sets[f"cross:{suite}"] = (cross, split_arrays(cross))

    scored = {name: score(padded, other_suite=_other_suite(name)) for name, (padded, _) in sets.items()}
    # the seen-train per-task rates; unseen tasks are not in them (their skill uses the oracle rate)
    train_labels, train_tasks = train.get("success")[:, 0].reshape(-1).float(), train.get("task_id")[:, 0].reshape(-1)
    seen_rates = {int(k): float(train_labels[train_tasks == k].mean()) for k in torch.unique(train_tasks).tolist()}
    if spec.level_anchor:
        scored = _anchored(spec, scored, sets, train, seen_rates, min_length, conventions["time_index"], job.seed)
    splits = {
        name: split_metrics(scored[name].success_prob, scored[name].failure_score, arrays, quantiles=quantiles,
                            ece_bins=ece_bins, base_rate=seen_rates if name == "val_seen" else None,
                            task_min_length=_task_min_length(name, min_length),
                            time_index=conventions["time_index"])
        for name, (_, arrays) in sets.items()
    }
    result = JobResult(
        phase=job.phase, seed=int(job.seed), method=job.method, hparams=dict(job.hparams), variant=job.variant,
        failed_fraction=float(job.failed_fraction), seen_tasks=[int(k) for k in split.seen_tasks],
        unseen_tasks=[int(k) for k in split.unseen_tasks], num_train_episodes=int(train.batch_size[0]),
        train_success_rate=float(train.get("success")[:, 0].float().mean()), splits=splits, training=training,
    )
    if job.phase == "eval" and job.variant is None:
        for name in [n for n in sets if n != "val_seen"]:
            result.conformal[name] = conformal_metrics(
                scored["val_seen"].failure_score, val_arrays, scored[name].failure_score, sets[name][1],
                alphas=[float(a) for a in job.evaluation["alphas"]],
                fit_fraction=float(job.evaluation.get("fit_fraction", 0.5)), seed=job.seed,
                example_alpha=float(job.evaluation.get("example_alpha", 0.1)),
                horizon=conventions["detection_horizon"],
                test_task_min_length=_task_min_length(name, min_length),
            )
    result.seconds = time.perf_counter() - start
    return result
