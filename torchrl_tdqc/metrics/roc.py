"""ROC-AUC of failure scores at each task's minimum length (failure = positive class), with the
"by end" and instantaneous-at-a-quantile variants."""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Literal, Mapping, Sequence

import numpy as np
from sklearn.metrics import roc_auc_score

from torchrl_tdqc.metrics.indexing import (
    DEFAULT_QUANTILES,
    check_time_index,
    gather_steps,
    prefix_max,
    quantile_indices,
    stop_indices,
)
from torchrl_tdqc.metrics.validation import ArrayLike, check_quantiles, validate_episodes

__all__ = ["READOUTS", "RocAuc", "roc_auc_at_min_length"]

#: How :func:`roc_auc_at_min_length` reads one score per episode at a step ``t_i``.
READOUTS = ("max_so_far", "at_time", "smoothed")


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


def _readout(score: np.ndarray, mask: np.ndarray, upto: np.ndarray, readout: str, window: int) -> np.ndarray:
    """One score per episode at step ``upto_i``: the running max, the score itself, or its
    trailing mean over the last ``window`` real steps (fewer at the start of the episode)."""
    if readout == "max_so_far":
        return prefix_max(score, mask, upto)
    if readout == "at_time":
        return gather_steps(score, upto)
    # cumulative sums over real steps only, so padding never enters a mean
    csum = np.concatenate([np.zeros((score.shape[0], 1)), np.cumsum(np.where(mask, score, 0.0), axis=1)], axis=1)
    start = np.maximum(upto - window + 1, 0)
    rows = np.arange(score.shape[0])
    return (csum[rows, upto + 1] - csum[rows, start]) / (upto + 1 - start)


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
    time_index: str = "project",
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
        task_min_length: ``{task: T_k}``; defaults to this batch's minimum per task. SAFE takes
            ``T_k`` over all of a task's rollouts before the split: pass
            :func:`~torchrl_tdqc.metrics.task_min_lengths` of the whole dataset for that.
        time_index: the instantaneous variant's step, ``"project"``:
            ``min(floor(q T_k), T_k - 1, T_i - 1)``, or ``"safe"``: ``round((min(T_k, T_i) - 1) q)``
            (SAFE's ``round((T_k - 1) q)``; ``T_k <= T_i`` whenever ``T_k`` is a minimum over
            rollouts that include episode ``i``).
        readout: ``"max_so_far"`` (default), ``"at_time"`` or ``"smoothed"`` (see above).
        window: the trailing window of ``readout="smoothed"``, in steps (>= 1). Defaults to 10.

    Raises:
        ValueError: an unknown ``readout`` or ``time_index``, or a ``window`` that is not an
            int >= 1 (besides the input checks shared by every metric).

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
    quantiles = check_quantiles(quantiles, fn)
    check_time_index(time_index, fn)
    score, mask, lengths, labels, tasks = validate_episodes(
        "roc_auc_at_min_length", "failure_score", failure_score, mask, success, task_id, False
    )
    if task_min_length is None:
        task_min_length = {int(k): int(lengths[tasks == k].min()) for k in np.unique(tasks)}
    stop = stop_indices(lengths, tasks, task_min_length)
    at_min = _readout(score, mask, stop, readout, int(window))
    by_end = _readout(score, mask, lengths - 1, readout, int(window))
    t_k = stop + 1  # min(T_k, T_i)
    at_q = {q: gather_steps(score, quantile_indices(t_k, q, time_index=time_index)) for q in quantiles}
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

