"""SAFE's evaluation conventions beside the project's, each against a hand computation.

(a) each task's minimum length T_k over all of its rollouts (before the split) instead of the
evaluated split's own; (b) the quantile step round((T - 1) q) instead of min(floor(q T), T - 1);
(c) "by earliest stop" detection: alarms cut at T_k, detection time over T_k.
"""
from __future__ import annotations

import numpy as np
import pytest

from torchrl_tdqc.conformal import evaluate_band, sweep_alpha
from torchrl_tdqc.metrics import (
    detection_metrics,
    expected_calibration_error,
    quantile_indices,
    roc_auc_at_min_length,
    scores_at,
    sequential_brier,
    task_min_lengths,
)


def padded(curves):
    """``[B, T]`` zero-padded scores and mask from a list of per-episode curves."""
    horizon = max(len(c) for c in curves)
    score = np.zeros((len(curves), horizon))
    mask = np.zeros((len(curves), horizon), dtype=bool)
    for i, c in enumerate(curves):
        score[i, : len(c)] = c
        mask[i, : len(c)] = True
    return score, mask


# ------------------------------------------------------------------ (a) T_k before the split
def test_task_min_length_from_all_rollouts_changes_stop_time_metrics_as_computed_by_hand():
    # task 0 has three rollouts: one of length 2 (in train) and the two evaluated here (4 and 5)
    whole_mask = padded([[0] * 2, [0] * 4, [0] * 5])[1]
    t_k = task_min_lengths(whole_mask, np.zeros(3, dtype=np.int64))
    assert t_k == {0: 2}
    failure, mask = padded([[0.1, 0.2, 0.9, 0.9], [0.3, 0.1, 0.5, 0.5, 0.5]])
    success = np.array([0, 1])

    # project default: T_0 = 4 (the split's own minimum); max failure over t < 4 is 0.9 vs 0.5
    # SAFE: T_0 = 2; max over t < 2 is 0.2 (failed) vs 0.3 (successful): the ranking flips
    assert roc_auc_at_min_length(failure, mask, success).pooled == 1.0
    assert roc_auc_at_min_length(failure, mask, success, task_min_length=t_k).pooled == 0.0

    # Brier at the stop time, P(success) = 1 - failure: t = 3 gives (0.1 - 0)^2, (0.5 - 1)^2;
    # t = 1 gives (0.8 - 0)^2, (0.9 - 1)^2
    prob = np.where(mask, 1.0 - failure, 0.0)
    assert sequential_brier(prob, mask, success).stop_time == pytest.approx((0.01 + 0.25) / 2)
    assert sequential_brier(prob, mask, success, task_min_length=t_k).stop_time == pytest.approx((0.64 + 0.01) / 2)
    assert scores_at(prob, mask, at="stop", task_min_length=t_k).tolist() == pytest.approx([0.8, 0.9])


# ------------------------------------------------------------------ (b) quantile step
def test_quantile_indices_safe_convention_is_round_of_t_minus_one_times_q():
    lengths = np.array([10, 10, 4, 6, 7, 1, 10])
    qs = [0.5, 0.25, 0.5, 0.5, 0.5, 0.8, 1.0]
    project = [int(quantile_indices(lengths[i : i + 1], q)[0]) for i, q in enumerate(qs)]
    safe = [int(quantile_indices(lengths[i : i + 1], q, time_index="safe")[0]) for i, q in enumerate(qs)]
    # by hand: floor(5)=5 | floor(2.5)=2 | 2 | 3 | floor(3.5)=3 | min(0, 0)=0 | min(10, 9)=9
    assert project == [5, 2, 2, 3, 3, 0, 9]
    # by hand, half to even: round(4.5)=4 | round(2.25)=2 | round(1.5)=2 | round(2.5)=2 | 3 | 0 | 9
    assert safe == [4, 2, 2, 2, 3, 0, 9]
    # SAFE's own expression, in Python
    assert safe == [round((int(t) - 1) * q) for t, q in zip(lengths, qs)]


def test_roc_auc_at_quantile_reads_safe_step_of_the_task_min_length():
    # T_0 = 5; q = 0.6: project step min(floor(3.0), 4) = 3, SAFE step round(4 * 0.6) = 2
    failure, mask = padded([[0, 0, 0.2, 0.9, 0.9], [0, 0, 0.5, 0.1, 0.1, 0.1]])
    success = np.array([0, 1])
    project = roc_auc_at_min_length(failure, mask, success, quantiles=(0.6,))
    safe = roc_auc_at_min_length(failure, mask, success, quantiles=(0.6,), time_index="safe")
    assert project.at_quantile_pooled[0.6] == 1.0  # 0.9 (failed) above 0.1
    assert safe.at_quantile_pooled[0.6] == 0.0  # 0.2 (failed) below 0.5
    # the other variants do not read a quantile
    assert (project.pooled, project.by_end_pooled) == (safe.pooled, safe.by_end_pooled)


