"""Metrics that judge success predictors on padded episodes.

Every function takes ``[B, T]`` per-step scores, a ``[B, T]`` boolean ``mask`` (a contiguous
prefix of ``True`` per row: no holes, no empty rows), ``[B]`` success labels in {0, 1} and, where
tasks matter, ``[B]`` integer task ids. Torch tensors and numpy arrays are both accepted; results
are plain floats, dicts and small dataclasses. Padded entries (``mask == False``) never enter a
metric, whatever value they hold.

Two kinds of scores, and each function says which one it takes:

* ``success_prob``: what predictors write as ``"state_value"``, P(success) in [0, 1]
  (Brier, ECE, calibration);
* ``failure_score``: ``1 - success_prob`` (or any score that is higher for failures), used to
  rank failures above successes (ROC-AUC, alarms). Failure is the positive class there.

Time indices (0-based, ``T_i`` = the length of episode ``i``):

* time quantile ``q``: ``t_i = min(floor(q * T_i), T_i - 1)``;
* "stop time": ``T_k`` = the shortest episode length of task ``k`` and
  ``t_i = min(T_k, T_i) - 1``, i.e. the last step that every episode of the task has
  (the clamp only matters when ``T_k`` comes from elsewhere, e.g. computed over all splits).
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Literal, Mapping, Sequence, Union

import numpy as np
import torch
from sklearn.metrics import brier_score_loss, roc_auc_score

__all__ = [
    "ArrayLike",
    "SequentialBrier",
    "TaskBrierSkill",
    "RocAuc",
    "ReliabilityDiagram",
    "BrierDecomposition",
    "DetectionMetrics",
    "episode_lengths",
    "task_min_lengths",
    "quantile_indices",
    "stop_indices",
    "scores_at",
    "running_max",
    "READOUTS",
    "sequential_brier",
    "brier_skill_over_task_rate",
    "roc_auc_at_min_length",
    "reliability_diagram",
    "expected_calibration_error",
    "brier_decomposition",
    "first_alarm",
    "detection_metrics",
]

ArrayLike = Union[torch.Tensor, np.ndarray, Sequence]
DEFAULT_QUANTILES = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)


# ----------------------------------------------------------------------------------------
# Input validation (done once, before any work)
# ----------------------------------------------------------------------------------------
def _to_numpy(name: str, value: ArrayLike) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    if isinstance(value, np.ndarray):
        return value
    try:
        return np.asarray(value)
    except Exception as err:  # pragma: no cover - exotic inputs
        raise TypeError(f"{name}: expected a torch.Tensor or numpy array, got {type(value).__name__}") from err


def _check_mask(mask: ArrayLike, shape: tuple[int, ...] | None = None, where: str = "") -> np.ndarray:
    """Validates a padding mask and returns the episode lengths ``[B]``."""
    mask = _to_numpy("mask", mask)
    if mask.dtype != np.bool_:
        raise TypeError(f"{where}mask: expected a bool array, got dtype {mask.dtype}")
    if mask.ndim != 2:
        raise ValueError(f"{where}mask: expected shape [B, T], got {tuple(mask.shape)}")
    if shape is not None and tuple(mask.shape) != tuple(shape):
        raise ValueError(f"{where}mask has shape {tuple(mask.shape)} but the scores have shape {tuple(shape)}")
    if mask.shape[0] == 0:
        raise ValueError(f"{where}mask: got no episodes (B = 0)")
    lengths = mask.sum(axis=1)
    empty = np.flatnonzero(lengths == 0)
    if empty.size:
        raise ValueError(f"{where}mask: episodes {empty[:10].tolist()} are empty (no True entry)")
    prefix = np.arange(mask.shape[1])[None, :] < lengths[:, None]
    holes = np.flatnonzero((prefix != mask).any(axis=1))
    if holes.size:
        raise ValueError(
            f"{where}mask: rows {holes[:10].tolist()} are not a contiguous prefix of True (holes or leading padding)"
        )
    return lengths.astype(np.int64)


def _check_scores(name: str, value: ArrayLike, where: str = "") -> np.ndarray:
    value = _to_numpy(name, value)
    if value.ndim == 3 and value.shape[-1] == 1:  # "state_value" is [B, T, 1]
        value = value[..., 0]
    if value.ndim != 2:
        raise ValueError(f"{where}{name}: expected shape [B, T] (or [B, T, 1]), got {tuple(value.shape)}")
    if not np.issubdtype(value.dtype, np.number) or np.issubdtype(value.dtype, np.complexfloating):
        raise TypeError(f"{where}{name}: expected real numbers, got dtype {value.dtype}")
    return value.astype(np.float64)


def _check_finite(name: str, value: np.ndarray, mask: np.ndarray, where: str, probability: bool) -> None:
    valid = value[mask]
    if not np.isfinite(valid).all():
        raise ValueError(f"{where}{name}: non-finite values on unpadded steps")
    if probability and ((valid < 0) | (valid > 1)).any():
        bad = valid[(valid < 0) | (valid > 1)]
        raise ValueError(
            f"{where}{name}: probabilities must lie in [0, 1]; found values such as {bad[:3].tolist()}"
        )


def _check_labels(success: ArrayLike, batch: int, where: str = "") -> np.ndarray:
    success = _to_numpy("success", success)
    if success.ndim == 2 and success.shape[-1] == 1:
        success = success[:, 0]
    if success.ndim != 1 or success.shape[0] != batch:
        raise ValueError(f"{where}success: expected shape [{batch}], got {tuple(success.shape)}")
    if not np.isin(success, (0, 1)).all():
        raise ValueError(f"{where}success: labels must be 0 or 1, got values {np.unique(success)[:5].tolist()}")
    return success.astype(np.int64)


def _check_task_ids(task_id: ArrayLike | None, batch: int, where: str = "") -> np.ndarray:
    if task_id is None:
        return np.zeros(batch, dtype=np.int64)
    task_id = _to_numpy("task_id", task_id)
    if task_id.ndim != 1 or task_id.shape[0] != batch:
        raise ValueError(f"{where}task_id: expected shape [{batch}], got {tuple(task_id.shape)}")
    if not np.issubdtype(task_id.dtype, np.integer):
        raise TypeError(f"{where}task_id: expected integers, got dtype {task_id.dtype}")
    return task_id.astype(np.int64)


def _check_quantiles(quantiles: Sequence[float], where: str) -> tuple[float, ...]:
    quantiles = tuple(float(q) for q in quantiles)
    for q in quantiles:
        if not 0.0 <= q <= 1.0:
            raise ValueError(f"{where}quantiles: each quantile must lie in [0, 1], got {q}")
    return quantiles


def _validate(
    fn: str,
    score_name: str,
    score: ArrayLike,
    mask: ArrayLike,
    success: ArrayLike | None,
    task_id: ArrayLike | None,
    probability: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    where = f"{fn}: "
    score = _check_scores(score_name, score, where)
    mask_np = _to_numpy("mask", mask)
    if mask_np.ndim == 3 and mask_np.shape[-1] == 1:
        mask_np = mask_np[..., 0]
    lengths = _check_mask(mask_np, score.shape, where)
    mask_np = mask_np.astype(bool)
    _check_finite(score_name, score, mask_np, where, probability)
    labels = None if success is None else _check_labels(success, score.shape[0], where)
    tasks = _check_task_ids(task_id, score.shape[0], where)
    return score, mask_np, lengths, labels, tasks


# ----------------------------------------------------------------------------------------
# Time indices
# ----------------------------------------------------------------------------------------
def episode_lengths(mask: ArrayLike) -> np.ndarray:
    """Episode lengths ``[B]`` of a validated padding mask ``[B, T]``."""
    return _check_mask(mask, where="episode_lengths: ")


def task_min_lengths(mask: ArrayLike, task_id: ArrayLike | None = None) -> dict[int, int]:
    """Each task's shortest episode length ``T_k`` (``{task_id: T_k}``).

    Examples:
        >>> import numpy as np
        >>> mask = np.array([[1, 1, 1], [1, 0, 0], [1, 1, 0]], dtype=bool)
        >>> task_min_lengths(mask, np.array([0, 0, 1]))
        {0: 1, 1: 2}
    """
    lengths = _check_mask(mask, where="task_min_lengths: ")
    tasks = _check_task_ids(task_id, lengths.shape[0], "task_min_lengths: ")
    return {int(k): int(lengths[tasks == k].min()) for k in np.unique(tasks)}


def quantile_indices(lengths: np.ndarray, q: float) -> np.ndarray:
    """``t_i = min(floor(q * T_i), T_i - 1)`` for each episode (0-based)."""
    lengths = np.asarray(lengths, dtype=np.int64)
    return np.minimum(np.floor(q * lengths).astype(np.int64), lengths - 1)


def stop_indices(
    lengths: np.ndarray, tasks: np.ndarray, task_min_length: Mapping[int, int] | None = None
) -> np.ndarray:
    """``t_i = min(T_k, T_i) - 1``, ``T_k`` = shortest length of episode ``i``'s task (0-based)."""
    lengths = np.asarray(lengths, dtype=np.int64)
    tasks = np.asarray(tasks, dtype=np.int64)
    if task_min_length is None:
        task_min_length = {int(k): int(lengths[tasks == k].min()) for k in np.unique(tasks)}
    missing = sorted(set(np.unique(tasks).tolist()) - set(int(k) for k in task_min_length))
    if missing:
        raise ValueError(f"task_min_length: no minimum length given for tasks {missing}")
    t_k = np.array([int(task_min_length[int(k)]) for k in tasks], dtype=np.int64)
    if (t_k < 1).any():
        raise ValueError("task_min_length: minimum lengths must be >= 1")
    return np.minimum(t_k, lengths) - 1


