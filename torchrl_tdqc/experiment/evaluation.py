"""Scores of a fitted method over padded episodes, every metric of one evaluated split, and the early-stopping score.

``[B, T]`` in, plain numbers out: what a (seed, method) job reports for one split
(val-seen, unseen, a cross-suite set). Success probabilities feed the Brier/ECE columns,
failure scores the ROC-AUC and the conformal bands.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_tdqc.conformal import FunctionalConformalBand, min_calibration_size, sweep_alpha
from sklearn.metrics import roc_auc_score

from torchrl_tdqc.metrics import (
    Metric,
    brier_decomposition,
    brier_skill_over_task_rate,
    episode_lengths,
    expected_calibration_error,
    resolve_metric,
    roc_auc_at_min_length,
    sequential_brier,
    stop_indices,
)
from torchrl_tdqc.objectives import cumulative_failure_score

__all__ = [
    "split_arrays",
    "cumulative_score",
    "split_metrics",
    "evaluation_conventions",
    "within_task_metric",
    "CONVENTIONS",
    "SelectionScore",
    "BandExample",
    "ConformalResult",
    "conformal_metrics",
]


def split_arrays(padded: TensorDictBase) -> dict[str, np.ndarray]:
    """``mask [B, T]``, ``success [B]``, ``task_id [B]`` and ``episode [B]`` of padded episodes."""
    mask = padded.get("mask").reshape(padded.batch_size)
    return {
        "mask": mask.numpy(),
        "success": padded.get("success")[:, 0].reshape(-1).numpy().astype(np.int64),
        "task_id": padded.get("task_id")[:, 0].reshape(-1).numpy().astype(np.int64),
        "episode": padded.get("episode")[:, 0].reshape(-1).numpy().astype(np.int64),
    }


def cumulative_score(state_value: torch.Tensor, padded: TensorDictBase) -> torch.Tensor:
    """SAFE-MLP's cumulative failure score ``[B, T]`` (padding held at 1, so it adds nothing)."""
    mask = padded.get("mask").reshape(padded.batch_size)
    is_init = padded.get("is_init").reshape(padded.batch_size)
    return cumulative_failure_score(torch.where(mask, state_value, torch.ones_like(state_value)), is_init)


def _clean(value: float) -> float:
    return float(value) if value is not None and math.isfinite(float(value)) else math.nan


#: The evaluation conventions and their choices, the project's first (the tables' default); the
#: others are SAFE's: T_k over all of a task's rollouts before the split, the quantile step
#: round((T_k - 1) q), alarms after T_k not counted ("by earliest stop"), and the within-task
#: ROC-AUC read from the running max of the failure score, as SAFE's pooled one is (the project
#: reads the score at T_k itself: chosen on the tuning seed, see the docs' Results page;
#: ``"smoothed"`` is its trailing 10-step mean). Every job records all three readouts; this one
#: picks the within-task columns of the tables.
CONVENTIONS: dict[str, tuple[str, ...]] = {
    "task_min_length": ("split", "dataset"),
    "time_index": ("project", "safe"),
    "detection_horizon": ("episode", "stop"),
    "within_task_readout": ("at_time", "max_so_far", "smoothed"),
}


def within_task_metric(readout: str) -> str:
    """The :func:`split_metrics` key of the within-task ROC-AUC read through ``readout``.

    Examples:
        >>> within_task_metric("max_so_far"), within_task_metric("at_time")
        ('roc_auc_task_mean', 'roc_auc_task_mean_at_time')
    """
    choices = CONVENTIONS["within_task_readout"]
    if readout not in choices:
        raise ValueError(f"evaluation.conventions.within_task_readout={readout!r}; expected one of {choices}")
    return "roc_auc_task_mean" if readout == "max_so_far" else f"roc_auc_task_mean_{readout}"


def evaluation_conventions(conventions: Mapping[str, str] | None = None) -> dict[str, str]:
    """The evaluation conventions with the project's defaults filled in, checked.

    Examples:
        >>> evaluation_conventions({"time_index": "safe"})  # doctest: +NORMALIZE_WHITESPACE
        {'task_min_length': 'split', 'time_index': 'safe', 'detection_horizon': 'episode',
         'within_task_readout': 'at_time'}
    """
    given = dict(conventions or {})
    unknown = sorted(set(given) - set(CONVENTIONS))
    if unknown:
        raise ValueError(f"evaluation.conventions: unknown keys {unknown}; expected some of {sorted(CONVENTIONS)}")
    out = {}
    for key, choices in CONVENTIONS.items():
        value = given.get(key, choices[0])
        if value not in choices:
            raise ValueError(f"evaluation.conventions.{key}={value!r}; expected one of {choices}")
        out[key] = value
    return out


