"""A predictor's per-task level: set to a given rate, or learned online from finished episodes' outcomes."""
import numpy as np
import pytest
from scipy.optimize import minimize_scalar
from scipy.special import expit, logit

from torchrl_tdqc.metrics import brier_skill_over_task_rate
from torchrl_tdqc.task_level import (
    OnlineTaskLevel,
    cross_fitted_task_levels,
    online_task_levels,
    shift_to_task_levels,
    task_level_shifts,
)


def test_shift_to_task_levels_sets_each_mean_and_keeps_the_order_within_a_task():
    rng = np.random.default_rng(0)
    prob = rng.uniform(0.05, 0.95, size=(30, 6))
    task = np.repeat([0, 1, 2], 10)
    read = rng.integers(0, 6, size=30)
    levels = {0: 0.9, 1: 0.1, 2: 1.0}  # 1.0 is clipped to 0.9999
    out = shift_to_task_levels(prob, task, read, levels)
    at_read = out[np.arange(30), read]
    for k, level in levels.items():
        assert at_read[task == k].mean() == pytest.approx(min(level, 1 - 1e-4), abs=1e-9)
        for t in range(6):  # one monotone map per task: the same order at every step
            rows = task == k
            assert (np.argsort(out[rows, t], kind="stable") == np.argsort(prob[rows, t], kind="stable")).all()
    # the shift is one logit offset per task, the same on every step
    z_in, z_out = np.log(prob / (1 - prob)), np.log(out / (1 - out))
    for k in levels:
        offsets = (z_out - z_in)[task == k]
        np.testing.assert_allclose(offsets, offsets[0, 0], atol=1e-6)


def test_shift_to_task_levels_names_a_task_without_a_level():
    with pytest.raises(ValueError, match=r"tasks \[1\] have no level"):
        shift_to_task_levels(np.full((2, 1), 0.5), np.array([0, 1]), np.array([0, 0]), {0: 0.5})



def test_task_level_shifts_are_the_offsets_shift_to_task_levels_applies():
    rng = np.random.default_rng(1)
    prob = rng.uniform(0.1, 0.9, size=(12, 4))
    task, read = np.repeat([3, 7], 6), rng.integers(0, 4, size=12)
    shifts = task_level_shifts(prob, task, read, {3: 0.25, 7: 0.75})
    out = shift_to_task_levels(prob, task, read, {3: 0.25, 7: 0.75})
    for k in (3, 7):
        np.testing.assert_allclose(logit(out[task == k]) - logit(prob[task == k]), shifts[k], atol=1e-9)
        assert expit(logit(prob[task == k][np.arange(6), read[task == k]]) + shifts[k]).mean() == pytest.approx(
            0.25 if k == 3 else 0.75, abs=1e-9)


def _map_offset(z, y, centre, std):
    """The MAP offset by a generic bounded minimiser of the objective, not the class's root finder."""
    def objective(d):
        p = expit(z + d)
        return -(y * np.log(p) + (1 - y) * np.log1p(-p)).sum() + (d - centre) ** 2 / (2 * std ** 2)

    return minimize_scalar(objective, bounds=(centre - 40, centre + 40), method="bounded",
                           options={"xatol": 1e-10}).x


def test_online_task_level_is_the_map_logistic_offset_under_its_prior():
    rng = np.random.default_rng(0)
    prob = rng.uniform(0.05, 0.95, size=25)
    outcome = (rng.uniform(size=25) < 0.7).astype(float)
    level = OnlineTaskLevel(prior_std=1.5, prior_shift={4: -0.8})
    assert level.shift(4) == -0.8 and level.shift(9) == 0.0   # nothing finished: the prior centres
    for n in range(25):
        level.update(4, prob[n], outcome[n])
        expected = _map_offset(logit(prob[: n + 1]), outcome[: n + 1], -0.8, 1.5)
        assert level.shift(4) == pytest.approx(expected, abs=1e-6)
    assert level.shift(9) == 0.0   # another task's level is its own
    # all outcomes one way: the offset keeps moving that way, bounded by the prior
    one_way = OnlineTaskLevel(prior_std=1.0)
    for _ in range(10):
        one_way.update(0, 0.5, 1)
    assert one_way.shift(0) == pytest.approx(_map_offset(np.zeros(10), np.ones(10), 0.0, 1.0), abs=1e-6)
    assert 0 < one_way.shift(0) < 10