def _gather(score: np.ndarray, index: np.ndarray) -> np.ndarray:
    return score[np.arange(score.shape[0]), index]


def _prefix_max(score: np.ndarray, mask: np.ndarray, upto: np.ndarray) -> np.ndarray:
    """``max_{t <= upto_i} score[i, t]`` ignoring padding."""
    steps = np.arange(score.shape[1])[None, :]
    keep = mask & (steps <= upto[:, None])
    return np.where(keep, score, -np.inf).max(axis=1)


#: How :func:`roc_auc_at_min_length` reads one score per episode at a step ``t_i``.
READOUTS = ("max_so_far", "at_time", "smoothed")


def _readout(score: np.ndarray, mask: np.ndarray, upto: np.ndarray, readout: str, window: int) -> np.ndarray:
    """One score per episode at step ``upto_i``: the running max, the score itself, or its
    trailing mean over the last ``window`` real steps (fewer at the start of the episode)."""
    if readout == "max_so_far":
        return _prefix_max(score, mask, upto)
    if readout == "at_time":
        return _gather(score, upto)
    # cumulative sums over real steps only, so padding never enters a mean
    csum = np.concatenate([np.zeros((score.shape[0], 1)), np.cumsum(np.where(mask, score, 0.0), axis=1)], axis=1)
    start = np.maximum(upto - window + 1, 0)
    rows = np.arange(score.shape[0])
    return (csum[rows, upto + 1] - csum[rows, start]) / (upto + 1 - start)