def split_metrics(
    success_prob: np.ndarray | None,
    failure_score: np.ndarray,
    arrays: dict[str, np.ndarray],
    *,
    quantiles: Sequence[float],
    ece_bins: int = 12,
    base_rate: Mapping[int, float] | None = None,
    task_min_length: Mapping[int, int] | None = None,
    time_index: str = "project",
) -> dict[str, Any]:
    """Every number of one split.

    Keys: ``brier_stop`` (Brier at each task's minimum length, the table's "stop time"),
    ``brier_q`` ``{q: Brier}``, ``ece_stop``, ``ece_q``, ``calibration``/``refinement`` (the
    two-term decomposition at stop time), ``roc_auc`` (pooled ROC-AUC of the max failure score
    before each task's minimum length, failure = positive), ``roc_auc_task_mean``,
    ``roc_auc_task_mean_first_step`` and ``roc_auc_task_mean_at_stop`` (within tasks, the score at step 0
    and at the stop time rather than the max so far), ``roc_auc_per_task``, ``roc_auc_by_end``, ``num_episodes``, ``success_rate``, and ``brier_skill_task`` (Brier skill at
    stop time over each task's base rate, :func:`~torchrl_tdqc.metrics.brier_skill_over_task_rate`;
    ``base_rate`` gives the rates of the tasks seen in training, the seen-train per-task success
    rates; tasks not in it, the unseen ones, get the oracle rate of the evaluated episodes, so a
    positive skill there means the history adds more than knowing the task's true rate). Brier
    and ECE entries are absent without ``success_prob`` (SAFE-MLP). A one-class split gives
    ``nan`` ROC-AUC.

    ``task_min_length`` (``{task: T_k}``, default: this split's minimum per task) and ``time_index``
    (``"project"`` or SAFE's ``"safe"``) are the evaluation conventions of every stop-time and
    quantile-time number (see the docs' Evaluation conventions).
    """
    mask, success, task = arrays["mask"], arrays["success"], arrays["task_id"]
    conv = {"task_min_length": task_min_length, "time_index": time_index}
    out: dict[str, Any] = {"num_episodes": int(len(success)), "success_rate": float(success.mean())}
    if success_prob is not None:
        brier = sequential_brier(success_prob, mask, success, task, quantiles=quantiles, **conv)
        out["brier_stop"] = brier.stop_time
        out["brier_q"] = dict(brier.pooled)
        out["brier_stop_per_task"] = dict(brier.stop_time_per_task)
        out["ece_stop"] = expected_calibration_error(success_prob, mask, success, task, at="stop", num_bins=ece_bins, **conv)
        out["ece_q"] = {
            float(q): expected_calibration_error(success_prob, mask, success, task, at=float(q), num_bins=ece_bins, **conv)
            for q in quantiles
        }
        decomposition = brier_decomposition(success_prob, mask, success, task, at="stop", num_bins=ece_bins, **conv)
        out["calibration"] = decomposition.calibration
        out["refinement"] = decomposition.refinement
        skill = brier_skill_over_task_rate(success_prob, mask, success, task, base_rate=base_rate, **conv)
        out["brier_skill_task"] = _clean(skill.skill)
        # per-task entries only where defined (a one-class task under its oracle rate has none)
        out["brier_skill_task_per_task"] = {int(k): float(v) for k, v in skill.per_task.items() if math.isfinite(v)}
        out["base_rate_oracle_tasks"] = [int(k) for k in skill.oracle_tasks]
    with warnings.catch_warnings():
        # a split with one class gives nan, recorded as such
        warnings.simplefilter("ignore", UserWarning)
        roc = roc_auc_at_min_length(failure_score, mask, success, task, quantiles=quantiles, **conv)
    out["roc_auc"] = _clean(roc.pooled)
    out["roc_auc_task_mean"] = _clean(roc.task_mean)
    out["roc_auc_per_task"] = {int(k): float(v) for k, v in roc.per_task.items() if math.isfinite(v)}  # both outcomes
    out["roc_auc_by_end"] = _clean(roc.by_end_pooled)
    # within tasks, the score *at* the first and the last common step instead of the max so far:
    # tells whether the running max (an early high score) or the predictor limits the ranking
    for q, name in ((0.0, "first_step"), (1.0, "at_stop")):
        if q in roc.at_quantile_task_mean:
            out[f"roc_auc_task_mean_{name}"] = _clean(roc.at_quantile_task_mean[q])
    # the other readouts at the stop time (roc_auc_at_min_length's readout): the score itself, its trailing 10-step mean
    for readout in CONVENTIONS["within_task_readout"]:
        if readout == "max_so_far":  # the main entries above
            continue
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            other = roc_auc_at_min_length(failure_score, mask, success, task, quantiles=(), readout=readout, **conv)
        out[f"roc_auc_{readout}"] = _clean(other.pooled)
        out[within_task_metric(readout)] = _clean(other.task_mean)
    out["task_min_length"] = dict(roc.task_min_length)
    return out


