"""Conformal thresholds and bands: exact ranks, coverage on exchangeable curves, the monitor."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs import Compose, GymEnv, InitTracker, StepCounter, TransformedEnv
from torchrl.modules import GRUModule, set_recurrent_mode

from torchrl_tdqc.conformal import (
    EarlyStoppingMonitor,
    FunctionalConformalBand,
    conformal_rank,
    evaluate_band,
    functional_band_arrays,
    min_calibration_size,
    split_conformal_threshold,
    sweep_alpha,
)
from torchrl_tdqc.metrics import first_alarm

COVERAGE_SEED = 2026


def synthetic_curves(rng: np.random.Generator, shape: tuple[int, ...], horizon: int = 25):
    """Exchangeable failure-score curves of random lengths, padded with their last value.

    Returns ``(curves, lengths)``; ``curves`` is already padded (the band's own convention).
    """
    start = rng.normal(-1.5, 0.7, size=shape + (1,))
    walk = np.cumsum(rng.normal(0.0, 0.35, size=shape + (horizon,)), axis=-1)
    drift = rng.normal(0.0, 0.05, size=shape + (1,)) * np.arange(horizon)
    curves = 1.0 / (1.0 + np.exp(-(start + walk + drift)))
    lengths = rng.integers(horizon // 3, horizon + 1, size=shape)
    index = np.minimum(np.arange(horizon), lengths[..., None] - 1)
    return np.take_along_axis(curves, index, axis=-1), lengths


def reference_band(curves_a, curves_b, alpha, min_modulation=1e-6):
    """The corrected algorithm written as plain loops (independent of the vectorised code)."""
    n_a, horizon = curves_a.shape
    mu = [sum(curves_a[k, t] for k in range(n_a)) / n_a for t in range(horizon)]
    sup = [max(abs(curves_a[k, t] - mu[t]) for t in range(horizon)) for k in range(n_a)]
    rank_a = math.ceil((n_a + 1) * (1 - alpha) - 1e-9)
    if rank_a > n_a:
        kept = list(range(n_a))
    else:
        gamma = sorted(sup)[rank_a - 1]
        kept = [k for k in range(n_a) if sup[k] <= gamma]
    s = [max(max(abs(curves_a[k, t] - mu[t]) for k in kept), min_modulation) for t in range(horizon)]
    d = [max((curves_b[j, t] - mu[t]) / s[t] for t in range(horizon)) for j in range(curves_b.shape[0])]
    rank_b = math.ceil((curves_b.shape[0] + 1) * (1 - alpha) - 1e-9)
    h = sorted(d)[rank_b - 1]
    return np.array(mu), np.array(s), h


# ----------------------------------------------------------------------------------------
# Ranks and the scalar threshold
# ----------------------------------------------------------------------------------------
def test_conformal_rank_and_min_size():
    assert conformal_rank(19, 0.05) == 19  # (20)(0.95) is 19 exactly, not 20 by rounding
    assert conformal_rank(18, 0.05) == 19
    assert conformal_rank(99, 0.1) == 90
    for alpha in (0.05, 0.1, 0.2, 0.33, 0.5):
        n = min_calibration_size(alpha)
        assert conformal_rank(n, alpha) <= n and conformal_rank(n - 1, alpha) > n - 1


def test_split_conformal_threshold_exact_ranks():
    scores = np.random.default_rng(0).permutation(np.arange(1.0, 100.0))  # n = 99
    assert split_conformal_threshold(scores, 0.1) == 90.0  # ceil(100 * 0.9) = 90th smallest
    assert split_conformal_threshold(scores, 0.1, calibrate_on="failure") == 10.0  # floor(100 * 0.1)
    assert split_conformal_threshold(torch.tensor(scores), 0.25) == 75.0


def test_split_conformal_threshold_coverage():
    # Exact marginal coverage of the (n + 1) rank is rank / (n + 1) for continuous scores.
    rng = np.random.default_rng(COVERAGE_SEED)
    n, reps = 30, 20000
    cal, test = rng.normal(size=(reps, n)), rng.normal(size=reps)
    for alpha in (0.05, 0.1, 0.2):
        rank = conformal_rank(n, alpha)
        threshold = np.sort(cal, axis=1)[:, rank - 1]
        assert threshold[0] == split_conformal_threshold(cal[0], alpha)
        coverage = float((test <= threshold).mean())
        assert coverage >= 1 - alpha - 0.01
        assert coverage == pytest.approx(rank / (n + 1), abs=0.01)


def test_split_conformal_bad_input():
    with pytest.raises(ValueError, match="too few for alpha=0.05"):
        split_conformal_threshold(np.arange(10.0), 0.05)
    with pytest.raises(ValueError, match="too few"):
        split_conformal_threshold(np.arange(5.0), 0.1, calibrate_on="failure")
    for alpha in (0.0, 1.0, -0.1, 1.5):
        with pytest.raises(ValueError, match=r"alpha: must lie in the open interval \(0, 1\)"):
            split_conformal_threshold(np.arange(100.0), alpha)
    with pytest.raises(ValueError, match="calibrate_on"):
        split_conformal_threshold(np.arange(100.0), 0.1, calibrate_on="both")


# ----------------------------------------------------------------------------------------
# The functional band
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize("alpha", [0.05, 0.1, 0.2, 0.5])
@pytest.mark.parametrize("n_a", [5, 30])
def test_band_arrays_match_loop_reference(alpha, n_a):
    rng = np.random.default_rng(1)
    curves_a, _ = synthetic_curves(rng, (n_a,), horizon=12)
    curves_b, _ = synthetic_curves(rng, (25,), horizon=12)
    mu, s, h = functional_band_arrays(curves_a, curves_b, alpha)
    mu_r, s_r, h_r = reference_band(curves_a, curves_b, alpha)
    np.testing.assert_allclose(mu, mu_r, atol=1e-12)
    np.testing.assert_allclose(s, s_r, atol=1e-12)
    assert h == pytest.approx(h_r, abs=1e-12)


def test_trimming_drops_the_outlier_from_the_modulation():
    rng = np.random.default_rng(2)
    curves_a = rng.uniform(0.0, 0.1, size=(40, 10))
    curves_a[0, 5] = 5.0  # one extreme curve in A
    curves_b = rng.uniform(0.0, 0.1, size=(40, 10))
    _, s, _ = functional_band_arrays(curves_a, curves_b, 0.1)
    assert s[5] < 1.0  # with every A-curve, s(5) would be about 4.9


def test_zero_modulation_is_guarded():
    curves_a = np.tile(np.array([0.1, 0.2, 0.2]), (10, 1))
    curves_a[:, 0] += np.linspace(-0.01, 0.01, 10)  # s(t) = 0 at t = 1 and 2
    curves_b = np.tile(np.array([0.1, 0.2, 0.2]), (20, 1))
    curves_b[:, 2] += np.linspace(-0.01, 0.02, 20)
    mu, s, h = functional_band_arrays(curves_a, curves_b, 0.1)
    assert np.isfinite(h) and (s > 0).all()
    band = mu + h * s
    covered = (curves_b <= band + 1e-12).all(axis=1)
    assert covered.mean() >= 0.9


def test_fit_pads_with_last_value_and_ignores_padding():
    rng = np.random.default_rng(3)
    curves, lengths = synthetic_curves(rng, (50,), horizon=20)
    mask = np.arange(20)[None, :] < lengths[:, None]
    raw = np.where(mask, curves, rng.uniform(-9, 9, size=curves.shape))  # garbage padding
    a = FunctionalConformalBand(0.1, seed=4).fit(raw, mask)
    order = np.random.default_rng(4).permutation(50)
    mu, s, h = functional_band_arrays(curves[order[:25]], curves[order[25:]], 0.1)
    np.testing.assert_allclose(a.mean_, mu)
    np.testing.assert_allclose(a.modulation_, s)
    assert a.width_ == pytest.approx(h)
    assert a.horizon_ == 20 and (a.num_fit_, a.num_calibration_) == (25, 25)
    band = a.band(30)
    assert band.shape == (30,) and (band[20:] == band[19]).all()


def test_fit_uses_successes_only_and_seed_fixes_split():
    rng = np.random.default_rng(5)
    ok, _ = synthetic_curves(rng, (40,), horizon=10)
    bad = np.full((15, 10), 0.99)
    curves = np.concatenate([ok, bad])
    mask = np.ones(curves.shape, dtype=bool)
    labels = np.r_[np.ones(40), np.zeros(15)].astype(int)
    with_labels = FunctionalConformalBand(0.1, seed=0).fit(curves, mask, labels)
    only_ok = FunctionalConformalBand(0.1, seed=0).fit(ok, mask[:40])
    np.testing.assert_array_equal(with_labels.band(), only_ok.band())
    again = FunctionalConformalBand(0.1, seed=0).fit(ok, mask[:40])
    other = FunctionalConformalBand(0.1, seed=1).fit(ok, mask[:40])
    np.testing.assert_array_equal(again.band(), only_ok.band())
    assert not np.array_equal(other.band(), only_ok.band())
    # All failures (0.99 everywhere) cross it; no exchangeable success-like curve is pushed out.
    assert with_labels.alarms(bad, mask[:15]).tolist() == [0] * 15


def _empirical_coverage(alpha, n_a, n_b, reps, tests, seed, chunk=500):
    rng = np.random.default_rng(seed)
    covered = []
    for start in range(0, reps, chunk):
        r = min(chunk, reps - start)
        curves, _ = synthetic_curves(rng, (r, n_a + n_b + tests))
        mu, s, h = functional_band_arrays(curves[:, :n_a], curves[:, n_a : n_a + n_b], alpha)
        band = mu + h[:, None] * s
        covered.append((curves[:, n_a + n_b :] <= band[:, None, :]).all(axis=-1))
    return float(np.concatenate(covered).mean())


@pytest.mark.parametrize("alpha", [0.05, 0.1, 0.2])
def test_functional_band_coverage_small_calibration(alpha):
    # 3000 repetitions x 20 fresh test curves, |A| = |B| = 30: the guarantee is
    # P(covered) = rank / (|B| + 1) >= 1 - alpha exactly (continuous curves, no ties).
    n_b = 30
    coverage = _empirical_coverage(alpha, 30, n_b, reps=3000, tests=20, seed=COVERAGE_SEED)
    assert coverage >= 1 - alpha - 0.01
    assert coverage == pytest.approx(conformal_rank(n_b, alpha) / (n_b + 1), abs=0.01)


@pytest.mark.parametrize("alpha", [0.05, 0.1, 0.2])
def test_functional_band_coverage_large_calibration_is_not_conservative(alpha):
    coverage = _empirical_coverage(alpha, 100, 400, reps=1000, tests=20, seed=COVERAGE_SEED + 1)
    assert 1 - alpha - 0.01 <= coverage <= 1 - alpha + 0.015


def test_uncorrected_quantile_undercovers():
    # The authors' plain (1 - alpha) quantile (rank ceil(n (1 - alpha))) covers less than 1 - alpha
    # for small |B|; the corrected rank does not. Guards against a silent regression to it.
    rng = np.random.default_rng(COVERAGE_SEED + 2)
    alpha, n_a, n_b = 0.1, 10, 10
    curves, _ = synthetic_curves(rng, (4000, n_a + n_b + 10))
    mu, s, _ = functional_band_arrays(curves[:, :n_a], curves[:, n_a : n_a + n_b], alpha)
    d = ((curves[:, n_a : n_a + n_b] - mu[:, None]) / s[:, None]).max(-1)
    h_plain = np.sort(d, axis=1)[:, math.ceil(n_b * (1 - alpha)) - 1]
    d_test = ((curves[:, n_a + n_b :] - mu[:, None]) / s[:, None]).max(-1)
    assert float((d_test <= h_plain[:, None]).mean()) < 1 - alpha - 0.02


def test_band_bad_input():
    rng = np.random.default_rng(6)
    curves, _ = synthetic_curves(rng, (30,), horizon=8)
    mask = np.ones(curves.shape, dtype=bool)
    with pytest.raises(ValueError, match="too few for alpha=0.05"):
        FunctionalConformalBand(0.05).fit(curves, mask)  # 15 in B, 19 needed
    with pytest.raises(ValueError, match="split B needs at least 9"):
        FunctionalConformalBand(0.1).fit(curves[:12], mask[:12])
    for alpha in (0.0, 1.0, -0.5, 2.0):
        with pytest.raises(ValueError, match=r"alpha: must lie in the open interval \(0, 1\)"):
            FunctionalConformalBand(alpha)
    with pytest.raises(ValueError, match="fit_fraction"):
        FunctionalConformalBand(0.1, fit_fraction=1.0)
    holes = mask.copy()
    holes[3, 2] = False
    with pytest.raises(ValueError, match=r"rows \[3\] are not a contiguous prefix"):
        FunctionalConformalBand(0.1).fit(curves, holes)
    with pytest.raises(ValueError, match="mask has shape"):
        FunctionalConformalBand(0.1).fit(curves, mask[:, :5])
    with pytest.raises(RuntimeError, match="fit"):
        FunctionalConformalBand(0.1).band()


# ----------------------------------------------------------------------------------------
# Offline application and the alpha sweep
# ----------------------------------------------------------------------------------------
def _cal_and_test(seed=7):
    rng = np.random.default_rng(seed)
    cal, cal_len = synthetic_curves(rng, (80,), horizon=20)
    ok, ok_len = synthetic_curves(rng, (60,), horizon=20)
    fail, _ = synthetic_curves(rng, (60,), horizon=20)
    fail_len = np.full(60, 20)  # failures run to the cap and drift up
    fail = np.minimum(fail + np.linspace(0, 0.8, 20), 1.0)
    mask = lambda lengths: np.arange(20)[None, :] < lengths[:, None]  # noqa: E731
    test = np.concatenate([ok, fail])
    labels = np.r_[np.ones(60), np.zeros(60)].astype(int)
    return cal, mask(cal_len), test, mask(np.r_[ok_len, fail_len]), labels


def test_evaluate_band_matches_first_alarm():
    cal, cal_mask, test, test_mask, labels = _cal_and_test()
    band = FunctionalConformalBand(0.1, seed=0).fit(cal, cal_mask)
    alarm, m = evaluate_band(band, test, test_mask, labels, task_id=np.arange(120) % 2)
    np.testing.assert_array_equal(alarm, first_alarm(test, test_mask, band.band()))
    flagged = alarm >= 0
    assert m.tpr == pytest.approx(flagged[labels == 0].mean())
    assert m.fpr == pytest.approx(flagged[labels == 1].mean())
    assert m.tpr > 0.5 and m.fpr < 0.3 and set(m.per_task) == {0, 1}
    lengths = test_mask.sum(1)
    times = np.where(flagged, alarm / lengths, 1.0)[labels == 0]
    assert m.mean_detection_time == pytest.approx(times.mean())


def test_sweep_alpha_matches_individual_bands():
    cal, cal_mask, test, test_mask, labels = _cal_and_test()
    alphas = (0.1, 0.2, 0.3)
    sweep = sweep_alpha(cal, cal_mask, test, test_mask, labels, alphas=alphas, seed=3)
    for i, alpha in enumerate(alphas):
        band = FunctionalConformalBand(alpha, seed=3).fit(cal, cal_mask)
        _, m = evaluate_band(band, test, test_mask, labels)
        assert (sweep.tpr[i], sweep.fpr[i], sweep.mean_detection_time[i]) == (m.tpr, m.fpr, m.mean_detection_time)
    assert sweep.fpr[0] <= sweep.fpr[-1] + 1e-12
    with pytest.raises(ValueError, match="alpha"):
        sweep_alpha(cal, cal_mask, test, test_mask, labels, alphas=(0.1, 1.0))


# ----------------------------------------------------------------------------------------
# The online monitor inside a TorchRL rollout
# ----------------------------------------------------------------------------------------
def make_gru_predictor(seed=0, hidden=8):
    torch.manual_seed(seed)
    gru = GRUModule(input_size=3, hidden_size=hidden, in_keys=["observation", "rs"], out_keys=["features", ("next", "rs")])
    head = TensorDictModule(
        torch.nn.Sequential(torch.nn.Linear(hidden, 1), torch.nn.Sigmoid()), in_keys=["features"], out_keys=["state_value"]
    )
    with torch.no_grad():  # spread the outputs so the band is crossed on some steps only
        head.module[0].weight.mul_(6.0)
    return TensorDictSequential(gru, head)


def make_env(primer, max_steps=12):
    env = TransformedEnv(GymEnv("Pendulum-v1"), Compose(InitTracker(), StepCounter(max_steps=max_steps)))
    if primer is not None:
        env.append_transform(primer)
    return env


def make_actor():
    torch.manual_seed(1)
    return TensorDictModule(
        torch.nn.Sequential(torch.nn.Linear(3, 1), torch.nn.Tanh()), in_keys=["observation"], out_keys=["action"]
    )


def rollout(monitor, actor, steps=30, seed=0):
    env = make_env(monitor.make_tensordict_primer())
    env.set_seed(seed)
    with torch.no_grad():
        return env.rollout(steps, TensorDictSequential(monitor, actor), break_when_any_done=False)


def offline_success_prob(predictor, data):
    """The same predictor over the whole rollout at once, in recurrent mode."""
    inputs = data.select("observation", "is_init").unsqueeze(0)
    with torch.no_grad(), set_recurrent_mode(True):
        return predictor(inputs)["state_value"][0]


def test_monitor_in_rollout_matches_offline_recurrent_pass():
    predictor, actor = make_gru_predictor(), make_actor()
    probe = rollout(EarlyStoppingMonitor(predictor=predictor, band=0.5), actor)
    failure = probe["failure_score"]
    # A band shorter than an episode (length 12): steps 5.. use its last value.
    band = torch.quantile(failure, torch.linspace(0.3, 0.7, 6)).flip(0)
    data = rollout(EarlyStoppingMonitor(predictor=predictor, band=band), actor)
    torch.testing.assert_close(data["observation"], probe["observation"])  # same seed, same episodes

    step = data["step_count"].squeeze(-1)
    assert data["is_init"].squeeze(-1).nonzero().squeeze(-1).tolist() == [0, 12, 24]  # auto-resets
    assert step.tolist() == list(range(12)) * 2 + list(range(6))
    offline = offline_success_prob(predictor, data)
    torch.testing.assert_close(data["failure_score"], 1.0 - offline)
    expected_band = band[step.clamp(max=5)].unsqueeze(-1)
    torch.testing.assert_close(data["band"], expected_band)
    stop = data["stop"]
    assert stop.dtype == torch.bool and stop.shape == (30, 1)
    torch.testing.assert_close(stop, data["failure_score"] > expected_band)
    assert stop.any() and not stop.all()
    # The state is carried: from a zero state at every step the scores would differ.
    with torch.no_grad():
        memoryless = predictor(data.select("observation", "is_init").exclude("rs"))["state_value"]
    assert not torch.allclose(memoryless, offline, atol=1e-4)


def test_monitor_with_fitted_band_and_offline_alarms_agree():
    predictor, actor = make_gru_predictor(seed=2), make_actor()
    rng = np.random.default_rng(8)
    centre = float(rollout(EarlyStoppingMonitor(predictor=predictor, band=0.5), actor)["failure_score"].median())
    curves = np.clip(centre - 0.1 + 0.05 * rng.standard_normal((40, 8)), 0, 1)
    fitted = FunctionalConformalBand(0.2, seed=0).fit(curves, np.ones((40, 8), dtype=bool))
    data = rollout(EarlyStoppingMonitor(predictor=predictor, band=fitted), actor, steps=24)
    # Offline: the rollout's two episodes as [2, 12] curves give the same first alarms.
    failure = data["failure_score"].reshape(2, 12).numpy()
    alarm = fitted.alarms(failure, np.ones((2, 12), dtype=bool))
    stop = data["stop"].reshape(2, 12).numpy()
    online = np.where(stop.any(1), stop.argmax(1), -1)
    np.testing.assert_array_equal(alarm, online)
    torch.testing.assert_close(data["band"].reshape(2, 12)[0], torch.as_tensor(fitted.band(12), dtype=torch.float32))


def test_monitor_primer_delegation_and_errors():
    predictor = make_gru_predictor()
    primer = EarlyStoppingMonitor(predictor=predictor, band=0.5).make_tensordict_primer()
    assert "rs" in primer.primers.keys()

    class WithPrimer(TensorDictModule):
        def make_tensordict_primer(self):
            return "own primer"

    own = WithPrimer(torch.nn.Linear(3, 1), in_keys=["observation"], out_keys=["state_value"])
    monitor = EarlyStoppingMonitor(predictor=own, band=0.5)
    assert monitor.make_tensordict_primer() == "own primer"
    assert "step_count" in monitor.in_keys and "stop" in monitor.out_keys
    with pytest.raises(ValueError, match="not value_key"):
        EarlyStoppingMonitor(predictor=make_actor(), band=0.5)
    with pytest.raises(TypeError, match="TensorDictModuleBase"):
        EarlyStoppingMonitor(predictor=torch.nn.Linear(3, 1), band=0.5)
    with pytest.raises(RuntimeError, match="fit"):
        EarlyStoppingMonitor(predictor=own, band=FunctionalConformalBand(0.1))
    from tensordict import TensorDict

    with pytest.raises(KeyError, match="StepCounter"):
        monitor(TensorDict({"observation": torch.zeros(2, 3)}, [2]))


@pytest.mark.parametrize("rnn", ["gru", "lstm"])
def test_monitor_with_recurrent_success_predictor(rnn):
    from torchrl_tdqc.modules import RecurrentSuccessPredictor

    torch.manual_seed(3)
    predictor = RecurrentSuccessPredictor("observation", (3,), hidden_size=8, rnn=rnn)
    band = torch.full((12,), 0.5)
    monitor = EarlyStoppingMonitor(predictor=predictor, band=band)
    assert monitor.make_tensordict_primer() is not None
    data = rollout(monitor, make_actor(), steps=20)
    keys = ["observation", "is_init"]
    inputs = data.select(*keys).unsqueeze(0)
    with torch.no_grad(), set_recurrent_mode(True):
        offline = predictor(inputs)["state_value"][0]
    torch.testing.assert_close(data["failure_score"], 1.0 - offline)
    torch.testing.assert_close(data["stop"], data["failure_score"] > 0.5)


def test_monitor_running_max_in_rollout():
    from torchrl_tdqc.metrics import running_max

    predictor, actor = make_gru_predictor(seed=4), make_actor()
    probe = rollout(EarlyStoppingMonitor(predictor=predictor, band=0.5), actor, steps=24)
    band = torch.full((12,), float(probe["failure_score"].quantile(0.6)))
    monitor = EarlyStoppingMonitor(predictor=predictor, band=band, running_max=True)
    assert "failure_score_max" in monitor.make_tensordict_primer()[-1].primers.keys()
    data = rollout(monitor, actor, steps=24)
    failure = data["failure_score"].reshape(2, 12).numpy()
    expected = running_max(failure, np.ones((2, 12), dtype=bool))  # reset at each episode start
    np.testing.assert_allclose(data["failure_score_max"].reshape(2, 12).numpy(), expected, rtol=0, atol=0)
    stop = data["stop"].reshape(2, 12).numpy()
    np.testing.assert_array_equal(stop, expected > band[0].item())
    assert stop.any() and not stop.all()
    # Once the running max is over a flat band, it stays over: stop is absorbing within an episode.
    for row in stop:
        if row.any():
            assert row[row.argmax():].all()


# The monitor's recurrent inputs: a missing primer or InitTracker is named, never papered over.
def _recurrent_predictors():
    from torchrl_tdqc.modules import RecurrentSuccessPredictor

    torch.manual_seed(5)
    return {
        "GRUModule": make_gru_predictor(),
        "gru": RecurrentSuccessPredictor("observation", (3,), hidden_size=8),
        "lstm": RecurrentSuccessPredictor("observation", (3,), hidden_size=8, rnn="lstm"),
    }


@pytest.mark.parametrize("kind", ["GRUModule", "gru", "lstm"])
def test_monitor_without_the_primer_names_it(kind):
    monitor = EarlyStoppingMonitor(predictor=_recurrent_predictors()[kind], band=0.5)
    env = make_env(None)  # InitTracker and StepCounter, but not monitor.make_tensordict_primer()
    env.set_seed(0)
    # Step 0 (is_init) starts from zero either way; step 1 would silently restart the state.
    with torch.no_grad(), pytest.raises(KeyError, match=r"primer.*make_tensordict_primer"):
        env.rollout(5, TensorDictSequential(monitor, make_actor()), break_when_any_done=False)
    with torch.no_grad():  # with the primer the same rollout runs
        assert rollout(monitor, make_actor(), steps=5)["stop"].shape == (5, 1)


@pytest.mark.parametrize("kind", ["GRUModule", "gru", "lstm"])
def test_monitor_without_init_tracker_names_it(kind):
    monitor = EarlyStoppingMonitor(predictor=_recurrent_predictors()[kind], band=0.5)
    env = TransformedEnv(GymEnv("Pendulum-v1"), Compose(StepCounter(max_steps=12), monitor.make_tensordict_primer()))
    with torch.no_grad(), pytest.raises(KeyError, match=r"'is_init'.*InitTracker"):
        env.rollout(3, TensorDictSequential(monitor, make_actor()), break_when_any_done=False)


def test_monitor_checks_recurrent_inputs_in_step_mode_only():
    from tensordict import TensorDict

    monitor = EarlyStoppingMonitor(predictor=_recurrent_predictors()["gru"], band=0.5)
    is_init = torch.zeros(2, 4, 1, dtype=torch.bool)
    is_init[:, 0] = True
    episodes = TensorDict({"observation": torch.randn(2, 4, 3), "is_init": is_init,
                           "step_count": torch.arange(4).expand(2, 4).unsqueeze(-1)}, [2, 4])
    with torch.no_grad(), set_recurrent_mode(True):  # whole episodes: no state to carry in
        assert monitor(episodes)["stop"].shape == (2, 4, 1)