def test_online_task_levels_predicts_each_episode_from_the_earlier_ones_only():
    rng = np.random.default_rng(2)
    prob = rng.uniform(0.1, 0.9, size=(30, 5))
    task = rng.integers(0, 3, size=30)
    read = rng.integers(0, 5, size=30)
    success = (rng.uniform(size=30) < 0.5).astype(float)
    out = online_task_levels(prob, task, read, success, prior_std=2.0, prior_shift={0: 0.3})
    for i in (0, 11, 29):
        flipped = success.copy()
        flipped[i:] = 1 - flipped[i:]   # its own and every later outcome
        again = online_task_levels(prob, task, read, flipped, prior_std=2.0, prior_shift={0: 0.3})
        np.testing.assert_array_equal(again[: i + 1], out[: i + 1])
    # each episode's offset is the class's after exactly the earlier episodes of its task
    level = OnlineTaskLevel(prior_std=2.0, prior_shift={0: 0.3})
    for i in range(30):
        np.testing.assert_allclose(logit(out[i]) - logit(prob[i]), level.shift(task[i]), atol=1e-9)
        level.update(task[i], prob[i, read[i]], success[i])
    # the first episode of each task sits at its prior centre
    for k in range(3):
        first = np.flatnonzero(task == k)[0]
        np.testing.assert_allclose(logit(out[first]) - logit(prob[first]), 0.3 if k == 0 else 0.0, atol=1e-9)


def test_online_level_recovers_a_predictor_that_reads_the_episode_but_misses_the_level():
    # exchangeable episodes of one task: the true P(success) of episode i is p_i; the predictor
    # ranks them right but sits 2 logits low. Learned online, its level comes back: over 2000
    # episodes its Brier skill over the task's own rate approaches the true probabilities'.
    rng = np.random.default_rng(3)
    n = 2000
    true = expit(rng.normal(0.5, 1.5, size=n))
    success = (rng.uniform(size=n) < true).astype(float)
    low = expit(logit(true) - 2.0)[:, None]
    mask, task = np.ones((n, 1), dtype=bool), np.zeros(n, dtype=int)
    online = online_task_levels(low, task, np.zeros(n, dtype=int), success, prior_std=2.0)

    def skill(p):
        return brier_skill_over_task_rate(p, mask, success, task).skill

    assert skill(low) < 0 < skill(online)
    assert skill(online) == pytest.approx(skill(true[:, None]), abs=0.02)
    assert logit(online[-1, 0]) - logit(low[-1, 0]) == pytest.approx(2.0, abs=0.2)


@pytest.mark.parametrize("std", [0.0, -1.0, float("inf"), float("nan")])
def test_online_task_level_refuses_a_prior_std_that_is_not_positive_and_finite(std):
    with pytest.raises(ValueError, match="prior_std must be a finite number > 0"):
        OnlineTaskLevel(prior_std=std)


def test_online_task_levels_names_the_bad_input():
    with pytest.raises(ValueError, match=r"success must be 0 or 1, got 0.5"):
        OnlineTaskLevel(prior_std=1.0).update(0, 0.5, 0.5)
    with pytest.raises(ValueError, match=r"expected prob \[B, T\] .* got \(4, 2\), \(3,\)"):
        online_task_levels(np.full((4, 2), 0.5), np.zeros(3, dtype=int), np.zeros(4, dtype=int), np.ones(4),
                           prior_std=1.0)


def test_cross_fitted_levels_leave_one_out_give_the_rates_without_each_episode():
    # a constant predictor, a near-flat prior and one episode per fold: episode i gets the rate of
    # the other n - 1 outcomes, so the Brier is (n / (n - 1))^2 times the task rate's, exactly (the
    # unstratified folds do not tie the task's rate, as stratified ones would)
    y = np.array([1] * 13 + [0] * 7)
    n = len(y)
    out = cross_fitted_task_levels(np.full((n, 3), 0.5), np.zeros(n, dtype=int), np.zeros(n, dtype=int), y,
                                   prior_std=1e6, folds=n)
    np.testing.assert_allclose(out[:, 0], (y.sum() - y) / (n - 1), atol=1e-9)
    np.testing.assert_allclose(out, out[:, :1].repeat(3, 1), atol=1e-12)   # one offset per episode
    rate = y.mean()
    assert ((out[:, 0] - y) ** 2).mean() == pytest.approx((n / (n - 1)) ** 2 * rate * (1 - rate), rel=1e-9)


