"""TorchRL's own token-head VLA (TinyVLA, no downloaded weights) monitored, calibrated and steered.

The env is the library's GoalImageEnv (image + state + instruction, deterministic, exact
lookahead). Every check compares with an independent computation: the predictor replayed
over the whole episode in recurrent mode, probabilities recomputed from the logits, the
candidates' landing points recomputed by hand.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch
from sklearn.metrics import roc_auc_score
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data.vla import UniformActionTokenizer, validate_vla_tensordict
from torchrl.envs import Compose, InitTracker, StepCounter, TransformedEnv
from torchrl.envs.transforms import SuccessReward
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type
from torchrl.modules import set_recurrent_mode
from torchrl.modules.vla import TinyVLA

from torchrl_tdqc.conformal import EarlyStoppingMonitor
from torchrl_tdqc.data import build_dataset, load_dataset, save_dataset, to_padded_episodes
from torchrl_tdqc.data.synthetic_env import GoalImageEnv
from torchrl_tdqc.modules import RecurrentSuccessPredictor, VLATokenSignals, token_signals
from torchrl_tdqc.objectives import TDQCLoss
from torchrl_tdqc.search import ValueGuidedPolicy
from torchrl_tdqc.training import fit_predictor, predict_padded

torch.set_num_threads(1)
D, V, K = 2, 256, 10


def tiny_vla(seed: int = 0, **kwargs) -> TinyVLA:
    torch.manual_seed(seed)
    vla = TinyVLA(
        action_dim=D,
        chunk_size=1,
        action_head="tokens",
        vocab_size=V,
        output_mode="both",
        action_tokenizer=UniformActionTokenizer(V, low=-1.0, high=1.0),
        return_logits=True,
        hidden_dim=32,
        **kwargs,
    )
    vla(GoalImageEnv().reset().unsqueeze(0))  # materialise the lazy layers
    return vla


def make_env(*transforms, max_steps: int = 20, seed: int = 0) -> TransformedEnv:
    env = TransformedEnv(
        GoalImageEnv(max_steps=max_steps, seed=seed),
        Compose(SuccessReward(success_key="success"), StepCounter(), InitTracker(), *transforms),
    )
    env.set_seed(seed)
    return env


def monitored_policy(vla, predictor, band):
    signals = VLATokenSignals.from_vla(vla, top_k=K, write_action=True)
    monitor = EarlyStoppingMonitor(predictor=predictor, band=band)
    return TensorDictSequential(vla, signals, monitor), monitor


def replay(predictor, rollout: TensorDict) -> torch.Tensor:
    """The predictor over the whole executed sequence in recurrent mode (independent of the step path)."""
    with set_recurrent_mode(True), torch.no_grad():
        out = predictor(rollout.select(predictor.in_key, "is_init").unsqueeze(0).clone())
    return out["state_value"].squeeze(0)


# -- the env ------------------------------------------------------------------------------
def test_env_is_deterministic_and_its_lookahead_is_exact():
    check_env_specs(make_env())
    env, twin = GoalImageEnv(seed=3), GoalImageEnv(seed=3)
    td, td_twin = env.reset(), twin.reset()
    actions = torch.linspace(-1, 1, 10).reshape(5, 2)
    for action in actions:
        preview = env.lookahead(td, actions)
        state = env.get_sim_state()
        td = env.step(td.set("action", action))["next"]
        td_twin = twin.step(td_twin.set("action", action))["next"]
        assert torch.equal(td["observation", "state"], td_twin["observation", "state"])
        assert torch.equal(td["observation", "image"], td_twin["observation", "image"])
        # The preview of the executed action is the real step, bit for bit.
        i = int(((actions == action).all(-1)).nonzero()[0])
        assert torch.equal(preview[i]["observation", "state"], td["observation", "state"])
        assert torch.equal(preview[i]["observation", "image"], td["observation", "image"])
        assert state[2] == env.get_sim_state()[2] - 1
        if td["done"]:
            break
    # Success depends on the actions: stepping straight to the goal succeeds.
    env = GoalImageEnv(seed=4, speed=0.5)
    td = env.reset()
    for _ in range(10):
        point, goal = td["observation", "state"][:2], td["observation", "state"][2:]
        td = env.step(td.set("action", (goal - point) / 0.5))["next"]
        if td["done"]:
            break
    assert td["success"].item() and td["terminated"].item()


def test_success_reward_is_the_sparse_terminal_reward():
    env = make_env()
    with set_exploration_type(ExplorationType.RANDOM):
        rollout = env.rollout(20, TensorDictSequential(tiny_vla(), VLATokenSignals(top_k=K, write_action=True)))
    expected = torch.zeros(rollout.batch_size[0], 1)
    expected[-1] = float(rollout["next", "success"][-1])
    assert torch.equal(rollout["next", "reward"], expected)


# -- the signals --------------------------------------------------------------------------
def test_token_signals_of_a_tinyvla_are_its_probabilities():
    vla = tiny_vla()
    td = GoalImageEnv().reset().unsqueeze(0).expand(3).clone()
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        out = VLATokenSignals.from_vla(vla, top_k=K, write_action=True)(vla(td))
    logits = out["vla_action", "logits"][:, 0].double().numpy()
    probs = np.exp(logits - logits.max(-1, keepdims=True))
    probs /= probs.sum(-1, keepdims=True)
    tokens = out["vla_action", "tokens"][:, 0].numpy()
    np.testing.assert_allclose(out["token_probs"].numpy(), -np.sort(-probs, -1)[..., :K], atol=1e-6)
    np.testing.assert_allclose(out["token_entropy"].numpy(), -(probs * np.log(probs)).sum(-1), atol=1e-5)
    np.testing.assert_allclose(
        out["chosen_token_probs"].numpy(), np.take_along_axis(probs, tokens[..., None], -1)[..., 0], atol=1e-6
    )
    assert torch.equal(out["action"], out["vla_action", "chunk"][:, 0])
    assert validate_vla_tensordict(out.set("action", out["action"])) == []


def test_token_signals_reject_bad_input():
    with pytest.raises(ValueError, match="top_k"):
        token_signals(torch.zeros(2, 5), top_k=6)
    with pytest.raises(ValueError, match="tokens shape"):
        token_signals(torch.zeros(2, 5), torch.zeros(3, dtype=torch.long), top_k=2)
    vla = TinyVLA(action_dim=D, chunk_size=1, action_head="tokens", vocab_size=V)
    with pytest.raises(ValueError, match="return_logits"):
        VLATokenSignals.from_vla(vla)
    with pytest.raises(KeyError, match="return_logits"):
        VLATokenSignals()(TensorDict({("vla_action", "tokens"): torch.zeros(1, 1, D, dtype=torch.long)}, [1]))
    with pytest.raises(ValueError, match="not an accepted key"):
        VLATokenSignals().set_keys(logits="x")
    # the module checks before its scripted step, as token_signals does
    logits = torch.randn(2, 3, D, V)
    with pytest.raises(ValueError, match=r"tokens shape \(2, 3, 1\) does not match"):
        VLATokenSignals()(TensorDict({("vla_action", "logits"): logits,
                                      ("vla_action", "tokens"): torch.zeros(2, 3, 1, dtype=torch.long)}, [2]))
    with pytest.raises(ValueError, match=rf"top_k={V + 1}.*V={V}"):
        VLATokenSignals(top_k=V + 1)(TensorDict({("vla_action", "logits"): logits,
                                                 ("vla_action", "tokens"): logits.argmax(-1)}, [2]))


@pytest.mark.parametrize("chunk_step", [0, 2])
def test_vla_token_signals_are_token_signals_bit_for_bit(chunk_step):
    # the module's scripted step runs token_signals' ops in its order: the datasets' numbers
    logits = 3 * torch.randn(5, 3, D, V)
    tokens = torch.randint(0, V, (5, 3, D))
    out = VLATokenSignals(top_k=K, chunk_step=chunk_step)(
        TensorDict({("vla_action", "logits"): logits, ("vla_action", "tokens"): tokens}, [5]))
    expected = token_signals(logits[:, chunk_step], tokens[:, chunk_step], top_k=K)
    assert torch.equal(out["token_probs"], expected.token_probs)
    assert torch.equal(out["token_entropy"], expected.token_entropy)
    assert torch.equal(out["chosen_token_probs"], expected.chosen_token_probs)


# -- the monitor --------------------------------------------------------------------------
@pytest.mark.parametrize("num_bins", [None, 5])
def test_lean_monitor_step_matches_recurrent_mode(num_bins):
    torch.manual_seed(0)
    predictor = RecurrentSuccessPredictor("token_probs", (4, K), hidden_size=16, num_bins=num_bins).eval()
    monitor = EarlyStoppingMonitor(predictor=predictor, band=torch.linspace(0.3, 0.6, 7))
    steps = 23
    is_init = torch.zeros(steps, 1, dtype=torch.bool)
    is_init[[0, 9, 15]] = True
    episode = TensorDict(
        {"token_probs": torch.rand(steps, 4, K), "is_init": is_init, "step_count": torch.arange(steps)[:, None]},
        [steps],
    )
    state, online = torch.zeros(1, 16), []
    with torch.no_grad():
        for t in range(steps):
            td = episode[t].clone().set("recurrent_state", state)
            td = monitor(td)
            state = td["next", "recurrent_state"]
            online.append(td)
    online = torch.stack(online)
    torch.testing.assert_close(online["state_value"], replay(predictor, episode), atol=1e-6, rtol=0)
    torch.testing.assert_close(online["failure_score"], 1 - online["state_value"], atol=0, rtol=0)
    band = torch.linspace(0.3, 0.6, 7)[episode["step_count"].clamp_max(6)]
    assert torch.equal(online["band"], band)
    assert torch.equal(online["stop"], online["failure_score"] > band)


def _episodes_of_logits(steps: int, envs: int, starts: list[list[int]], seed: int = 0) -> TensorDict:
    """``[steps, envs]`` token-head steps whose episodes start at ``starts[env]`` (resets mid-run)."""
    gen = torch.Generator().manual_seed(seed)
    logits = 3 * torch.randn(steps, envs, 1, 4, V, generator=gen)
    is_init = torch.zeros(steps, envs, 1, dtype=torch.bool)
    step_count = torch.zeros(steps, envs, 1, dtype=torch.long)
    for env, env_starts in enumerate(starts):
        is_init[env_starts, env] = True
        for t in range(1, steps):
            step_count[t, env] = 0 if is_init[t, env] else step_count[t - 1, env] + 1
    return TensorDict({("vla_action", "logits"): logits, ("vla_action", "tokens"): logits.argmax(-1),
                       "is_init": is_init, "step_count": step_count}, [steps, envs])


def _run_online(monitor, steps: TensorDict, hidden: int) -> TensorDict:
    """The monitor one step at a time over ``[T, B]`` steps, the state handed over as step_mdp does."""
    state, online = torch.zeros(steps.batch_size[1], 1, hidden), []
    with torch.no_grad():
        for t in range(steps.batch_size[0]):
            td = monitor(steps[t].clone().set("recurrent_state", state))
            state = td["next", "recurrent_state"]
            online.append(td)
    return torch.stack(online)


@pytest.mark.parametrize("with_signals", [True, False], ids=["VLATokenSignals", "token_probs"])
@pytest.mark.parametrize("envs, starts", [(1, [[0, 7, 19]]), (3, [[0, 11], [0, 4, 5, 20], [0, 16]])])
def test_fast_monitor_step_matches_the_episode_pass(envs, starts, with_signals):
    torch.manual_seed(1)
    predictor = RecurrentSuccessPredictor("token_probs", (4, K), hidden_size=16).eval()
    band = torch.linspace(0.35, 0.65, 9)
    monitor = EarlyStoppingMonitor(predictor=predictor, band=band,
                                   signals=VLATokenSignals(top_k=K) if with_signals else None)
    steps = _episodes_of_logits(26, envs, starts)
    # Independently: the signals recomputed from all logits at once, the predictor over each
    # env's whole run in recurrent mode (resets where is_init), the band read by hand.
    signals = token_signals(steps["vla_action", "logits"][..., 0, :, :], top_k=K)
    if not with_signals:  # the predictor's input given as the env would give it
        steps = steps.exclude("vla_action").set("token_probs", signals.token_probs)
    online = _run_online(monitor, steps, 16)
    episodes = TensorDict({"token_probs": signals.token_probs, "is_init": steps["is_init"]}, [26, envs])
    with torch.no_grad(), set_recurrent_mode(True):
        expected = predictor(episodes.transpose(0, 1))["state_value"].transpose(0, 1)
    torch.testing.assert_close(online["token_probs"], signals.token_probs, atol=0, rtol=0)
    torch.testing.assert_close(online["state_value"], expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(online["failure_score"], 1 - expected, atol=1e-6, rtol=0)
    expected_band = band[steps["step_count"].clamp_max(8)]
    assert torch.equal(online["band"], expected_band)
    assert torch.equal(online["stop"], online["failure_score"] > expected_band)
    assert online["stop"].any() and not online["stop"].all()  # the alarms are a real test
    # Offline alarms from the episode pass: the first step over the band, per episode.
    offline_stop = (1 - expected) > expected_band
    assert torch.equal(online["stop"], offline_stop)


def test_fast_monitor_step_refuses_a_layout_change_mid_run():
    # The checks are not cached after a good step: a later step that lost an entry is refused.
    predictor = RecurrentSuccessPredictor("token_probs", (4, K), hidden_size=8).eval()
    monitor = EarlyStoppingMonitor(predictor=predictor, band=0.5, signals=VLATokenSignals(top_k=K))
    steps = _episodes_of_logits(3, 1, [[0]])
    with torch.no_grad():
        state = monitor(steps[0].clone())["next", "recurrent_state"]
        good = steps[1].clone().set("recurrent_state", state)
        assert monitor(good.clone())["stop"].shape == (1, 1)
        lost = steps[1].clone()  # the primer's state is gone at a step that is not a start
        with pytest.raises(KeyError, match=r"primer.*make_tensordict_primer"):
            monitor(lost)
        assert "token_probs" not in lost.keys()  # refused before any work: the signals did not run
        with pytest.raises(KeyError, match=r"'is_init'.*InitTracker"):
            monitor(good.clone().exclude("is_init"))
        with pytest.raises(KeyError, match="StepCounter"):
            monitor(good.clone().exclude("step_count"))
        with pytest.raises(TypeError, match="integer step counts"):
            monitor(good.clone().set("step_count", good["step_count"].float()))
        with pytest.raises(ValueError, match=r">= 0.*got -3"):
            monitor(good.clone().set("step_count", torch.full((1, 1), -3)))
        wrong = EarlyStoppingMonitor(predictor=predictor, band=0.5, signals=VLATokenSignals(top_k=K - 1))
        with pytest.raises(ValueError, match=r"input_shape=\(4, 10\).*expected \[\.\.\., 4, 10\]"):
            wrong(good.clone())  # top-9 signals for a predictor of top-10 probabilities
        nan = good.clone()
        nan["vla_action", "logits"][..., 0] = float("nan")
        with pytest.raises(ValueError, match="NaN or inf"):
            monitor(nan)
        assert monitor(good.clone())["stop"].shape == (1, 1)  # and the good layout still runs


def test_monitor_keys_are_configurable():
    predictor = RecurrentSuccessPredictor("token_probs", (4, K), hidden_size=8)
    monitor = EarlyStoppingMonitor(predictor=predictor, band=0.5).set_keys(stop="alarm", step_count="t")
    assert "alarm" in monitor.out_keys and "t" in monitor.in_keys
    td = TensorDict({"token_probs": torch.rand(4, K), "is_init": torch.ones(1, dtype=torch.bool),
                     "t": torch.zeros(1, dtype=torch.long)}, [])
    assert monitor(td)["alarm"].shape == (1,)
    with pytest.raises(ValueError, match="not an accepted key"):
        monitor.set_keys(alarm="x")


def test_monitor_runs_inside_env_rollout():
    vla = tiny_vla()
    predictor = RecurrentSuccessPredictor("token_probs", (D, K), hidden_size=16).eval()
    policy, monitor = monitored_policy(vla, predictor, torch.full((20,), 0.5))
    env = make_env(monitor.make_tensordict_primer())
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        rollout = env.rollout(20, policy)
    torch.testing.assert_close(rollout["state_value"], replay(predictor, rollout), atol=1e-6, rtol=0)
    assert torch.equal(rollout["stop"], rollout["failure_score"] > 0.5)
    assert rollout["vla_action", "tokens"].shape == (rollout.batch_size[0], 1, D)


def test_monitor_runs_inside_a_collector():
    vla = tiny_vla(1)
    predictor = RecurrentSuccessPredictor("token_probs", (D, K), hidden_size=16).eval()
    policy, monitor = monitored_policy(vla, predictor, torch.full((20,), 0.5))
    env = make_env(monitor.make_tensordict_primer(), max_steps=8)
    collector = Collector(env, policy, frames_per_batch=40, total_frames=40)
    data = next(iter(collector))
    collector.shutdown()
    assert int(data["is_init"].sum()) >= 5  # several episodes, state reset at each start
    torch.testing.assert_close(data["state_value"], replay(predictor, data), atol=1e-6, rtol=0)


# -- calibration: TDQC on labelled TinyVLA rollouts ------------------------------------
def test_tdqc_predictor_trains_on_tinyvla_rollouts(tmp_path):
    vla = tiny_vla(2)
    env = make_env(max_steps=15)
    policy = TensorDictSequential(vla, VLATokenSignals.from_vla(vla, top_k=K, write_action=True))
    collector = Collector(env, policy, frames_per_batch=1500, total_frames=1500)  # RANDOM exploration
    data = next(iter(collector))
    collector.shutdown()
    data = data.exclude(("vla_action", "logits"))
    assert validate_vla_tensordict(data) == []
    ends = data["next", "done"].squeeze(-1).nonzero().squeeze(-1).tolist()
    starts = [0] + [e + 1 for e in ends[:-1]]
    episodes = [data[a : b + 1] for a, b in zip(starts, ends)]
    labels = [float(ep["next", "success"][-1]) for ep in episodes]
    episodes = [ep.select(("observation", "state"), "token_probs").set("task_id", torch.zeros(len(ep), dtype=torch.long))
                for ep in episodes]
    assert 0.2 < np.mean(labels) < 0.8, "the test needs both outcomes"
    path = save_dataset(build_dataset(episodes, labels=labels), tmp_path / "tinyvla", {"tasks": ["goal"]})
    dataset, _ = load_dataset(path)
    padded = to_padded_episodes(dataset)
    n = padded.batch_size[0]
    train, val = padded[: n * 2 // 3], padded[n * 2 // 3 :]
    torch.manual_seed(0)
    predictor = RecurrentSuccessPredictor(("observation", "state"), (4,), hidden_size=16)
    loss = TDQCLoss(predictor, class_weights=None)
    fit_predictor(predictor, loss, train, val, epochs=40, lr=3e-3, batch_size=16, patience=None, seed=0)
    score = predict_padded(predictor, val)
    mask = val["mask"]
    label = val["success"].squeeze(-1)
    brier = float(((score - label) ** 2)[mask].mean())
    base_rate = float(train["success"][:, 0].mean())
    constant = float(((base_rate - label) ** 2)[mask].mean())
    # The state (distance to the goal) predicts success: TDQC beats the base rate and ranks well.
    assert brier < constant
    assert roc_auc_score(label[mask].numpy(), score[mask].numpy()) > 0.7


# -- steering: value-guided search with an exact lookahead -----------------------------
def goal_predictor():
    """P(success) falls with the distance between point and goal (read from the state)."""

    def value(state):
        return torch.sigmoid(-10.0 * (state[..., :2] - state[..., 2:]).norm(dim=-1, keepdim=True) + 2.0)

    return TensorDictModule(value, [("observation", "state")], ["state_value"])


def test_value_guided_policy_steers_tinyvla():
    vla = tiny_vla(3)
    env = make_env(max_steps=12, seed=5)
    calls = []

    def lookahead(td, actions):
        out = env.base_env.lookahead(td, actions)
        calls.append((td["observation", "state"].clone(), actions.clone(), out["success"].clone(), out["done"].clone()))
        return out

    search = ValueGuidedPolicy(policy=vla, lookahead=lookahead, predictor=goal_predictor(), num_candidates=8, top_k=K)
    guided = [env.rollout(12, search) for _ in range(6)]
    # Each executed action is the candidate that lands nearest the goal (recomputed by hand),
    # except that a lookahead that ends scores its exact outcome: 1 on success, else 0.
    executed = torch.cat([r["action"] for r in guided])
    for (state, actions, success, done), action in zip(calls, executed):
        landing = (state[:2] + 0.2 * actions).clamp(-1, 1)
        value = torch.sigmoid(-10.0 * (landing - state[2:]).norm(dim=-1) + 2.0)
        score = torch.where(success.reshape(-1).bool(), 1.0, torch.where(done.reshape(-1).bool(), 0.0, value))
        best = int(torch.argmax(score))
        torch.testing.assert_close(action, actions[best])
    env.set_seed(5)
    with torch.no_grad():
        greedy = [env.rollout(12, TensorDictSequential(vla, VLATokenSignals.from_vla(vla, top_k=K, write_action=True)))
                  for _ in range(6)]
    guided_success = sum(bool(r["next", "success"][-1]) for r in guided)
    greedy_success = sum(bool(r["next", "success"][-1]) for r in greedy)
    assert guided_success > greedy_success
