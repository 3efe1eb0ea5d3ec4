"""Metrics cross-checked against scikit-learn and plain-loop reimplementations."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from sklearn.metrics import brier_score_loss, roc_auc_score

from torchrl_tdqc.metrics import (
    brier_decomposition,
    brier_skill_over_task_rate,
    detection_metrics,
    episode_lengths,
    expected_calibration_error,
    first_alarm,
    reliability_diagram,
    roc_auc_at_min_length,
    running_max,
    scores_at,
    sequential_brier,
    task_min_lengths,
)

QUANTILES = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)


def make_batch(seed: int, batch: int = 40, horizon: int = 30, num_tasks: int = 3, pad_value=np.nan):
    """Random padded episodes with both classes in every task; padding holds ``pad_value``."""
    rng = np.random.default_rng(seed)
    lengths = rng.integers(1, horizon + 1, size=batch)
    lengths[0] = horizon
    mask = np.arange(horizon)[None, :] < lengths[:, None]
    prob = rng.uniform(0, 1, size=(batch, horizon))
    prob[~mask] = pad_value
    tasks = np.arange(batch) % num_tasks
    labels = rng.integers(0, 2, size=batch)
    labels[:num_tasks] = 0
    labels[num_tasks : 2 * num_tasks] = 1
    return prob, mask, labels, tasks, lengths


def loop_index(length: int, q: float) -> int:
    return min(int(math.floor(q * length)), length - 1)


# ----------------------------------------------------------------------------------------
# Brier
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sequential_brier_matches_sklearn(seed):
    prob, mask, labels, tasks, lengths = make_batch(seed)
    res = sequential_brier(prob, mask, labels, tasks, quantiles=QUANTILES)
    for q in QUANTILES:
        vec = np.array([prob[i, loop_index(lengths[i], q)] for i in range(len(labels))])
        assert res.pooled[q] == pytest.approx(brier_score_loss(labels, vec), abs=1e-12)
        for k in range(3):
            sel = tasks == k
            assert res.per_task[k][q] == pytest.approx(brier_score_loss(labels[sel], vec[sel]), abs=1e-12)
    t_min = {k: int(lengths[tasks == k].min()) for k in range(3)}
    assert res.task_min_length == t_min
    stop_vec = np.array([prob[i, t_min[tasks[i]] - 1] for i in range(len(labels))])
    assert res.stop_time == pytest.approx(brier_score_loss(labels, stop_vec), abs=1e-12)
    for k in range(3):
        sel = tasks == k
        assert res.stop_time_per_task[k] == pytest.approx(brier_score_loss(labels[sel], stop_vec[sel]), abs=1e-12)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_brier_skill_over_task_rate_matches_sklearn(seed):
    prob, mask, labels, tasks, lengths = make_batch(seed)
    t_min = {k: int(lengths[tasks == k].min()) for k in range(3)}
    stop_vec = np.array([prob[i, t_min[tasks[i]] - 1] for i in range(len(labels))])
    given = {0: 0.3, 2: 0.8}  # task 1 gets its oracle rate
    rates = {0: 0.3, 1: labels[tasks == 1].mean(), 2: 0.8}
    base_vec = np.array([rates[k] for k in tasks])
    res = brier_skill_over_task_rate(prob, mask, labels, tasks, base_rate=given)
    assert res.oracle_tasks == [1]
    assert res.brier == pytest.approx(brier_score_loss(labels, stop_vec), abs=1e-12)
    assert res.base_brier == pytest.approx(brier_score_loss(labels, base_vec), abs=1e-12)
    assert res.skill == pytest.approx(1 - brier_score_loss(labels, stop_vec) / brier_score_loss(labels, base_vec))
    for k in range(3):
        sel = tasks == k
        expected = 1 - brier_score_loss(labels[sel], stop_vec[sel]) / brier_score_loss(labels[sel], base_vec[sel])
        assert res.per_task[k] == pytest.approx(expected, abs=1e-12)


def test_brier_skill_by_hand_and_its_fixed_points():
    mask = np.ones((4, 2), dtype=bool)
    labels, tasks = np.array([1, 0, 1, 1]), np.array([0, 0, 1, 1])
    # stop time is step 1; task 0: errors 0.2^2 + 0.4^2 = 0.2 against 0.5^2 * 2 = 0.5 (oracle rate 0.5);
    # task 1: errors 0.1^2 * 2 = 0.02 against the given rate 0.6: 0.4^2 * 2 = 0.32
    prob = np.array([[0.0, 0.8], [0.0, 0.4], [0.0, 0.9], [0.0, 0.9]])
    res = brier_skill_over_task_rate(prob, mask, labels, tasks, base_rate={1: 0.6})
    assert res.brier == pytest.approx(0.22 / 4) and res.base_brier == pytest.approx(0.82 / 4)
    assert res.skill == pytest.approx(1 - 0.22 / 0.82)
    assert res.per_task == pytest.approx({0: 1 - 0.2 / 0.5, 1: 1 - 0.02 / 0.32})
    # the oracle per-task rate itself has skill 0; a perfect predictor has skill 1
    rate = np.where(tasks == 0, 0.5, 1.0)[:, None].repeat(2, 1)
    assert brier_skill_over_task_rate(rate, mask, labels, tasks).per_task[0] == pytest.approx(0.0)
    perfect = labels[:, None].repeat(2, 1).astype(float)
    assert brier_skill_over_task_rate(perfect, mask, labels, tasks, base_rate={0: 0.5, 1: 0.6}).skill == 1.0
    # a one-class task under its oracle rate has nothing to beat: nan
    assert math.isnan(brier_skill_over_task_rate(perfect, mask, labels, tasks).per_task[1])
    with pytest.raises(ValueError, match="base_rate must lie in"):
        brier_skill_over_task_rate(perfect, mask, labels, tasks, base_rate={0: 1.5})


def test_sequential_brier_external_min_length_is_clamped():
    prob, mask, labels, tasks, lengths = make_batch(3)
    given_min = {0: 1000, 1: 2, 2: 5}
    res = sequential_brier(prob, mask, labels, tasks, task_min_length=given_min)
    index = [min(given_min[tasks[i]], lengths[i]) - 1 for i in range(len(labels))]
    vec = prob[np.arange(len(labels)), index]
    assert res.stop_time == pytest.approx(brier_score_loss(labels, vec), abs=1e-12)


def test_torch_and_numpy_inputs_agree():
    prob, mask, labels, tasks, _ = make_batch(4)
    a = sequential_brier(prob, mask, labels, tasks)
    b = sequential_brier(
        torch.from_numpy(prob).unsqueeze(-1), torch.from_numpy(mask), torch.from_numpy(labels).float(), torch.from_numpy(tasks)
    )
    assert a.pooled == pytest.approx(b.pooled) and a.stop_time == pytest.approx(b.stop_time)


def test_quantile_time_index_exact():
    # T = 5: q = 0.5 -> floor(2.5) = 2; q = 1 -> clamped to 4.
    score = np.arange(5.0)[None, :]
    mask = np.ones((1, 5), dtype=bool)
    assert scores_at(score, mask, at=0.5).tolist() == [2.0]
    assert scores_at(score, mask, at=1.0).tolist() == [4.0]
    assert scores_at(score, mask, at="end").tolist() == [4.0]
    assert task_min_lengths(np.array([[1, 1, 0], [1, 1, 1]], dtype=bool)) == {0: 2}


def test_running_max_pads_with_last_value():
    out = running_max(np.array([[0.3, 0.1, 0.7, -5.0], [0.2, 0.0, 0.0, 0.0]]), np.array([[1, 1, 1, 0], [1, 0, 0, 0]], dtype=bool))
    np.testing.assert_allclose(out, [[0.3, 0.3, 0.7, 0.7], [0.2, 0.2, 0.2, 0.2]])


# ----------------------------------------------------------------------------------------
# ROC-AUC
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_roc_auc_matches_sklearn(seed):
    score, mask, labels, tasks, lengths = make_batch(seed)
    res = roc_auc_at_min_length(score, mask, labels, tasks, quantiles=QUANTILES)
    n = len(labels)
    t_min = {k: int(lengths[tasks == k].min()) for k in range(3)}
    at_min = np.array([max(score[i, : t_min[tasks[i]]]) for i in range(n)])
    by_end = np.array([max(score[i, : lengths[i]]) for i in range(n)])
    failed = 1 - labels
    assert res.pooled == pytest.approx(roc_auc_score(failed, at_min))
    assert res.by_end_pooled == pytest.approx(roc_auc_score(failed, by_end))
    per_task = [roc_auc_score(failed[tasks == k], at_min[tasks == k]) for k in range(3)]
    assert [res.per_task[k] for k in range(3)] == pytest.approx(per_task)
    assert res.task_mean == pytest.approx(np.mean(per_task))
    per_task_end = [roc_auc_score(failed[tasks == k], by_end[tasks == k]) for k in range(3)]
    assert res.by_end_task_mean == pytest.approx(np.mean(per_task_end))
    for q in QUANTILES:
        vec = np.array([score[i, loop_index(t_min[tasks[i]], q)] for i in range(n)])
        assert res.at_quantile_pooled[q] == pytest.approx(roc_auc_score(failed, vec))
        pt = [roc_auc_score(failed[tasks == k], vec[tasks == k]) for k in range(3)]
        assert res.at_quantile_task_mean[q] == pytest.approx(np.mean(pt))


def test_min_length_removes_the_length_leak():
    # Failures are long and only rise after the successes have ended: "by end" sees a perfect
    # separation that is pure length; at the minimum length the score carries no signal.
    horizon = 20
    mask = np.zeros((4, horizon), dtype=bool)
    mask[:2, :] = True
    mask[2:, :5] = True
    score = np.full((4, horizon), 0.1)
    score[:2, 10:] = 0.9
    score[0, 0] = 0.2  # failure 0 above both successes, failure 1 tied with them
    labels = np.array([0, 0, 1, 1])
    res = roc_auc_at_min_length(score, mask, labels)
    assert res.by_end_pooled == 1.0
    assert res.pooled == pytest.approx(0.75)


def _readout_case():
    # one task, T_k = 4 (stop index 3); padding holds 99 so any leak of it would show
    score = np.full((4, 6), 99.0)
    score[0, :6] = [0.9, 0.2, 0.2, 0.3, 0.4, 0.5]  # failure with an early spike
    score[1, :4] = [0.1, 0.6, 0.7, 0.8]  # failure
    score[2, :5] = [0.8, 0.3, 0.2, 0.1, 0.0]  # success with an early spike
    score[3, :4] = [0.2, 0.4, 0.5, 0.5]  # success
    mask = np.arange(6)[None, :] < np.array([6, 4, 5, 4])[:, None]
    return score, mask, np.array([0, 0, 1, 1])


@pytest.mark.parametrize(
    "readout, window, at_min, by_end",
    [
        # at step 3: max so far 0.9, 0.8 | 0.8, 0.5 -> pairs 1 + 1 + 0.5 + 1; by end the same maxima
        ("max_so_far", 10, 3.5 / 4, 3.5 / 4),
        # at step 3: 0.3, 0.8 | 0.1, 0.5 -> 1 + 0 + 1 + 1; by end 0.5, 0.8 | 0.0, 0.5 -> 1 + 0.5 + 1 + 1
        ("at_time", 10, 3 / 4, 3.5 / 4),
        # steps 0-3 mean: 0.4, 0.55 | 0.35, 0.4 -> 1 + 0.5 + 1 + 1; by end (steps 2-5, 0-3, 1-4, 0-3):
        # 0.35, 0.55 | 0.15, 0.4 -> 1 + 0 + 1 + 1
        ("smoothed", 4, 3.5 / 4, 3 / 4),
        # a window longer than the prefix averages what there is: steps 0-3 again at the stop time
        ("smoothed", 10, 3.5 / 4, None),
        # steps 1-3: 0.233, 0.7 | 0.2, 0.467 -> 1 + 0 + 1 + 1
        ("smoothed", 3, 3 / 4, None),
    ],
)
def test_roc_auc_readouts_by_hand(readout, window, at_min, by_end):
    score, mask, labels = _readout_case()
    res = roc_auc_at_min_length(score, mask, labels, readout=readout, window=window)
    assert res.pooled == pytest.approx(at_min)
    assert res.task_mean == pytest.approx(at_min)
    if by_end is not None:
        assert res.by_end_pooled == pytest.approx(by_end)
    # the instantaneous variant does not depend on the readout
    default = roc_auc_at_min_length(score, mask, labels)
    assert res.at_quantile_pooled == default.at_quantile_pooled


@pytest.mark.parametrize("kwargs, match", [({"readout": "max"}, "readout='max'"), ({"window": 0}, "window=0"),
                                           ({"window": 2.5}, "window=2.5"), ({"window": True}, "window=True")])
def test_roc_auc_readout_bad_input(kwargs, match):
    score, mask, labels = _readout_case()
    with pytest.raises(ValueError, match=match):
        roc_auc_at_min_length(score, mask, labels, **kwargs)


def test_one_class_gives_nan_and_warning():
    score, mask, _, tasks, _ = make_batch(0)
    labels = np.ones(len(tasks), dtype=int)
    with pytest.warns(UserWarning, match="one class only"):
        res = roc_auc_at_min_length(score, mask, labels, tasks)
    assert math.isnan(res.pooled) and math.isnan(res.task_mean)


def test_task_mean_skips_one_class_tasks():
    score, mask, labels, tasks, _ = make_batch(1, num_tasks=3)
    labels = labels.copy()
    labels[tasks == 2] = 1
    with pytest.warns(UserWarning, match=r"tasks \[2\] have one class only") as record:
        res = roc_auc_at_min_length(score, mask, labels, tasks)
    assert len(record) == 1
    assert math.isnan(res.per_task[2])
    assert res.task_mean == pytest.approx(np.mean([res.per_task[0], res.per_task[1]]))


# ----------------------------------------------------------------------------------------
# ECE, reliability, decomposition
# ----------------------------------------------------------------------------------------
def loop_ece_and_bins(prob, labels, num_bins):
    bins = [[] for _ in range(num_bins)]
    for p, y in zip(prob, labels):
        b = min(int(p * num_bins), num_bins - 1)
        bins[b].append((p, y))
    ece, cal, ref, binned_pred = 0.0, 0.0, 0.0, np.empty(len(prob))
    for b in bins:
        if not b:
            continue
        ps, ys = np.array([x[0] for x in b]), np.array([x[1] for x in b])
        w = len(b) / len(prob)
        ece += w * abs(ps.mean() - ys.mean())
        cal += w * (ps.mean() - ys.mean()) ** 2
        ref += w * ys.mean() * (1 - ys.mean())
    for i, p in enumerate(prob):
        b = min(int(p * num_bins), num_bins - 1)
        binned_pred[i] = np.mean([x[0] for x in bins[b]])
    return ece, cal, ref, binned_pred


@pytest.mark.parametrize("at", [0.0, 0.6, 1.0, "stop"])
def test_ece_and_decomposition_match_loops(at):
    prob, mask, labels, tasks, _ = make_batch(5, batch=200)
    selected = scores_at(prob, mask, tasks, at=at)
    ece_ref, cal_ref, ref_ref, binned_pred = loop_ece_and_bins(selected, labels, 12)
    assert expected_calibration_error(prob, mask, labels, tasks, at=at) == pytest.approx(ece_ref, abs=1e-12)
    d = brier_decomposition(prob, mask, labels, tasks, at=at)
    assert d.calibration == pytest.approx(cal_ref, abs=1e-12)
    assert d.refinement == pytest.approx(ref_ref, abs=1e-12)
    # The decomposition adds up to the Brier of the bin-mean predictor (sklearn).
    assert d.calibration + d.refinement == pytest.approx(brier_score_loss(labels, binned_pred), abs=1e-12)
    assert d.binned_brier == pytest.approx(brier_score_loss(labels, binned_pred), abs=1e-12)
    assert d.brier == pytest.approx(brier_score_loss(labels, selected), abs=1e-12)
    assert d.within_bin == pytest.approx(d.brier - d.binned_brier)


def test_all_steps_selection():
    prob, mask, labels, tasks, lengths = make_batch(6)
    flat_p = np.concatenate([prob[i, : lengths[i]] for i in range(len(labels))])
    flat_y = np.concatenate([np.full(lengths[i], labels[i]) for i in range(len(labels))])
    d = brier_decomposition(prob, mask, labels, at="all")
    assert d.brier == pytest.approx(brier_score_loss(flat_y, flat_p))
    assert reliability_diagram(prob, mask, labels, at="all").total == mask.sum()


def test_constant_predictor_at_base_rate_is_calibrated():
    rng = np.random.default_rng(7)
    labels = (rng.uniform(size=500) < 0.3).astype(int)
    prob = np.full((500, 8), labels.mean())
    mask = np.ones((500, 8), dtype=bool)
    d = brier_decomposition(prob, mask, labels, at=0.5)
    assert d.calibration == pytest.approx(0.0, abs=1e-15)
    assert d.refinement == pytest.approx(labels.mean() * (1 - labels.mean()))
    assert expected_calibration_error(prob, mask, labels) == pytest.approx(0.0, abs=1e-12)
    # A constant at the *training* base rate (a different sample) is about, not exactly, 0.
    other = (rng.uniform(size=20000) < 0.3).astype(int)
    d2 = brier_decomposition(np.full((500, 8), other.mean()), mask, labels)
    assert d2.calibration == pytest.approx((other.mean() - labels.mean()) ** 2)


def test_calibrated_predictor_has_small_ece_and_miscalibrated_large():
    rng = np.random.default_rng(8)
    p = rng.uniform(size=(20000, 1))
    labels = (rng.uniform(size=20000) < p[:, 0]).astype(int)
    mask = np.ones_like(p, dtype=bool)
    assert expected_calibration_error(p, mask, labels) < 0.02
    assert expected_calibration_error(p**3, mask, labels) > 0.1


def test_equal_mass_bins():
    rng = np.random.default_rng(9)
    p = rng.uniform(size=(103, 1)) ** 4
    labels = (rng.uniform(size=103) < 0.5).astype(int)
    mask = np.ones_like(p, dtype=bool)
    rd = reliability_diagram(p, mask, labels, binning="mass", num_bins=10)
    assert rd.count.max() - rd.count.min() <= 1 and rd.total == 103
    assert (rd.bin_upper[:-1] <= rd.bin_lower[1:]).all()
    d = brier_decomposition(p, mask, labels, binning="mass", num_bins=10)
    assert d.calibration + d.refinement == pytest.approx(d.binned_brier)
    order = np.sort(p[:, 0])
    manual = sum(len(c) / 103 * abs(c.mean() - labels[np.argsort(p[:, 0], kind="stable")][i : i + len(c)].mean())
                 for c, i in _chunks(order, 10))
    assert expected_calibration_error(p, mask, labels, binning="mass", num_bins=10) == pytest.approx(manual)


def _chunks(sorted_values, num_bins):
    n = len(sorted_values)
    bins = np.arange(n) * num_bins // n
    start = 0
    for b in range(num_bins):
        size = int((bins == b).sum())
        yield sorted_values[start : start + size], start
        start += size


# ----------------------------------------------------------------------------------------
# Detection
# ----------------------------------------------------------------------------------------
def test_first_alarm_and_detection_metrics_by_hand():
    score = np.array(
        [
            [0.1, 0.2, 0.9, 0.9],  # failure, alarm at 2 (length 4)
            [0.1, 0.1, 0.1, 0.1],  # failure, no alarm
            [0.1, 0.8, 0.0, 0.0],  # success (length 2), alarm at 1: false positive
            [0.1, 0.1, 0.95, 0.0],  # success (length 2): the 0.95 is padding, never an alarm
        ]
    )
    mask = np.array([[1, 1, 1, 1], [1, 1, 1, 1], [1, 1, 0, 0], [1, 1, 0, 0]], dtype=bool)
    labels = np.array([0, 0, 1, 1])
    band = np.array([0.5, 0.5, 0.5])  # shorter than T: the last value repeats
    alarm = first_alarm(score, mask, band)
    assert alarm.tolist() == [2, -1, 1, -1]
    m = detection_metrics(alarm, mask, labels, task_id=np.array([0, 1, 0, 1]))
    assert (m.tpr, m.fnr, m.fpr, m.tnr) == (0.5, 0.5, 0.5, 0.5)
    assert m.balanced_accuracy == 0.5
    assert m.mean_detection_time == pytest.approx((2 / 4 + 1.0) / 2)
    assert m.per_task[0].tpr == 1.0 and m.per_task[0].fpr == 1.0 and m.per_task[1].tpr == 0.0


def test_detection_metrics_match_sklearn_rates():
    from sklearn.metrics import balanced_accuracy_score, confusion_matrix

    score, mask, labels, _, _ = make_batch(11, batch=300)
    alarm = first_alarm(score, mask, 0.9)
    m = detection_metrics(alarm, mask, labels)
    flagged = (alarm >= 0).astype(int)
    tn, fp, fn, tp = confusion_matrix(1 - labels, flagged).ravel()
    assert m.tpr == pytest.approx(tp / (tp + fn)) and m.fpr == pytest.approx(fp / (fp + tn))
    assert m.balanced_accuracy == pytest.approx(balanced_accuracy_score(1 - labels, flagged))


# ----------------------------------------------------------------------------------------
# Property tests
# ----------------------------------------------------------------------------------------
@st.composite
def padded_batches(draw):
    batch = draw(st.integers(4, 20))
    horizon = draw(st.integers(1, 12))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    lengths = rng.integers(1, horizon + 1, size=batch)
    mask = np.arange(horizon)[None, :] < lengths[:, None]
    prob = rng.uniform(size=(batch, horizon))
    labels = rng.integers(0, 2, size=batch)
    labels[0], labels[1] = 0, 1
    tasks = rng.integers(0, 3, size=batch)
    return prob, mask, labels, tasks, rng


def _all_metrics(prob, mask, labels, tasks):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        b = sequential_brier(prob, mask, labels, tasks)
        r = roc_auc_at_min_length(1 - prob, mask, labels, tasks)
        e = expected_calibration_error(prob, mask, labels, tasks)
        d = brier_decomposition(prob, mask, labels, tasks, at=0.4)
        a = first_alarm(1 - prob, mask, np.linspace(0.3, 0.9, 5))
    return b, r, e, d, a


@settings(max_examples=60, deadline=None)
@given(padded_batches())
def test_metric_ranges(batch):
    prob, mask, labels, tasks, _ = batch
    b, r, e, d, a = _all_metrics(prob, mask, labels, tasks)
    for v in list(b.pooled.values()) + [b.stop_time, d.brier, d.calibration, d.refinement, e]:
        assert 0.0 <= v <= 1.0
    for v in [r.pooled, r.by_end_pooled, r.task_mean] + list(r.per_task.values()):
        assert math.isnan(v) or 0.0 <= v <= 1.0
    assert d.refinement <= 0.25 + 1e-12
    assert ((a >= -1) & (a < episode_lengths(mask))).all()


@settings(max_examples=25, deadline=None)
@given(padded_batches())
def test_roc_auc_invariant_to_monotone_transforms(batch):
    prob, mask, labels, tasks, _ = batch
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        base = roc_auc_at_min_length(prob, mask, labels, tasks)
        for transform in (lambda x: 3 * x - 7, np.exp, lambda x: np.log(x + 1e-3), np.arctan):
            other = roc_auc_at_min_length(transform(prob), mask, labels, tasks)
            for x, y in [(base.pooled, other.pooled), (base.by_end_pooled, other.by_end_pooled),
                         (base.task_mean, other.task_mean), (base.at_quantile_pooled[0.6], other.at_quantile_pooled[0.6])]:
                assert (math.isnan(x) and math.isnan(y)) or x == pytest.approx(y, abs=1e-12)


@settings(max_examples=60, deadline=None)
@given(padded_batches(), st.sampled_from([np.nan, -1.0, 2.0, 0.5, "random"]))
def test_padded_values_never_change_a_metric(batch, fill):
    prob, mask, labels, tasks, rng = batch
    other = prob.copy()
    other[~mask] = rng.uniform(-5, 5, size=(~mask).sum()) if fill == "random" else fill
    for x, y in zip(_all_metrics(prob, mask, labels, tasks), _all_metrics(other, mask, labels, tasks)):
        if isinstance(x, np.ndarray):
            np.testing.assert_array_equal(x, y)
        elif isinstance(x, float):
            assert x == y
        else:
            assert repr(x) == repr(y)


# ----------------------------------------------------------------------------------------
# Bad input
# ----------------------------------------------------------------------------------------
def test_bad_inputs_raise_clear_errors():
    prob, mask, labels, tasks, _ = make_batch(0, batch=6, horizon=5)
    with pytest.raises(ValueError, match="mask has shape"):
        sequential_brier(prob, mask[:, :4], labels, tasks)
    with pytest.raises(ValueError, match="success: expected shape"):
        sequential_brier(prob, mask, labels[:5], tasks)
    with pytest.raises(ValueError, match="task_id: expected shape"):
        roc_auc_at_min_length(prob, mask, labels, tasks[:3])
    holes = np.ones((6, 5), dtype=bool)
    holes[2, 1] = False
    with pytest.raises(ValueError, match=r"rows \[2\] are not a contiguous prefix"):
        sequential_brier(np.full((6, 5), 0.5), holes, labels, tasks)
    empty = np.ones((6, 5), dtype=bool)
    empty[4] = False
    with pytest.raises(ValueError, match=r"episodes \[4\] are empty"):
        expected_calibration_error(np.full((6, 5), 0.5), empty, labels)
    bad = np.full((6, 5), 0.5)
    bad[1, 0] = 1.2
    with pytest.raises(ValueError, match=r"success_prob: probabilities must lie in \[0, 1\]"):
        sequential_brier(bad, np.ones((6, 5), dtype=bool), labels)
    with pytest.raises(ValueError, match="probabilities"):
        brier_decomposition(-bad, np.ones((6, 5), dtype=bool), labels)
    with pytest.raises(ValueError, match="labels must be 0 or 1"):
        sequential_brier(np.full((6, 5), 0.5), np.ones((6, 5), dtype=bool), np.full(6, 0.5))
    with pytest.raises(TypeError, match="mask: expected a bool"):
        sequential_brier(np.full((6, 5), 0.5), np.ones((6, 5)), labels)
    with pytest.raises(ValueError, match="quantile"):
        sequential_brier(np.full((6, 5), 0.5), np.ones((6, 5), dtype=bool), labels, quantiles=(1.5,))
    with pytest.raises(ValueError, match="binning"):
        expected_calibration_error(np.full((6, 5), 0.5), np.ones((6, 5), dtype=bool), labels, binning="log")
    with pytest.raises(ValueError, match="alarm_step"):
        detection_metrics(np.array([9, -1, -1, -1, -1, -1]), np.ones((6, 5), dtype=bool), labels)
    with pytest.raises(ValueError, match="expected shape \\[B, T\\]"):
        sequential_brier(np.full(6, 0.5), np.ones((6, 5), dtype=bool), labels)