def test_cross_fitted_levels_read_the_other_folds_outcomes_and_never_an_episodes_own():
    from sklearn.model_selection import KFold

    rng = np.random.default_rng(4)
    prob = rng.uniform(0.1, 0.9, size=(40, 4))
    task = np.repeat([3, 7], 20)
    read = rng.integers(0, 4, size=40)
    success = (rng.uniform(size=40) < 0.6).astype(int)
    kwargs = dict(prior_std=1.5, prior_shift={7: -0.4}, folds=4, seed=11)
    out = cross_fitted_task_levels(prob, task, read, success, **kwargs)
    z = logit(prob)
    for k, centre in ((3, 0.0), (7, -0.4)):
        rows = np.flatnonzero(task == k)
        for fit, held in KFold(4, shuffle=True, random_state=11).split(rows):
            zf, yf = z[rows[fit], read[rows[fit]]], success[rows[fit]]

            def loss(d):   # the penalised log loss, minimised here by another solver
                p = expit(zf + d)
                return -(yf * np.log(p) + (1 - yf) * np.log(1 - p)).sum() + (d - centre) ** 2 / (2 * 1.5 ** 2)

            d = minimize_scalar(loss, bounds=(-20, 20), method="bounded", options={"xatol": 1e-10}).x
            np.testing.assert_allclose(logit(out[rows[held]]) - z[rows[held]], d, atol=1e-5)
            # the held-out fold's own labels do not move it; another fold's label does
            flipped = success.copy()
            flipped[rows[held]] = 1 - flipped[rows[held]]
            np.testing.assert_array_equal(cross_fitted_task_levels(prob, task, read, flipped, **kwargs)[rows[held]],
                                          out[rows[held]])
            flipped = success.copy()
            flipped[rows[fit[0]]] = 1 - flipped[rows[fit[0]]]
            assert not np.allclose(cross_fitted_task_levels(prob, task, read, flipped, **kwargs)[rows[held]],
                                   out[rows[held]])


def test_cross_fitted_levels_name_the_bad_input():
    prob, zeros = np.full((4, 2), 0.5), np.zeros(4, dtype=int)
    with pytest.raises(ValueError, match=r"folds must be an integer >= 2, got 1"):
        cross_fitted_task_levels(prob, zeros, zeros, np.ones(4), prior_std=1.0, folds=1)
    with pytest.raises(ValueError, match=r"success must be 0 or 1, got values \[0.0, 0.5\]"):
        cross_fitted_task_levels(prob, zeros, zeros, np.array([0, 0.5, 0, 0]), prior_std=1.0)
    with pytest.raises(ValueError, match=r"expected prob \[B, T\] .* got \(4, 2\), \(3,\)"):
        cross_fitted_task_levels(prob, np.zeros(3, dtype=int), zeros, np.ones(4), prior_std=1.0)
    with pytest.raises(ValueError, match="prior_std must be a finite number > 0"):
        cross_fitted_task_levels(prob, zeros, zeros, np.ones(4), prior_std=0.0)


def test_task_level_shift_module_moves_each_row_by_its_task_offset_after_a_predictor():
    import torch
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule, TensorDictSequential

    from torchrl_tdqc.modules import TaskLevelShift

    torch.manual_seed(0)
    predictor = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(3, 1), torch.nn.Sigmoid()),
                                 in_keys=["observation"], out_keys=["state_value"])
    level = OnlineTaskLevel(prior_std=1.0, prior_shift={2: -1.5})
    for p, y in ((0.3, 1), (0.4, 1), (0.8, 0)):
        level.update(5, p, y)
    monitor = TensorDictSequential(predictor, TaskLevelShift(level=level))
    task = torch.tensor([[2, 2, 2, 2], [5, 5, 5, 5], [7, 7, 7, 7]])
    for task_shape in (task, task.unsqueeze(-1)):   # [B, T] and [B, T, 1] ids
        td = TensorDict({"observation": torch.randn(3, 4, 3), "task_id": task_shape}, [3, 4])
        with torch.no_grad():
            raw = predictor(td.clone())["state_value"].double()
            out = monitor(td)["state_value"].double()
        assert out.shape == (3, 4, 1)
        for row, k in enumerate((2, 5, 7)):
            np.testing.assert_allclose(torch.logit(out[row]) - torch.logit(raw[row]), level.shift(k), atol=1e-5)
    assert level.shift(7) == 0.0 and level.shift(2) == -1.5 and level.shift(5) != 0.0


