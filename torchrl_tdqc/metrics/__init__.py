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

One module per concept, everything re-exported here:

* :mod:`~torchrl_tdqc.metrics.validation`: input checks shared by every metric;
* :mod:`~torchrl_tdqc.metrics.indexing`: episode lengths, ``T_k``, the step read at a time;
* :mod:`~torchrl_tdqc.metrics.brier`: sequential Brier, Brier skill over the task rate;
* :mod:`~torchrl_tdqc.metrics.roc`: ROC-AUC at each task's minimum length;
* :mod:`~torchrl_tdqc.metrics.calibration`: reliability diagram, ECE, Brier decomposition;
* :mod:`~torchrl_tdqc.metrics.detection`: alarms and their detection rates and times;
* :mod:`~torchrl_tdqc.metrics.selection`: the validation metrics that select a predictor, with their direction.
"""
from __future__ import annotations

from torchrl_tdqc.metrics.brier import SequentialBrier, TaskBrierSkill, brier_skill_over_task_rate, sequential_brier
from torchrl_tdqc.metrics.calibration import (
    BrierDecomposition,
    ReliabilityDiagram,
    brier_decomposition,
    expected_calibration_error,
    reliability_diagram,
)
from torchrl_tdqc.metrics.detection import DetectionMetrics, detection_metrics, first_alarm
from torchrl_tdqc.metrics.indexing import (
    DEFAULT_QUANTILES,
    episode_lengths,
    quantile_indices,
    running_max,
    scores_at,
    stop_indices,
    task_min_lengths,
)
from torchrl_tdqc.metrics.roc import READOUTS, RocAuc, roc_auc_at_min_length
from torchrl_tdqc.metrics.selection import SELECTION_METRICS, Metric, resolve_metric
from torchrl_tdqc.metrics.validation import ArrayLike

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
    "sequential_brier",
    "brier_skill_over_task_rate",
    "roc_auc_at_min_length",
    "READOUTS",
    "reliability_diagram",
    "expected_calibration_error",
    "brier_decomposition",
    "first_alarm",
    "detection_metrics",
    "Metric",
    "SELECTION_METRICS",
    "resolve_metric",
]