class SelectionScore:
    """The early-stopping score of a job: its selection metric alone, on the val-seen episodes.

    :func:`split_metrics` computes every number of a split (ECE at each quantile, the Brier
    decomposition, three ROC-AUC variants); early stopping reads one of them after every
    epoch. This computes only that one, with the same arithmetic (the same numbers to the
    last digit), from indices built once per job: each episode's stop time
    ``min(T_k, T_i) - 1`` (``T_k``: its task's shortest val-seen episode) and the steps
    before it.

    Keyword Args:
        metric: a :class:`~torchrl_tdqc.metrics.Metric` or its name: ``"brier"`` (Brier at stop
            time), ``"roc_auc"`` (pooled ROC-AUC of the max failure score before the stop time) or
            ``"roc_auc_task_mean"`` (its mean over the tasks with both outcomes); see
            :func:`~torchrl_tdqc.experiment.methods.selection_metric`.
        has_brier: whether the predictor's ``state_value`` is P(success); otherwise its
            failure score is SAFE-MLP's cumulative score (:func:`cumulative_score`) and the
            metric must be a ROC-AUC.
        arrays: :func:`split_arrays` of the val-seen episodes.

    Calling it with ``(state_value, val)``, the predictor's ``[B, T]`` output on ``val`` (the
    ``[B, T]`` padded val-seen episodes, e.g. :func:`~torchrl_tdqc.training.predict_padded`),
    returns the value to minimise, :meth:`Metric.loss <torchrl_tdqc.metrics.Metric.loss>` (the
    Brier, or minus the ROC-AUC); ``inf`` where undefined.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> mask = torch.tensor([[True, True, True], [True, True, False]])
        >>> val = TensorDict({"mask": mask, "success": torch.tensor([[1.0] * 3, [0.0] * 3]),
        ...                   "task_id": torch.zeros(2, 3, dtype=torch.long),
        ...                   "episode": torch.tensor([[0] * 3, [1] * 3])}, [2, 3])
        >>> prob = torch.tensor([[0.5, 0.8, 0.9], [0.5, 0.4, 0.0]])
        >>> score = SelectionScore(metric="brier", has_brier=True, arrays=split_arrays(val))
        >>> round(score(prob, val), 4)  # stop time t = 1 for both: ((0.8 - 1)^2 + 0.4^2) / 2
        0.1
        >>> SelectionScore(metric="roc_auc", has_brier=True, arrays=split_arrays(val))(prob, val)
        -1.0
    """

    def __init__(self, *, metric: Metric | str, has_brier: bool, arrays: Mapping[str, np.ndarray]) -> None:
        metric = resolve_metric(metric, where="SelectionScore: metric")
        if metric.needs_probability and not has_brier:
            raise ValueError(f"SelectionScore: metric={metric.name!r} needs a predictor of P(success) (has_brier=True)")
        self.metric, self.has_brier = metric, has_brier
        mask = np.asarray(arrays["mask"], dtype=bool)
        self._labels = np.asarray(arrays["success"], dtype=np.int64)
        tasks = np.asarray(arrays["task_id"], dtype=np.int64)
        self._stop = stop_indices(episode_lengths(mask), tasks)
        self._rows = np.arange(mask.shape[0])
        self._mask = mask
        self._before_stop = mask & (np.arange(mask.shape[1])[None, :] <= self._stop[:, None])
        self._task_rows = [tasks == k for k in np.unique(tasks)]

    def _auc(self, failure: np.ndarray, rows: np.ndarray | slice = slice(None)) -> float:
        labels = self._labels[rows]
        if labels.min() == labels.max():
            return math.nan
        return float(roc_auc_score(1 - labels, failure[rows]))

    def __call__(self, state_value: torch.Tensor, val: TensorDictBase) -> float:
        value = state_value.reshape(val.batch_size)
        if self.has_brier:
            prob = value.double().numpy()
            failure = 1.0 - prob
        else:
            failure = cumulative_score(value, val).double().numpy()
        if not np.isfinite(failure[self._mask]).all():
            raise ValueError("SelectionScore: the predictor gave non-finite values on unpadded val-seen steps")
        if self.metric.name == "brier":
            value = float(np.mean((prob[self._rows, self._stop] - self._labels) ** 2))
        else:
            at_stop = np.where(self._before_stop, failure, -np.inf).max(axis=1)
            if self.metric.name == "roc_auc":
                value = self._auc(at_stop)
            else:
                per_task = [v for v in (self._auc(at_stop, rows) for rows in self._task_rows) if not math.isnan(v)]
                value = float(np.mean(per_task)) if per_task else math.nan
        chosen = self.metric.loss(value)
        return math.inf if math.isnan(chosen) else chosen