def test_task_level_shift_module_names_bad_task_ids():
    import torch
    from tensordict import TensorDict

    from torchrl_tdqc.modules import TaskLevelShift

    shift = TaskLevelShift(level=OnlineTaskLevel(prior_std=1.0))
    prob = torch.full((2, 1), 0.5)
    with pytest.raises(KeyError, match=r"keys \['task_id'\] not in the input"):
        shift(TensorDict({"state_value": prob}, [2]))
    with pytest.raises(TypeError, match="'task_id' must hold integer task ids, got torch.float32"):
        shift(TensorDict({"state_value": prob, "task_id": torch.zeros(2)}, [2]))
    with pytest.raises(ValueError, match=r"'task_id' of shape \(3,\) does not match 'state_value' of shape \(2, 1\)"):
        shift(TensorDict({"state_value": prob, "task_id": torch.zeros(3, dtype=torch.long)}, []))


def _map_affine(z, y, centre, std, slope_std):
    """The MAP (slope, offset) by a generic quasi-Newton minimiser of the objective, not the class's Newton steps."""
    from scipy.optimize import minimize

    zc = z - z.mean()

    def objective(theta):
        p = np.clip(expit(theta[0] * zc + z.mean() + theta[1]), 1e-300, 1 - 1e-16)
        return (-(y * np.log(p) + (1 - y) * np.log1p(-p)).sum() + (theta[1] - centre) ** 2 / (2 * std ** 2)
                + (theta[0] - 1) ** 2 / (2 * slope_std ** 2))

    return minimize(objective, np.array([1.0, centre]), method="BFGS", options={"gtol": 1e-10}).x


def test_online_task_level_with_a_slope_is_the_map_logistic_fit_under_both_priors():
    rng = np.random.default_rng(5)
    prob = rng.uniform(0.05, 0.95, size=30)
    outcome = (rng.uniform(size=30) < prob).astype(float)
    level = OnlineTaskLevel(prior_std=1.5, prior_shift={4: -0.8}, slope_std=0.7)
    assert (level.slope(4), level.shift(4)) == (1.0, -0.8)   # nothing finished: the prior centres
    for n in range(30):
        level.update(4, prob[n], outcome[n])
        z = logit(prob[: n + 1])
        slope, offset = _map_affine(z, outcome[: n + 1], -0.8, 1.5, 0.7)
        assert level.pivot(4) == pytest.approx(z.mean(), abs=1e-9)
        assert (level.slope(4), level.shift(4)) == (pytest.approx(slope, abs=1e-5), pytest.approx(offset, abs=1e-5))
        # the map: slope about the pivot, then the offset; a positive slope keeps the order
        grid = np.linspace(0.02, 0.98, 7)
        expected = expit(slope * (logit(grid) - z.mean()) + z.mean() + offset)
        np.testing.assert_allclose(level.apply(grid, 4), expected, atol=1e-5)
    assert level.slope(9) == 1.0 and level.shift(9) == 0.0   # another task's map is its own


def test_online_slope_rescales_a_reading_that_is_too_sharp_and_the_offset_alone_cannot():
    # exchangeable episodes of one task, ranked right by the predictor but read 4 times too sharply
    # (logit 4 z for a true logit z): the offset alone leaves it overconfident, the slope comes to
    # about 1/4 and the skill over the task's own rate to about the true probabilities'
    rng = np.random.default_rng(6)
    n = 2000
    true_logit = rng.normal(0.3, 0.8, size=n)
    success = (rng.uniform(size=n) < expit(true_logit)).astype(float)
    sharp = expit(4 * true_logit)[:, None]
    mask, task, read = np.ones((n, 1), dtype=bool), np.zeros(n, dtype=int), np.zeros(n, dtype=int)
    offset_only = online_task_levels(sharp, task, read, success, prior_std=1.0)
    sloped = online_task_levels(sharp, task, read, success, prior_std=1.0, slope_std=1.0)

    def skill(p):
        return brier_skill_over_task_rate(p, mask, success, task).skill

    assert skill(offset_only) < 0 < skill(sloped)
    assert skill(sloped) == pytest.approx(skill(expit(true_logit)[:, None]), abs=0.02)
    level = OnlineTaskLevel(prior_std=1.0, slope_std=1.0)
    for i in range(n):
        level.update(0, sharp[i, 0], success[i])
    assert level.slope(0) == pytest.approx(1 / 4, abs=0.05)
    # a reading at the right scale keeps a slope near 1
    right = OnlineTaskLevel(prior_std=1.0, slope_std=1.0)
    for i in range(n):
        right.update(0, expit(true_logit[i]), success[i])
    assert right.slope(0) == pytest.approx(1.0, abs=0.15)