def test_sequential_brier_and_ece_at_a_quantile_follow_the_chosen_convention():
    # one episode of length 10 per label; q = 0.5: project reads t = 5, SAFE t = round(4.5) = 4
    prob = np.array([[0.0] * 4 + [0.6, 0.2] + [0.0] * 4, [0.0] * 4 + [0.7, 0.9] + [0.0] * 4])
    mask = np.ones_like(prob, dtype=bool)
    success = np.array([0, 1])
    project = sequential_brier(prob, mask, success, quantiles=(0.5,)).pooled[0.5]
    safe = sequential_brier(prob, mask, success, quantiles=(0.5,), time_index="safe").pooled[0.5]
    assert project == pytest.approx((0.2**2 + 0.1**2) / 2)
    assert safe == pytest.approx((0.6**2 + 0.3**2) / 2)
    # ten equal-width bins, one prediction each: project reads 0.2 (label 0) and 0.9 (label 1),
    # SAFE 0.6 (label 0) and 0.7 (label 1)
    assert expected_calibration_error(prob, mask, success, at=0.5, num_bins=10) == pytest.approx((0.2 + 0.1) / 2)
    assert expected_calibration_error(prob, mask, success, at=0.5, num_bins=10, time_index="safe") == pytest.approx(
        (0.6 + 0.3) / 2
    )


def test_unknown_conventions_are_refused_naming_the_argument():
    prob, mask = np.full((2, 3), 0.5), np.ones((2, 3), dtype=bool)
    with pytest.raises(ValueError, match="sequential_brier: time_index"):
        sequential_brier(prob, mask, np.array([0, 1]), time_index="paper")
    with pytest.raises(ValueError, match="scores_at: time_index"):
        scores_at(prob, mask, at=0.5, time_index="round")
    with pytest.raises(ValueError, match="detection_metrics: horizon"):
        detection_metrics(np.array([0, -1]), mask, np.array([0, 1]), horizon="end")


# ------------------------------------------------------------------ (c) by earliest stop
def _safe_by_earliest_stop(failure, mask, success, threshold, t_k):
    """SAFE's functional-CP evaluation loop, transcribed: alarms where the (edge-padded) score
    crosses the band, cut at each rollout's task minimum length, failure = positive."""
    lengths = mask.sum(1)
    extended = np.take_along_axis(failure, np.minimum(np.arange(failure.shape[1])[None], lengths[:, None] - 1), 1)
    detection = extended >= threshold
    for i in range(len(detection)):
        detection[i, t_k[i]:] = False
    has = detection.any(1)
    time = np.where(has, detection.argmax(1), t_k) / t_k
    positive = success == 0
    return has[positive].mean(), has[~positive].mean(), time[positive].mean()


def test_detection_by_earliest_stop_matches_hand_computation_and_safe_loop():
    # task 0, T_0 = 4: a failed episode alarmed at t = 2 (counts either way), a failed one alarmed
    # at t = 5 and a successful one alarmed at t = 4 (both past T_0), a successful one unalarmed
    failure, mask = padded([
        [0.1, 0.1, 0.9, 0.9],
        [0.1] * 5 + [0.9] * 3,
        [0.1] * 4 + [0.9] * 2,
        [0.1] * 5,
    ])
    success = np.array([0, 0, 1, 1])
    alarm, own = evaluate_band(0.5, failure, mask, success)
    assert alarm.tolist() == [2, 5, 4, -1]
    # project: both failures caught, times 2/4 and 5/8; the alarmed success is a false positive
    assert (own.tpr, own.fpr, own.mean_detection_time) == (1.0, 0.5, pytest.approx((0.5 + 0.625) / 2))
    _, stop = evaluate_band(0.5, failure, mask, success, np.zeros(4, dtype=np.int64), horizon="stop")
    # SAFE: alarms at t >= 4 are cut; the second failure counts as undetected (time 1.0)
    assert (stop.tpr, stop.fpr, stop.mean_detection_time) == (0.5, 0.0, pytest.approx((0.5 + 1.0) / 2))
    assert (stop.tpr, stop.fpr, stop.mean_detection_time) == pytest.approx(
        _safe_by_earliest_stop(failure, mask, success, 0.5, np.full(4, 4))
    )
    # T_0 from all of the task's rollouts (say 3): the first failure's alarm at t = 2 still counts
    _, early = evaluate_band(0.5, failure, mask, success, np.zeros(4, dtype=np.int64), horizon="stop",
                             task_min_length={0: 3})
    assert (early.tpr, early.mean_detection_time) == (0.5, pytest.approx((2 / 3 + 1.0) / 2))
    assert (early.tpr, early.fpr, early.mean_detection_time) == pytest.approx(
        _safe_by_earliest_stop(failure, mask, success, 0.5, np.full(4, 3))
    )


def test_sweep_alpha_passes_the_detection_horizon_to_every_band():
    rng = np.random.default_rng(0)
    calibration = rng.uniform(0.0, 0.4, size=(60, 12))
    ones = np.ones((60, 12), dtype=bool)
    # failures cross late (after step 8): caught over the episode, not before T_k = 6
    test = np.concatenate([rng.uniform(0.0, 0.4, (20, 12)), np.c_[rng.uniform(0, 0.4, (20, 8)), np.ones((20, 4))]])
    test_mask = np.ones((40, 12), dtype=bool)
    labels = np.r_[np.ones(20), np.zeros(20)].astype(int)
    tasks = np.zeros(40, dtype=np.int64)
    own = sweep_alpha(calibration, ones, test, test_mask, labels, alphas=(0.2,), test_task_id=tasks)
    cut = sweep_alpha(calibration, ones, test, test_mask, labels, alphas=(0.2,), test_task_id=tasks,
                      horizon="stop", test_task_min_length={0: 6})
    assert own.tpr[0] == 1.0
    band = own.bands[0].band()
    expected_tpr, expected_fpr, _ = _safe_by_earliest_stop(test, test_mask, labels, band[None, :], np.full(40, 6))
    assert cut.tpr[0] == pytest.approx(expected_tpr) and cut.fpr[0] == pytest.approx(expected_fpr)
    assert cut.tpr[0] < own.tpr[0]
