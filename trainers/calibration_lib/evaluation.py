"""Scores of a fitted method over padded episodes, and every metric of one evaluated split.

``[B, T]`` in, plain numbers out: what a (seed, method) job reports for one split
(val-seen, unseen, a cross-suite set). Success probabilities feed the Brier/ECE columns,
failure scores the ROC-AUC and the conformal bands.
"""
from __future__ import annotations

import math
import warnings
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase

from torchrl_tdqc.conformal import FunctionalConformalBand, min_calibration_size, sweep_alpha
from torchrl_tdqc.metrics import (
    brier_decomposition,
    brier_skill_over_task_rate,
    expected_calibration_error,
    roc_auc_at_min_length,
    sequential_brier,
)
from torchrl_tdqc.objectives import cumulative_failure_score

__all__ = ["split_arrays", "cumulative_score", "split_metrics", "conformal_metrics"]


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


def split_metrics(
    success_prob: np.ndarray | None,
    failure_score: np.ndarray,
    arrays: dict[str, np.ndarray],
    *,
    quantiles: Sequence[float],
    ece_bins: int = 12,
    base_rate: Mapping[int, float] | None = None,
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
    """
    mask, success, task = arrays["mask"], arrays["success"], arrays["task_id"]
    out: dict[str, Any] = {"num_episodes": int(len(success)), "success_rate": float(success.mean())}
    if success_prob is not None:
        brier = sequential_brier(success_prob, mask, success, task, quantiles=quantiles)
        out["brier_stop"] = brier.stop_time
        out["brier_q"] = {f"{q:g}": v for q, v in brier.pooled.items()}
        out["brier_stop_per_task"] = {str(k): v for k, v in brier.stop_time_per_task.items()}
        out["ece_stop"] = expected_calibration_error(success_prob, mask, success, task, at="stop", num_bins=ece_bins)
        out["ece_q"] = {
            f"{q:g}": expected_calibration_error(success_prob, mask, success, task, at=float(q), num_bins=ece_bins)
            for q in quantiles
        }
        decomposition = brier_decomposition(success_prob, mask, success, task, at="stop", num_bins=ece_bins)
        out["calibration"] = decomposition.calibration
        out["refinement"] = decomposition.refinement
        skill = brier_skill_over_task_rate(success_prob, mask, success, task, base_rate=base_rate)
        out["brier_skill_task"] = _clean(skill.skill)
        # per-task entries only where defined (a one-class task under its oracle rate has none)
        out["brier_skill_task_per_task"] = {str(k): float(v) for k, v in skill.per_task.items() if math.isfinite(v)}
        out["base_rate_oracle_tasks"] = [int(k) for k in skill.oracle_tasks]
    with warnings.catch_warnings():
        # a split with one class gives nan, recorded as such
        warnings.simplefilter("ignore", UserWarning)
        roc = roc_auc_at_min_length(failure_score, mask, success, task, quantiles=quantiles)
    out["roc_auc"] = _clean(roc.pooled)
    out["roc_auc_task_mean"] = _clean(roc.task_mean)
    out["roc_auc_per_task"] = {str(k): float(v) for k, v in roc.per_task.items() if math.isfinite(v)}  # both outcomes
    out["roc_auc_by_end"] = _clean(roc.by_end_pooled)
    # within tasks, the score *at* the first and the last common step instead of the max so far:
    # tells whether the running max (an early high score) or the predictor limits the ranking
    for q, name in ((0.0, "first_step"), (1.0, "at_stop")):
        if q in roc.at_quantile_task_mean:
            out[f"roc_auc_task_mean_{name}"] = _clean(roc.at_quantile_task_mean[q])
    # the other readouts at the stop time (roc_auc_at_min_length's readout): the score itself, its trailing 10-step mean
    for readout in ("at_time", "smoothed"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            other = roc_auc_at_min_length(failure_score, mask, success, task, quantiles=(), readout=readout)
        out[f"roc_auc_{readout}"] = _clean(other.pooled)
        out[f"roc_auc_task_mean_{readout}"] = _clean(other.task_mean)
    out["task_min_length"] = {str(k): v for k, v in roc.task_min_length.items()}
    return out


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
) -> dict[str, Any]:
    """TPR/FPR/detection time on the test split against alpha, and one test episode with its band.

    The functional band is fitted on the *successful* calibration (val-seen) episodes' failure
    curves; alphas that split B is too small for are skipped and listed under ``skipped``.
    The example, at ``example_alpha`` (or the nearest fitted alpha), is the test set's first
    failed episode that the band stops, else its first failed episode, else its first episode.
    """
    n_success = int(calibration["success"].sum())

    def feasible(alpha: float) -> bool:
        if n_success < 2:
            return False
        _, n_b = FunctionalConformalBand(alpha, fit_fraction=fit_fraction).split_sizes(n_success)
        return n_b >= min_calibration_size(alpha)

    usable = [a for a in alphas if feasible(a)]
    out: dict[str, Any] = {"alphas": [], "tpr": [], "fpr": [], "detection_time": [], "skipped": sorted(set(alphas) - set(usable))}
    if not usable:
        return out
    sweep = sweep_alpha(
        calibration_score, calibration["mask"], test_score, test["mask"], test["success"],
        alphas=usable, calibration_success=calibration["success"], fit_fraction=fit_fraction, seed=seed,
    )
    out.update(
        alphas=[float(a) for a in sweep.alphas],
        tpr=[_clean(v) for v in sweep.tpr],
        fpr=[_clean(v) for v in sweep.fpr],
        detection_time=[_clean(v) for v in sweep.mean_detection_time],
    )
    index = int(np.argmin([abs(a - example_alpha) for a in usable]))
    band = sweep.bands[index]
    alarms = band.alarms(test_score, test["mask"])
    failed = np.flatnonzero(test["success"] == 0)
    stopped = failed[alarms[failed] >= 0]
    # an episode the band stops shows what the monitor does; failing that, a missed failure
    row = int(stopped[0]) if stopped.size else int(failed[0]) if failed.size else 0
    length = int(test["mask"][row].sum())
    out["example"] = {
        "episode": int(test["episode"][row]),
        "task_id": int(test["task_id"][row]),
        "success": int(test["success"][row]),
        "alpha": float(usable[index]),
        "stopped_at": int(alarms[row]) if alarms[row] >= 0 else None,
        "failure_score": [float(v) for v in test_score[row, :length]],
        "band": [float(v) for v in band.band(length)],
    }
    return out