def scores_at(
    score: ArrayLike,
    mask: ArrayLike,
    task_id: ArrayLike | None = None,
    *,
    at: float | str = "stop",
    task_min_length: Mapping[int, int] | None = None,
) -> np.ndarray:
    """One score per episode ``[B]`` at a chosen time.

    Args:
        score: ``[B, T]`` per-step scores (either kind).
        mask: ``[B, T]`` padding mask.
        task_id: ``[B]`` task ids (``None``: one task).

    Keyword Args:
        at: a time quantile ``q`` in [0, 1] (``t_i = min(floor(q T_i), T_i - 1)``), or
            ``"stop"`` (``t_i = min(T_k, T_i) - 1``), or ``"end"`` (``t_i = T_i - 1``).
        task_min_length: ``{task: T_k}`` to use for ``"stop"`` instead of this batch's minimum.

    Examples:
        >>> import numpy as np
        >>> score = np.arange(6.0).reshape(2, 3)
        >>> mask = np.array([[1, 1, 1], [1, 1, 0]], dtype=bool)
        >>> scores_at(score, mask, at=0.5).tolist(), scores_at(score, mask, at="stop").tolist()
        ([1.0, 4.0], [1.0, 4.0])
    """
    score, mask, lengths, _, tasks = _validate("scores_at", "score", score, mask, None, task_id, False)
    return _gather(score, _time_index(lengths, tasks, at, task_min_length, "scores_at: "))


def _time_index(
    lengths: np.ndarray,
    tasks: np.ndarray,
    at: float | str,
    task_min_length: Mapping[int, int] | None,
    where: str,
) -> np.ndarray:
    if isinstance(at, str):
        if at == "stop":
            return stop_indices(lengths, tasks, task_min_length)
        if at == "end":
            return lengths - 1
        raise ValueError(f"{where}at: expected a quantile in [0, 1], 'stop' or 'end', got {at!r}")
    if not 0.0 <= float(at) <= 1.0:
        raise ValueError(f"{where}at: a time quantile must lie in [0, 1], got {at}")
    return quantile_indices(lengths, float(at))


def running_max(score: ArrayLike, mask: ArrayLike) -> np.ndarray:
    """Running maximum over time ``[B, T]`` of per-step scores; padding repeats the last value.

    Examples:
        >>> import numpy as np
        >>> running_max(np.array([[0.1, 0.5, 0.2, 9.0]]), np.array([[1, 1, 1, 0]], dtype=bool)).tolist()
        [[0.1, 0.5, 0.5, 0.5]]
    """
    score, mask, lengths, _, _ = _validate("running_max", "score", score, mask, None, None, False)
    return np.maximum.accumulate(_pad_with_last(score, lengths), axis=1)


