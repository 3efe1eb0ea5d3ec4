"""Failure detection by alarms: the first step a failure score crosses a threshold (a scalar
or a conformal band ``delta_t``, see :mod:`torchrl_tdqc.conformal`) and the detection rates
and times of those alarms."""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np

from torchrl_tdqc.metrics.indexing import stop_indices
from torchrl_tdqc.metrics.validation import (
    ArrayLike,
    check_labels,
    check_mask,
    check_task_ids,
    to_numpy,
    validate_episodes,
)

__all__ = ["DETECTION_HORIZONS", "DetectionMetrics", "first_alarm", "detection_metrics"]

#: Which steps of an episode count for detection: ``"episode"`` (all of them; detection time
#: over the episode's own length) or ``"stop"`` (SAFE's "by earliest stop": only steps before
#: the task's minimum length ``T_k``, detection time over ``min(T_k, T_i)``).
DETECTION_HORIZONS = ("episode", "stop")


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
    score, mask, _, _, _ = validate_episodes("first_alarm", "failure_score", failure_score, mask, None, None, False)
    band = _band_values(threshold, score.shape[1], "first_alarm: ")
    above = mask & (score > band[None, :])
    return np.where(above.any(axis=1), above.argmax(axis=1), -1).astype(np.int64)


def _band_values(threshold: ArrayLike | float, length: int, where: str) -> np.ndarray:
    band = np.asarray(to_numpy("threshold", threshold), dtype=np.float64)
    if band.ndim == 0:
        if np.isnan(band):  # score > NaN is False: a NaN threshold would mean "never alarm"
            raise ValueError(f"{where}threshold is NaN; expected a number (or a [T] band)")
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
        mean_detection_time: mean over *failed* episodes of ``t_alarm / H_i`` (``t_alarm``
            0-based; ``H_i = T_i``, or ``min(T_k, T_i)`` with ``horizon="stop"``), 1.0 for a
            failed episode with no alarm.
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
    *,
    horizon: str = "episode",
    task_min_length: Mapping[int, int] | None = None,
) -> DetectionMetrics:
    """TPR, FPR, TNR, FNR, balanced accuracy and mean detection time of alarms.

    Args:
        alarm_step: ``[B]`` first alarm step per episode (0-based), ``-1`` for none, as returned
            by :func:`first_alarm`.
        mask: ``[B, T]`` bool padding mask (gives the episode lengths).
        success: ``[B]`` labels in {0, 1}.
        task_id: ``[B]`` task ids; when given, ``per_task`` holds the same metrics per task.

    Keyword Args:
        horizon: ``"episode"`` (default): an alarm anywhere in the episode counts and the
            detection time is ``t_alarm / T_i``. ``"stop"``: SAFE's "by earliest stop"
            variant: only alarms at ``t_alarm < min(T_k, T_i)`` count (``T_k`` = the task's
            minimum length), and the detection time is ``t_alarm / min(T_k, T_i)``.
        task_min_length: ``{task: T_k}`` for ``horizon="stop"``; defaults to this batch's
            minimum per task (SAFE takes it over all of a task's rollouts).

    A class with no episode gives ``nan`` for its rates (with a warning).

    Examples:
        >>> import numpy as np
        >>> mask = np.ones((4, 10), dtype=bool)
        >>> m = detection_metrics(np.array([5, -1, 2, -1]), mask, np.array([0, 0, 1, 1]))
        >>> m.tpr, m.fpr, m.balanced_accuracy, m.mean_detection_time
        (0.5, 0.5, 0.5, 0.75)
        >>> s = detection_metrics(np.array([5, -1, 2, -1]), mask, np.array([0, 0, 1, 1]), horizon="stop",
        ...                       task_min_length={0: 4})   # alarms at t >= 4 no longer count
        >>> s.tpr, s.fpr, s.mean_detection_time
        (0.0, 0.5, 1.0)
    """
    where = "detection_metrics: "
    if horizon not in DETECTION_HORIZONS:
        raise ValueError(f"{where}horizon: expected one of {DETECTION_HORIZONS}, got {horizon!r}")
    lengths = check_mask(to_numpy("mask", mask), where=where)
    alarm = to_numpy("alarm_step", alarm_step)
    if alarm.ndim != 1 or alarm.shape[0] != lengths.shape[0]:
        raise ValueError(f"{where}alarm_step: expected shape [{lengths.shape[0]}], got {tuple(alarm.shape)}")
    if not np.issubdtype(alarm.dtype, np.integer):
        raise TypeError(f"{where}alarm_step: expected integers, got dtype {alarm.dtype}")
    if ((alarm < -1) | (alarm >= lengths)).any():
        raise ValueError(f"{where}alarm_step: each entry must be -1 or a step within its episode")
    labels = check_labels(success, lengths.shape[0], where)
    tasks = check_task_ids(task_id, lengths.shape[0], where)
    if horizon == "stop":
        # SAFE cuts the alarm mask at T_k: what happens after the task's minimum length is unseen
        lengths = stop_indices(lengths, tasks, task_min_length) + 1
        alarm = np.where(alarm < lengths, alarm, -1)
    if labels.min() == labels.max():
        warnings.warn(f"{where}only {'successes' if labels[0] else 'failures'} given; the other class's rates are nan")
    result = _rates(alarm, lengths, labels)
    if task_id is not None:
        result.per_task = {int(k): _rates(alarm[tasks == k], lengths[tasks == k], labels[tasks == k]) for k in np.unique(tasks)}
    return result
