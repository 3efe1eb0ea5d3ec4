"""Calibration of success probabilities at one time: reliability diagram, expected calibration
error (ECE) and the calibration + refinement decomposition of the Brier score."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import numpy as np

from torchrl_tdqc.metrics.brier import _brier
from torchrl_tdqc.metrics.indexing import gather_steps, time_indices
from torchrl_tdqc.metrics.validation import ArrayLike, validate_episodes

__all__ = [
    "ReliabilityDiagram",
    "BrierDecomposition",
    "reliability_diagram",
    "expected_calibration_error",
    "brier_decomposition",
]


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
    time_index: str,
) -> tuple[np.ndarray, np.ndarray]:
    prob, mask, lengths, labels, tasks = validate_episodes(fn, "success_prob", success_prob, mask, success, task_id, True)
    if isinstance(at, str) and at == "all":
        return prob[mask], np.repeat(labels, lengths)
    return gather_steps(prob, time_indices(lengths, tasks, at, task_min_length, f"{fn}: ", time_index)), labels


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
    time_index: str = "project",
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
        time_index: the quantile convention for a quantile ``at``: ``"project"``
            (``min(floor(q T_i), T_i - 1)``) or ``"safe"`` (``round((T_i - 1) q)``).

    Examples:
        >>> import numpy as np
        >>> prob, mask = np.array([[0.1], [0.15], [0.9]]), np.ones((3, 1), dtype=bool)
        >>> rd = reliability_diagram(prob, mask, np.array([0, 1, 1]), num_bins=2)
        >>> rd.mean_prob.tolist(), rd.success_rate.tolist(), rd.count.tolist()
        ([0.125, 0.9], [0.5, 1.0], [2, 1])
    """
    prob, labels = _select(
        "reliability_diagram", success_prob, mask, success, task_id, at, task_min_length, time_index
    )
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
    time_index: str = "project",
) -> float:
    """ECE ``= sum_b (n_b / N) |mean prob_b - success rate_b|`` of success probabilities.

    Takes ``success_prob`` (P(success)); arguments as in :func:`reliability_diagram`.

    Examples:
        >>> import numpy as np
        >>> prob, mask = np.array([[0.1], [0.15], [0.9]]), np.ones((3, 1), dtype=bool)
        >>> round(expected_calibration_error(prob, mask, np.array([0, 1, 1]), num_bins=2), 4)
        0.2833
    """
    prob, labels = _select(
        "expected_calibration_error", success_prob, mask, success, task_id, at, task_min_length, time_index
    )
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
    time_index: str = "project",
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
    prob, labels = _select(
        "brier_decomposition", success_prob, mask, success, task_id, at, task_min_length, time_index
    )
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