def _pad_with_last(score: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    steps = np.arange(score.shape[1])[None, :]
    index = np.minimum(steps, lengths[:, None] - 1)
    return np.take_along_axis(score, index, axis=1)


# ----------------------------------------------------------------------------------------
# Brier
# ----------------------------------------------------------------------------------------
@dataclass
class SequentialBrier:
    """Sequential Brier scores (lower is better).

    Attributes:
        quantiles: the time quantiles evaluated.
        pooled: ``{q: Brier over all episodes at t = min(floor(q T_i), T_i - 1)}``.
        per_task: ``{task: {q: Brier over the task's episodes}}``.
        stop_time: pooled Brier at each task's minimum length, ``t_i = min(T_k, T_i) - 1``.
        stop_time_per_task: ``{task: Brier at its stop time}``.
        task_min_length: ``{task: T_k}`` used for the stop time.
    """

    quantiles: tuple[float, ...]
    pooled: dict[float, float]
    per_task: dict[int, dict[float, float]]
    stop_time: float
    stop_time_per_task: dict[int, float]
    task_min_length: dict[int, int] = field(default_factory=dict)


def _brier(prob: np.ndarray, label: np.ndarray) -> float:
    return float(np.mean((prob - label) ** 2))


def sequential_brier(
    success_prob: ArrayLike,
    mask: ArrayLike,
    success: ArrayLike,
    task_id: ArrayLike | None = None,
    *,
    quantiles: Sequence[float] = DEFAULT_QUANTILES,
    task_min_length: Mapping[int, int] | None = None,
) -> SequentialBrier:
    """Sequential Brier score at time quantiles and at each task's minimum length.

    Episode ``i`` contributes ``(f_i(t_i) - y_i) ** 2`` with the score *at* step ``t_i`` (no
    running max): ``t_i = min(floor(q T_i), T_i - 1)`` for quantile ``q``, and
    ``t_i = min(T_k, T_i) - 1`` at the stop time.

    Args:
        success_prob: ``[B, T]`` (or ``[B, T, 1]``) P(success) in [0, 1].
        mask: ``[B, T]`` bool padding mask.
        success: ``[B]`` labels in {0, 1}.
        task_id: ``[B]`` task ids; ``None`` treats the batch as one task (id 0).

    Keyword Args:
        quantiles: time quantiles in [0, 1]. Defaults to ``(0, .2, .4, .6, .8, 1.0)``.
        task_min_length: ``{task: T_k}`` for the stop time; defaults to this batch's minimum.

    Examples:
        >>> import numpy as np
        >>> prob = np.array([[0.5, 0.9, 0.0], [0.5, 0.2, 0.1]])
        >>> mask = np.array([[1, 1, 0], [1, 1, 1]], dtype=bool)
        >>> res = sequential_brier(prob, mask, np.array([1, 0]), quantiles=(0.0, 1.0))
        >>> round(res.pooled[0.0], 4), round(res.pooled[1.0], 4), round(res.stop_time, 4)
        (0.25, 0.01, 0.025)
    """
    fn = "sequential_brier: "
    quantiles = _check_quantiles(quantiles, fn)
    prob, mask, lengths, labels, tasks = _validate(
        "sequential_brier", "success_prob", success_prob, mask, success, task_id, True
    )
    if task_min_length is None:
        task_min_length = {int(k): int(lengths[tasks == k].min()) for k in np.unique(tasks)}
    stop = _gather(prob, stop_indices(lengths, tasks, task_min_length))
    at_q = {q: _gather(prob, quantile_indices(lengths, q)) for q in quantiles}
    task_list = [int(k) for k in np.unique(tasks)]
    return SequentialBrier(
        quantiles=quantiles,
        pooled={q: _brier(v, labels) for q, v in at_q.items()},
        per_task={k: {q: _brier(v[tasks == k], labels[tasks == k]) for q, v in at_q.items()} for k in task_list},
        stop_time=_brier(stop, labels),
        stop_time_per_task={k: _brier(stop[tasks == k], labels[tasks == k]) for k in task_list},
        task_min_length={int(k): int(v) for k, v in task_min_length.items()},
    )


@dataclass
class TaskBrierSkill:
    """Brier skill over each task's base rate: what a predictor adds beyond knowing the task.

    Attributes:
        skill: ``1 - brier / base_brier`` (``nan`` when ``base_brier == 0``); > 0 means the
            predictor beats the per-task base-rate predictor, 0 ties it, < 0 loses to it.
        brier: Brier of the predictor at the chosen time, over all episodes.
        base_brier: Brier of the predictor that outputs ``base_rate[task of i]`` for episode ``i``.
        per_task: ``{task: 1 - brier_k / base_brier_k}`` (``nan`` where ``base_brier_k == 0``).
        base_rate: ``{task: the rate used}``.
        oracle_tasks: tasks whose rate was taken from the evaluated episodes themselves.
    """

    skill: float
    brier: float
    base_brier: float
    per_task: dict[int, float]
    base_rate: dict[int, float]
    oracle_tasks: list[int]


def _skill(brier: float, base: float) -> float:
    return 1.0 - brier / base if base > 0 else math.nan


def brier_skill_over_task_rate(
    success_prob: ArrayLike,
    mask: ArrayLike,
    success: ArrayLike,
    task_id: ArrayLike | None = None,
    *,
    base_rate: Mapping[int, float] | None = None,
    at: float | str = "stop",
    task_min_length: Mapping[int, int] | None = None,
) -> TaskBrierSkill:
    """Brier skill score against the per-task base-rate predictor, at one time.

    ``skill = 1 - sum_i (f_i(t_i) - y_i)^2 / sum_i (r_{k(i)} - y_i)^2`` with ``t_i`` as in
    :func:`scores_at` and ``r_k`` the base rate of task ``k``. Unlike a skill over one pooled
    rate, a predictor gets no credit for telling easy tasks from hard ones: it must read the
    episode.

    Which rate: ``base_rate[k]`` where given (for tasks seen in training, their training
    success rate: what a monitor of that task knows beforehand). A task missing from
    ``base_rate`` (or all tasks, with ``None``) gets the *oracle* rate, the success rate of its
    evaluated episodes: no method knows it for an unseen task, so ``skill > 0`` there means the
    history adds more than knowing the task's true rate. The oracle rate is the best constant
    per task, so on those tasks ``skill <= 0`` for any predictor constant within a task.

    Args:
        success_prob: ``[B, T]`` (or ``[B, T, 1]``) P(success) in [0, 1].
        mask: ``[B, T]`` bool padding mask.
        success: ``[B]`` labels in {0, 1}.
        task_id: ``[B]`` task ids; ``None``: one task.

    Keyword Args:
        base_rate: ``{task: rate in [0, 1]}``; tasks not in it get the oracle rate.
        at: ``"stop"`` (each task's minimum length, the default), ``"end"`` or a time quantile.
        task_min_length: ``{task: T_k}`` for ``"stop"``; defaults to this batch's minimum.

    Examples:
        >>> import numpy as np
        >>> prob = np.array([[0.9], [0.1], [0.6], [0.4]])
        >>> mask = np.ones((4, 1), dtype=bool)
        >>> res = brier_skill_over_task_rate(prob, mask, np.array([1, 0, 1, 0]), np.array([0, 0, 1, 1]))
        >>> round(res.skill, 4), res.oracle_tasks   # squared errors 0.02 + 0.32 against 0.5 + 0.5
        (0.66, [0, 1])
        >>> round(brier_skill_over_task_rate(prob, mask, np.array([1, 0, 1, 0]), np.array([0, 0, 1, 1]),
        ...                                  base_rate={0: 0.5, 1: 0.9}).per_task[1], 4)   # 0.32 vs 0.82
        0.6098
    """
    fn = "brier_skill_over_task_rate"
    prob, mask, lengths, labels, tasks = _validate(fn, "success_prob", success_prob, mask, success, task_id, True)
    prob = _gather(prob, _time_index(lengths, tasks, at, task_min_length, f"{fn}: "))
    task_list = [int(k) for k in np.unique(tasks)]
    given = {} if base_rate is None else {int(k): float(v) for k, v in base_rate.items()}
    bad = {k: v for k, v in given.items() if not 0.0 <= v <= 1.0}
    if bad:
        raise ValueError(f"{fn}: base_rate must lie in [0, 1], got {bad}")
    oracle = [k for k in task_list if k not in given]
    rates = {k: given[k] if k in given else float(labels[tasks == k].mean()) for k in task_list}
    base = np.array([rates[int(k)] for k in tasks])
    squared, base_squared = (prob - labels) ** 2, (base - labels) ** 2
    return TaskBrierSkill(
        skill=_skill(float(squared.mean()), float(base_squared.mean())),
        brier=float(squared.mean()),
        base_brier=float(base_squared.mean()),
        per_task={k: _skill(float(squared[tasks == k].mean()), float(base_squared[tasks == k].mean()))
                  for k in task_list},
        base_rate=rates,
        oracle_tasks=oracle,
    )


# ----------------------------------------------------------------------------------------
# ROC-AUC
# ----------------------------------------------------------------------------------------
@dataclass
class RocAuc:
    """ROC-AUC of failure scores, failure = positive class (higher is better).

    ``*_task_mean`` averages the per-task values over tasks that have both classes.
    A set with one class only gives ``nan`` (with a warning).

    Attributes:
        pooled: per-episode score ``max_{t < T_k} failure_score`` (``T_k`` clamped to ``T_i``), pooled
            (another ``readout`` of :func:`roc_auc_at_min_length` replaces the max).
        task_mean, per_task: the same, per task and averaged over tasks.
        by_end_pooled, by_end_task_mean, by_end_per_task: the same readout at the episode's last step.
        at_quantile_pooled, at_quantile_task_mean, at_quantile_per_task: the instantaneous score at
            ``t_i = min(floor(q T_k), T_k - 1, T_i - 1)``, per quantile ``q``.
        task_min_length: ``{task: T_k}``.
    """

    pooled: float
    task_mean: float
    per_task: dict[int, float]
    by_end_pooled: float
    by_end_task_mean: float
    by_end_per_task: dict[int, float]
    at_quantile_pooled: dict[float, float]
    at_quantile_task_mean: dict[float, float]
    at_quantile_per_task: dict[float, dict[int, float]]
    task_min_length: dict[int, int]


def _auc(failure: np.ndarray, labels: np.ndarray, what: str | None) -> float:
    """ROC-AUC with failure as the positive class; nan (and a warning naming ``what``, unless
    ``None``) when one class is missing."""
    is_failure = 1 - labels
    if is_failure.min() == is_failure.max():
        if what is not None:
            only = "successes" if labels[0] == 1 else "failures"
            warnings.warn(f"ROC-AUC of {what}: one class only ({only}); returning nan", stacklevel=3)
        return math.nan
    return float(roc_auc_score(is_failure, failure))


def _nanmean(values: Sequence[float]) -> float:
    values = [v for v in values if not math.isnan(v)]
    return float(np.mean(values)) if values else math.nan


def roc_auc_at_min_length(
    failure_score: ArrayLike,
    mask: ArrayLike,
    success: ArrayLike,
    task_id: ArrayLike | None = None,
    *,
    quantiles: Sequence[float] = DEFAULT_QUANTILES,
    task_min_length: Mapping[int, int] | None = None,
    readout: Literal["max_so_far", "at_time", "smoothed"] = "max_so_far",
    window: int = 10,
) -> RocAuc:
    """ROC-AUC of failure detection at each task's minimum length (failure = positive).

    For task ``k`` with shortest episode length ``T_k``, each episode's score is read at
    ``t_i = min(T_k, T_i) - 1``; by default (``readout="max_so_far"``) it is the max failure
    score over ``t <= t_i``. This removes the leak that successful episodes are shorter.
    Variants: the same readout at the episode's last step ("by end") and the instantaneous
    score at ``t_i = min(floor(q T_k), T_k - 1, T_i - 1)``.

    The running max makes one early high score final: a predictor whose first outputs are
    noisy ranks episodes by that noise. ``readout="at_time"`` reads the score at ``t_i``
    itself, ``readout="smoothed"`` its trailing mean over the last ``window`` steps up to
    ``t_i`` (fewer where the episode is shorter); they change ``pooled``, ``task_mean``,
    ``per_task`` and the "by end" entries, not the instantaneous ``at_quantile_*`` ones.

    Args:
        failure_score: ``[B, T]`` (or ``[B, T, 1]``) failure scores, higher = more likely to
            fail (e.g. ``1 - state_value``); any real scale.
        mask: ``[B, T]`` bool padding mask.
        success: ``[B]`` labels in {0, 1}.
        task_id: ``[B]`` task ids; ``None`` treats the batch as one task.

    Keyword Args:
        quantiles: the quantiles of ``T_k`` for the instantaneous variant.
        task_min_length: ``{task: T_k}``; defaults to this batch's minimum per task.
        readout: ``"max_so_far"`` (default), ``"at_time"`` or ``"smoothed"`` (see above).
        window: the trailing window of ``readout="smoothed"``, in steps (>= 1). Defaults to 10.

    Raises:
        ValueError: an unknown ``readout`` or a ``window`` that is not an int >= 1 (besides
            the input checks shared by every metric).

    Examples:
        >>> import numpy as np
        >>> score = np.array([[0.9, 0.1, 0.0], [0.2, 0.3, 0.9], [0.1, 0.8, 0.0]])
        >>> mask = np.array([[1, 1, 1], [1, 1, 1], [1, 1, 0]], dtype=bool)
        >>> res = roc_auc_at_min_length(score, mask, np.array([0, 1, 1]))
        >>> res.pooled, res.by_end_pooled
        (1.0, 0.75)
        >>> roc_auc_at_min_length(score, mask, np.array([0, 1, 1]), readout="at_time").pooled
        0.0
    """
    fn = "roc_auc_at_min_length: "
    if readout not in READOUTS:
        raise ValueError(f"{fn}readout={readout!r}; expected one of {READOUTS}")
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 1:
        raise ValueError(f"{fn}window={window!r}; expected an int >= 1 (steps of the smoothed readout)")
    quantiles = _check_quantiles(quantiles, fn)
    score, mask, lengths, labels, tasks = _validate(
        "roc_auc_at_min_length", "failure_score", failure_score, mask, success, task_id, False
    )
    if task_min_length is None:
        task_min_length = {int(k): int(lengths[tasks == k].min()) for k in np.unique(tasks)}
    stop = stop_indices(lengths, tasks, task_min_length)
    at_min = _readout(score, mask, stop, readout, int(window))
    by_end = _readout(score, mask, lengths - 1, readout, int(window))
    t_k = stop + 1  # min(T_k, T_i)
    at_q = {q: _gather(score, quantile_indices(t_k, q)) for q in quantiles}
    task_list = [int(k) for k in np.unique(tasks)]

    one_class = [k for k in task_list if labels[tasks == k].min() == labels[tasks == k].max()]
    if one_class:
        # One warning for all variants: the same tasks are one-class in every one of them.
        warnings.warn(
            f"roc_auc_at_min_length: tasks {one_class} have one class only; their per-task ROC-AUC is nan "
            "and task means skip them",
            stacklevel=2,
        )

    def per_task(values: np.ndarray) -> dict[int, float]:
        return {k: _auc(values[tasks == k], labels[tasks == k], None) for k in task_list}

    pt = per_task(at_min)
    pt_end = per_task(by_end)
    pt_q = {q: per_task(v) for q, v in at_q.items()}
    return RocAuc(
        pooled=_auc(at_min, labels, f"{readout} score at min length, pooled"),
        task_mean=_nanmean(list(pt.values())),
        per_task=pt,
        by_end_pooled=_auc(by_end, labels, f"{readout} score by end, pooled"),
        by_end_task_mean=_nanmean(list(pt_end.values())),
        by_end_per_task=pt_end,
        at_quantile_pooled={q: _auc(v, labels, f"score at quantile {q}, pooled") for q, v in at_q.items()},
        at_quantile_task_mean={q: _nanmean(list(pt_q[q].values())) for q in quantiles},
        at_quantile_per_task=pt_q,
        task_min_length={int(k): int(v) for k, v in task_min_length.items()},
    )


# ----------------------------------------------------------------------------------------
# Calibration: reliability diagram, ECE, Brier decomposition
# ----------------------------------------------------------------------------------------
@dataclass
class ReliabilityDiagram:
    """Binned predictions against outcome frequencies (non-empty bins only).

    Attributes:
        bin_lower, bin_upper: ``[K]`` each bin's edges (equal width) or its smallest and largest
            prediction (equal mass).
        mean_prob: ``[K]`` mean predicted success probability in the bin.
        success_rate: ``[K]`` empirical success rate in the bin.
        count: ``[K]`` number of predictions in the bin.
    """

    bin_lower: np.ndarray
    bin_upper: np.ndarray
    mean_prob: np.ndarray
    success_rate: np.ndarray
    count: np.ndarray

    @property
    def total(self) -> int:
        return int(self.count.sum())


def _select(
    fn: str,
    success_prob: ArrayLike,
    mask: ArrayLike,
    success: ArrayLike,
    task_id: ArrayLike | None,
    at: float | str,
    task_min_length: Mapping[int, int] | None,
) -> tuple[np.ndarray, np.ndarray]:
    prob, mask, lengths, labels, tasks = _validate(fn, "success_prob", success_prob, mask, success, task_id, True)
    if isinstance(at, str) and at == "all":
        return prob[mask], np.repeat(labels, lengths)
    return _gather(prob, _time_index(lengths, tasks, at, task_min_length, f"{fn}: ")), labels


def _bin_assignments(prob: np.ndarray, num_bins: int, binning: str, fn: str) -> np.ndarray:
    if not isinstance(num_bins, int) or num_bins < 1:
        raise ValueError(f"{fn}: num_bins must be a positive int, got {num_bins!r}")
    if binning == "width":
        return np.minimum(np.floor(prob * num_bins).astype(np.int64), num_bins - 1)
    if binning == "mass":
        # Rank-based equal mass: bins differ in size by at most one, whatever the ties.
        order = np.argsort(prob, kind="stable")
        bins = np.empty(prob.shape[0], dtype=np.int64)
        bins[order] = np.arange(prob.shape[0]) * num_bins // prob.shape[0]
        return bins
    raise ValueError(f"{fn}: binning must be 'width' or 'mass', got {binning!r}")


def _reliability(prob: np.ndarray, labels: np.ndarray, num_bins: int, binning: str, fn: str) -> ReliabilityDiagram:
    bins = _bin_assignments(prob, num_bins, binning, fn)
    count = np.bincount(bins, minlength=num_bins)
    keep = np.flatnonzero(count)
    sum_p = np.bincount(bins, weights=prob, minlength=num_bins)
    sum_y = np.bincount(bins, weights=labels.astype(np.float64), minlength=num_bins)
    if binning == "width":
        lower, upper = keep / num_bins, (keep + 1) / num_bins
    else:
        lower = np.array([prob[bins == b].min() for b in keep])
        upper = np.array([prob[bins == b].max() for b in keep])
    return ReliabilityDiagram(
        bin_lower=np.asarray(lower, dtype=np.float64),
        bin_upper=np.asarray(upper, dtype=np.float64),
        mean_prob=sum_p[keep] / count[keep],
        success_rate=sum_y[keep] / count[keep],
        count=count[keep],
    )


def reliability_diagram(
    success_prob: ArrayLike,
    mask: ArrayLike,
    success: ArrayLike,
    task_id: ArrayLike | None = None,
    *,
    at: float | str = "stop",
    num_bins: int = 12,
    binning: str = "width",
    task_min_length: Mapping[int, int] | None = None,
) -> ReliabilityDiagram:
    """Reliability-diagram data of success probabilities at one time.

    Args:
        success_prob: ``[B, T]`` P(success) in [0, 1].
        mask: ``[B, T]`` bool padding mask.
        success: ``[B]`` labels in {0, 1}.
        task_id: ``[B]`` task ids (used by ``at="stop"``).

    Keyword Args:
        at: time quantile ``q`` in [0, 1], ``"stop"`` (each task's minimum length), ``"end"``
            (last step) or ``"all"`` (every unpadded step, each with its episode's label).
        num_bins: number of bins (12 by default, as in the paper).
        binning: ``"width"`` (equal-width bins on [0, 1], ``bin = min(floor(p K), K - 1)``) or
            ``"mass"`` (equal-count bins by rank).
        task_min_length: ``{task: T_k}`` for ``at="stop"``.

    Examples:
        >>> import numpy as np
        >>> prob, mask = np.array([[0.1], [0.15], [0.9]]), np.ones((3, 1), dtype=bool)
        >>> rd = reliability_diagram(prob, mask, np.array([0, 1, 1]), num_bins=2)
        >>> rd.mean_prob.tolist(), rd.success_rate.tolist(), rd.count.tolist()
        ([0.125, 0.9], [0.5, 1.0], [2, 1])
    """
    prob, labels = _select("reliability_diagram", success_prob, mask, success, task_id, at, task_min_length)
    return _reliability(prob, labels, num_bins, binning, "reliability_diagram")


def expected_calibration_error(
    success_prob: ArrayLike,
    mask: ArrayLike,
    success: ArrayLike,
    task_id: ArrayLike | None = None,
    *,
    at: float | str = "stop",
    num_bins: int = 12,
    binning: str = "width",
    task_min_length: Mapping[int, int] | None = None,
) -> float:
    """ECE ``= sum_b (n_b / N) |mean prob_b - success rate_b|`` of success probabilities.

    Takes ``success_prob`` (P(success)); arguments as in :func:`reliability_diagram`.

    Examples:
        >>> import numpy as np
        >>> prob, mask = np.array([[0.1], [0.15], [0.9]]), np.ones((3, 1), dtype=bool)
        >>> round(expected_calibration_error(prob, mask, np.array([0, 1, 1]), num_bins=2), 4)
        0.2833
    """
    prob, labels = _select("expected_calibration_error", success_prob, mask, success, task_id, at, task_min_length)
    rd = _reliability(prob, labels, num_bins, binning, "expected_calibration_error")
    return float(np.sum(rd.count / rd.total * np.abs(rd.mean_prob - rd.success_rate)))


@dataclass
class BrierDecomposition:
    """The paper's two-term decomposition, binned estimator.

    ``calibration + refinement == binned_brier`` exactly, where ``binned_brier`` is the Brier
    score of the predictor that outputs its bin's mean prediction.

    Attributes:
        brier: the plain Brier score of the selected predictions.
        calibration: ``sum_b (n_b / N) (mean prob_b - success rate_b) ** 2``
            (estimates ``E[(F - eta(F))^2]``).
        refinement: ``sum_b (n_b / N) rate_b (1 - rate_b)`` (estimates ``E[eta(F)(1 - eta(F))]``).
        binned_brier: ``calibration + refinement``.
        within_bin: ``brier - binned_brier`` (the binning error; goes to 0 with finer bins).
    """

    brier: float
    calibration: float
    refinement: float
    binned_brier: float
    within_bin: float


def brier_decomposition(
    success_prob: ArrayLike,
    mask: ArrayLike,
    success: ArrayLike,
    task_id: ArrayLike | None = None,
    *,
    at: float | str = "stop",
    num_bins: int = 12,
    binning: str = "width",
    task_min_length: Mapping[int, int] | None = None,
) -> BrierDecomposition:
    """Calibration + refinement decomposition of the Brier score at one time.

    Takes ``success_prob`` (P(success)); arguments as in :func:`reliability_diagram`.

    Examples:
        >>> import numpy as np
        >>> prob, mask = np.full((4, 1), 0.5), np.ones((4, 1), dtype=bool)
        >>> d = brier_decomposition(prob, mask, np.array([0, 1, 0, 1]))
        >>> d.calibration, d.refinement, d.brier
        (0.0, 0.25, 0.25)
    """
    prob, labels = _select("brier_decomposition", success_prob, mask, success, task_id, at, task_min_length)
    rd = _reliability(prob, labels, num_bins, binning, "brier_decomposition")
    weight = rd.count / rd.total
    calibration = float(np.sum(weight * (rd.mean_prob - rd.success_rate) ** 2))
    refinement = float(np.sum(weight * rd.success_rate * (1 - rd.success_rate)))
    brier = _brier(prob, labels)
    return BrierDecomposition(
        brier=brier,
        calibration=calibration,
        refinement=refinement,
        binned_brier=calibration + refinement,
        within_bin=brier - (calibration + refinement),
    )


# ----------------------------------------------------------------------------------------
# Detection
# ----------------------------------------------------------------------------------------
def first_alarm(failure_score: ArrayLike, mask: ArrayLike, threshold: ArrayLike | float) -> np.ndarray:
    """First step ``t`` (0-based) with ``failure_score[i, t] > threshold[t]``; ``-1`` when none.

    Args:
        failure_score: ``[B, T]`` failure scores (higher = more likely to fail).
        mask: ``[B, T]`` bool padding mask; padding never raises an alarm.
        threshold: a scalar, or a ``[T']`` time-varying band ``delta_t``; steps past ``T'``
            use its last value.

    Examples:
        >>> import numpy as np
        >>> score = np.array([[0.1, 0.6, 0.9], [0.1, 0.2, 0.9]])
        >>> first_alarm(score, np.array([[1, 1, 1], [1, 1, 0]], dtype=bool), 0.5).tolist()
        [1, -1]
    """
    score, mask, _, _, _ = _validate("first_alarm", "failure_score", failure_score, mask, None, None, False)
    band = _band_values(threshold, score.shape[1], "first_alarm: ")
    above = mask & (score > band[None, :])
    return np.where(above.any(axis=1), above.argmax(axis=1), -1).astype(np.int64)


def _band_values(threshold: ArrayLike | float, length: int, where: str) -> np.ndarray:
    band = np.asarray(_to_numpy("threshold", threshold), dtype=np.float64)
    if band.ndim == 0:
        return np.full(length, float(band))
    if band.ndim != 1 or band.shape[0] == 0:
        raise ValueError(f"{where}threshold: expected a scalar or a non-empty [T] band, got shape {tuple(band.shape)}")
    if np.isnan(band).any():
        raise ValueError(f"{where}threshold: the band holds NaN")
    index = np.minimum(np.arange(length), band.shape[0] - 1)
    return band[index]


@dataclass
class DetectionMetrics:
    """Failure-detection rates of an alarm rule (failure = positive class).

    Attributes:
        tpr: failed episodes with an alarm / failed episodes.
        fpr: successful episodes with an alarm / successful episodes.
        tnr: ``1 - fpr``.
        fnr: ``1 - tpr``.
        balanced_accuracy: ``(tpr + tnr) / 2``.
        mean_detection_time: mean over *failed* episodes of ``t_alarm / T_i`` (``t_alarm``
            0-based), 1.0 for a failed episode with no alarm.
        num_failures, num_successes: class counts.
        per_task: ``{task: DetectionMetrics}`` when task ids were given.
    """

    tpr: float
    fpr: float
    tnr: float
    fnr: float
    balanced_accuracy: float
    mean_detection_time: float
    num_failures: int
    num_successes: int
    per_task: dict[int, "DetectionMetrics"] = field(default_factory=dict)


def _rates(alarm: np.ndarray, lengths: np.ndarray, labels: np.ndarray) -> DetectionMetrics:
    failed = labels == 0
    flagged = alarm >= 0
    n_fail, n_succ = int(failed.sum()), int((~failed).sum())
    tpr = float(flagged[failed].mean()) if n_fail else math.nan
    fpr = float(flagged[~failed].mean()) if n_succ else math.nan
    time = np.where(flagged, alarm / lengths, 1.0)
    return DetectionMetrics(
        tpr=tpr,
        fpr=fpr,
        tnr=1.0 - fpr,
        fnr=1.0 - tpr,
        balanced_accuracy=(tpr + 1.0 - fpr) / 2,
        mean_detection_time=float(time[failed].mean()) if n_fail else math.nan,
        num_failures=n_fail,
        num_successes=n_succ,
    )


def detection_metrics(
    alarm_step: ArrayLike,
    mask: ArrayLike,
    success: ArrayLike,
    task_id: ArrayLike | None = None,
) -> DetectionMetrics:
    """TPR, FPR, TNR, FNR, balanced accuracy and mean detection time of alarms.

    Args:
        alarm_step: ``[B]`` first alarm step per episode (0-based), ``-1`` for none, as returned
            by :func:`first_alarm`.
        mask: ``[B, T]`` bool padding mask (gives the episode lengths).
        success: ``[B]`` labels in {0, 1}.
        task_id: ``[B]`` task ids; when given, ``per_task`` holds the same metrics per task.

    A class with no episode gives ``nan`` for its rates (with a warning).

    Examples:
        >>> import numpy as np
        >>> mask = np.ones((4, 10), dtype=bool)
        >>> m = detection_metrics(np.array([5, -1, 2, -1]), mask, np.array([0, 0, 1, 1]))
        >>> m.tpr, m.fpr, m.balanced_accuracy, m.mean_detection_time
        (0.5, 0.5, 0.5, 0.75)
    """
    where = "detection_metrics: "
    lengths = _check_mask(_to_numpy("mask", mask), where=where)
    alarm = _to_numpy("alarm_step", alarm_step)
    if alarm.ndim != 1 or alarm.shape[0] != lengths.shape[0]:
        raise ValueError(f"{where}alarm_step: expected shape [{lengths.shape[0]}], got {tuple(alarm.shape)}")
    if not np.issubdtype(alarm.dtype, np.integer):
        raise TypeError(f"{where}alarm_step: expected integers, got dtype {alarm.dtype}")
    if ((alarm < -1) | (alarm >= lengths)).any():
        raise ValueError(f"{where}alarm_step: each entry must be -1 or a step within its episode")
    labels = _check_labels(success, lengths.shape[0], where)
    tasks = _check_task_ids(task_id, lengths.shape[0], where)
    if labels.min() == labels.max():
        warnings.warn(f"{where}only {'successes' if labels[0] else 'failures'} given; the other class's rates are nan")
    result = _rates(alarm, lengths, labels)
    if task_id is not None:
        result.per_task = {int(k): _rates(alarm[tasks == k], lengths[tasks == k], labels[tasks == k]) for k in np.unique(tasks)}
    return result