@dataclass
class BandExample:
    """One test episode with its failure-score curve ``[T_i]`` and the band ``[T_i]`` it was checked against."""

    episode: int
    task_id: int
    success: int
    alpha: float
    stopped_at: int | None
    failure_score: list[float]
    band: list[float]


@dataclass
class ConformalResult:
    """The functional band's alarm rates on one test split, against alpha.

    Attributes:
        alphas: the fitted alphas ``[A]`` (those split B of the band has enough successes for).
        tpr, fpr: ``[A]`` share of failed / successful test episodes stopped.
        detection_time: ``[A]`` mean first-alarm step of the stopped failures.
        skipped: the asked-for alphas that could not be fitted.
        example: one test episode and its band (``None`` when no alpha could be fitted).
    """

    alphas: list[float] = field(default_factory=list)
    tpr: list[float] = field(default_factory=list)
    fpr: list[float] = field(default_factory=list)
    detection_time: list[float] = field(default_factory=list)
    skipped: list[float] = field(default_factory=list)
    example: BandExample | None = None


def conformal_metrics(
    calibration_score: np.ndarray,
    calibration: dict[str, np.ndarray],
    test_score: np.ndarray,
    test: dict[str, np.ndarray],
    *,
    alphas: Sequence[float],
    fit_fraction: float,
    seed: int,
    example_alpha: float,
    horizon: str = "episode",
    test_task_min_length: Mapping[int, int] | None = None,
) -> ConformalResult:
    """TPR/FPR/detection time on the test split against alpha, and one test episode with its band.

    The functional band is fitted on the *successful* calibration (val-seen) episodes' failure
    curves; alphas that split B is too small for are skipped and listed under ``skipped``.
    The example, at ``example_alpha`` (or the nearest fitted alpha), is the test set's first
    failed episode that the band stops, else its first failed episode, else its first episode.
    ``horizon="stop"`` (with ``test_task_min_length``) is SAFE's "by earliest stop" detection:
    alarms after the task's minimum length do not count (see :func:`~torchrl_tdqc.conformal.sweep_alpha`).
    """
    n_success = int(calibration["success"].sum())

    def feasible(alpha: float) -> bool:
        if n_success < 2:
            return False
        _, n_b = FunctionalConformalBand(alpha, fit_fraction=fit_fraction).split_sizes(n_success)
        return n_b >= min_calibration_size(alpha)

    usable = [a for a in alphas if feasible(a)]
    skipped = sorted(set(alphas) - set(usable))
    if not usable:
        return ConformalResult(skipped=skipped)
    sweep = sweep_alpha(
        calibration_score, calibration["mask"], test_score, test["mask"], test["success"],
        alphas=usable, calibration_success=calibration["success"], fit_fraction=fit_fraction, seed=seed,
        horizon=horizon, test_task_min_length=test_task_min_length,
    )

    index = int(np.argmin([abs(a - example_alpha) for a in usable]))
    band = sweep.bands[index]
    alarms = band.alarms(test_score, test["mask"])
    failed = np.flatnonzero(test["success"] == 0)
    stopped = failed[alarms[failed] >= 0]
    # an episode the band stops shows what the monitor does; failing that, a missed failure
    row = int(stopped[0]) if stopped.size else int(failed[0]) if failed.size else 0
    length = int(test["mask"][row].sum())
    example = BandExample(
        episode=int(test["episode"][row]), task_id=int(test["task_id"][row]), success=int(test["success"][row]),
        alpha=float(usable[index]), stopped_at=int(alarms[row]) if alarms[row] >= 0 else None,
        failure_score=[float(v) for v in test_score[row, :length]], band=[float(v) for v in band.band(length)],
    )
    return ConformalResult(
        alphas=[float(a) for a in sweep.alphas], tpr=[_clean(v) for v in sweep.tpr], fpr=[_clean(v) for v in sweep.fpr],
        detection_time=[_clean(v) for v in sweep.mean_detection_time], skipped=skipped, example=example,
    )