def test_online_slope_predicts_each_episode_from_the_earlier_ones_only():
    rng = np.random.default_rng(7)
    prob = rng.uniform(0.1, 0.9, size=(30, 5))
    task, read = rng.integers(0, 3, size=30), rng.integers(0, 5, size=30)
    success = (rng.uniform(size=30) < 0.5).astype(float)
    kwargs = dict(prior_std=2.0, prior_shift={0: 0.3}, slope_std=0.5)
    out = online_task_levels(prob, task, read, success, **kwargs)
    for i in (0, 11, 29):
        flipped = success.copy()
        flipped[i:] = 1 - flipped[i:]
        np.testing.assert_array_equal(online_task_levels(prob, task, read, flipped, **kwargs)[: i + 1], out[: i + 1])
    level = OnlineTaskLevel(**kwargs)
    for i in range(30):
        np.testing.assert_allclose(out[i], level.apply(prob[i], task[i]), atol=1e-12)
        level.update(task[i], prob[i, read[i]], success[i])
    # without slope_std the result is the offset-only learner's, unchanged
    np.testing.assert_array_equal(online_task_levels(prob, task, read, success, prior_std=2.0, prior_shift={0: 0.3}),
                                  online_task_levels(prob, task, read, success, prior_std=2.0, prior_shift={0: 0.3},
                                                     slope_std=None))


def test_cross_fitted_slopes_read_the_other_folds_outcomes_and_never_an_episodes_own():
    from sklearn.model_selection import KFold

    rng = np.random.default_rng(8)
    prob = rng.uniform(0.1, 0.9, size=(40, 4))
    task, read = np.repeat([3, 7], 20), rng.integers(0, 4, size=40)
    success = (rng.uniform(size=40) < prob[:, 0]).astype(int)
    kwargs = dict(prior_std=1.5, prior_shift={7: -0.4}, folds=4, seed=11, slope_std=0.8)
    out = cross_fitted_task_levels(prob, task, read, success, **kwargs)
    z = logit(prob)
    for k, centre in ((3, 0.0), (7, -0.4)):
        rows = np.flatnonzero(task == k)
        for fit, held in KFold(4, shuffle=True, random_state=11).split(rows):
            zf = z[rows[fit], read[rows[fit]]]
            slope, offset = _map_affine(zf, success[rows[fit]].astype(float), centre, 1.5, 0.8)
            expected = expit(slope * (z[rows[held]] - zf.mean()) + zf.mean() + offset)
            np.testing.assert_allclose(out[rows[held]], expected, atol=1e-5)
            flipped = success.copy()
            flipped[rows[held]] = 1 - flipped[rows[held]]
            np.testing.assert_array_equal(cross_fitted_task_levels(prob, task, read, flipped, **kwargs)[rows[held]],
                                          out[rows[held]])


@pytest.mark.parametrize("std", [0.0, -1.0, float("inf")])
def test_slope_std_that_is_not_positive_and_finite_is_named(std):
    with pytest.raises(ValueError, match="OnlineTaskLevel: slope_std must be a finite number > 0"):
        OnlineTaskLevel(prior_std=1.0, slope_std=std)
    with pytest.raises(ValueError, match="cross_fitted_task_levels: slope_std must be a finite number > 0"):
        cross_fitted_task_levels(np.full((4, 2), 0.5), np.zeros(4, dtype=int), np.zeros(4, dtype=int), np.ones(4),
                                 prior_std=1.0, slope_std=std)


def test_task_level_shift_module_applies_a_learned_slope():
    import torch
    from tensordict import TensorDict

    from torchrl_tdqc.modules import TaskLevelShift

    level = OnlineTaskLevel(prior_std=1.0, prior_shift={2: -1.5}, slope_std=1.0)
    for p, y in ((0.9, 1), (0.1, 1), (0.8, 0), (0.2, 0), (0.7, 1), (0.3, 0)):
        level.update(5, p, y)
    assert level.slope(5) != 1.0
    prob = torch.rand(3, 4, 1) * 0.9 + 0.05
    task = torch.tensor([[2] * 4, [5] * 4, [7] * 4])
    out = TaskLevelShift(level=level)(TensorDict({"state_value": prob, "task_id": task}, [3, 4]))["state_value"]
    for row, k in enumerate((2, 5, 7)):
        np.testing.assert_allclose(out[row].numpy(), level.apply(prob[row].double().numpy(), k), atol=1e-6)
