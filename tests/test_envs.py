"""Tests of the MetaWorld benchmark (envs/): small — two tasks, a few short episodes."""
from __future__ import annotations

import json
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from envs.bc import BCConfig, train_token_policy
from envs.demos import record_demos
from envs.factory import (
    EpisodeSpec,
    ScheduleCursor,
    TaskEnvPool,
    make_env,
    make_schedule_env,
    sample_variation,
    task_env,
    variation_seed,
)
from envs.lookahead import Lookahead
from envs.policy import TokenPolicy, checkpoint_hash, tokenize
from envs.rollouts import collect_dataset, collect_episodes, episode_plan
from torchrl_tdqc.data import load_dataset, validate_trajectories

TASKS = ["reach-v3", "drawer-close-v3"]
MT10_IDS = {"reach-v3": 0, "drawer-close-v3": 5}
SIGNALS = ["token_probs", "token_entropy", "chosen_token_probs", "features", "action", ("vla_action", "tokens")]


@pytest.fixture(scope="module")
def policy() -> TokenPolicy:
    torch.manual_seed(0)
    return TokenPolicy(num_tasks=10, hidden_sizes=[32, 32])


def _greedy_rollout(env, policy, steps):
    return env.rollout(steps, policy, break_when_any_done=False)


# -- env factory -------------------------------------------------------------------------
@pytest.mark.parametrize("task,suite", [("reach-v3", None), ("push-wall-v3", "mt5x")])
def test_specs(task, suite):
    env = make_env(task, 7, suite=suite, max_steps=20)
    check_env_specs(env)
    td = env.reset()
    n = 10 if suite is None else 5
    assert td["observation"].dtype == torch.float32 and td["observation"].shape == (39,)
    assert td["task_onehot"].shape == (n,) and td["task_onehot"].sum() == 1
    assert int(td["task_id"]) == int(td["task_onehot"].argmax())
    assert "success" in env.full_observation_spec.keys() or "success" in env.observation_spec.keys()


def _wrapper_chain(env) -> list[tuple[str, object]]:
    chain = []
    while True:
        chain.append((type(env).__name__, getattr(env, "_max_episode_steps", None),
                      vars(env).get("terminate_on_success")))
        if not hasattr(env, "env"):
            return chain
        env = env.env


@pytest.mark.parametrize("task,terminate_on_success", [("push-v3", True), ("drawer-close-v3", False)])
def test_task_env_plays_what_gymnasium_make_plays(task, terminate_on_success):
    # task_env skips MT1's training goals; the env, its wrappers and its episodes must stay gym.make's
    import gymnasium as gym

    made = gym.make("Meta-World/MT1", env_name=task, seed=0, terminate_on_success=terminate_on_success,
                    max_episode_steps=40, disable_env_checker=True)
    fast = task_env(task, terminate_on_success=terminate_on_success, max_steps=40)
    assert _wrapper_chain(fast) == _wrapper_chain(made)
    assert fast.get_wrapper_attr("tasks") == [] and len(made.get_wrapper_attr("tasks")) == 50
    actions = np.random.default_rng(0).uniform(-1, 1, size=(45, 4))
    for env in (made, fast):
        env.get_wrapper_attr("toggle_sample_tasks_on_reset")(False)
    for seed in (3, 11):
        played = []
        for env in (made, fast):
            env.unwrapped.set_task(sample_variation(env.unwrapped, seed))
            obs, _ = env.reset()
            steps = [np.concatenate([obs, np.zeros(4)])]
            for action in actions:
                obs, reward, terminated, truncated, info = env.step(action)
                steps.append(np.concatenate([obs, [reward, terminated, truncated, info["success"]]]))
                if terminated or truncated:
                    break
            played.append(np.stack(steps))
        assert played[0].shape == played[1].shape and played[0].shape[0] <= 41
        np.testing.assert_array_equal(played[0], played[1])


def test_task_env_falls_back_to_gymnasium_make_without_metaworlds_builder(monkeypatch):
    import types

    import metaworld

    import envs.factory as factory

    # a MetaWorld without the builder: task_env is gymnasium.make's env, goals and all
    monkeypatch.setattr(factory, "metaworld", types.SimpleNamespace(ALL_V3_ENVIRONMENTS=metaworld.ALL_V3_ENVIRONMENTS))
    env = task_env("reach-v3", max_steps=30)
    assert len(env.get_wrapper_attr("tasks")) == 50 and env.spec.max_episode_steps == 30


def test_same_seed_same_rollout_and_other_seed_other_variation(policy):
    a = _greedy_rollout(make_env("reach-v3", 11, max_steps=25), policy, 25)
    b = _greedy_rollout(make_env("reach-v3", 11, max_steps=25), policy, 25)
    assert (a == b).all()
    c = make_env("reach-v3", 12, max_steps=25).reset()
    assert not torch.equal(a["observation"][0], c["observation"])
    # every reset of a fixed-variation env replays the same initial state
    env = make_env("reach-v3", 11, max_steps=25)
    assert torch.equal(env.reset()["observation"], env.reset()["observation"])
    assert torch.equal(env.reset()["observation"], a["observation"][0])


def test_episode_ends_at_max_steps_and_on_success():
    env = make_env("reach-v3", 3, max_steps=15)
    td = env.rollout(100)  # stops at the first done
    assert td.batch_size == (15,) and bool(td["next", "truncated"][-1])
    # the scripted expert solves reach: with termination on, the episode stops at success
    from metaworld.policies import ENV_POLICY_MAP

    expert = ENV_POLICY_MAP["reach-v3"]()
    env = make_env("reach-v3", 3, max_steps=200)
    td = env.reset()
    for t in range(200):
        td["action"] = torch.as_tensor(np.clip(expert.get_action(td["observation"].double().numpy()), -1, 1)).float()
        td = env.step(td)
        if td["next", "done"]:
            break
        td = td["next"]
    assert bool(td["next", "terminated"]) and float(td["next", "success"]) == 1.0 and t < 199
    # SuccessReward: the reward is the success flag, paid once, at the (successful) last step.
    assert float(td["next", "reward"]) == 1.0


def test_collected_episodes_are_checked_against_the_vla_schema():
    from envs.rollouts import check_vla_schema

    episode = TensorDict({"observation": torch.zeros(3, 39), "action": torch.zeros(3, 4)}, [3])
    check_vla_schema(episode, "here")
    with pytest.raises(ValueError, match="here: .*missing action"):
        check_vla_schema(episode.exclude("action"), "here")
    with pytest.raises(ValueError, match="non-finite values in action"):
        check_vla_schema(episode.set("action", torch.full((3, 4), float("nan"))), "here")


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown task 'nope-v3'"):
        make_env("nope-v3", 0)
    with pytest.raises(ValueError, match="unknown task 'reach-v3' for suite 'mt5x'"):
        make_env("reach-v3", 0, suite="mt5x")
    with pytest.raises(ValueError, match="variation_seed"):
        make_env("reach-v3", -1)
    with pytest.raises(ValueError, match="max_steps"):
        make_env("reach-v3", 0, max_steps=501)
    with pytest.raises(ValueError, match="num_episodes=-3"):
        episode_plan("mt10", TASKS, -3, seed=0)
    with pytest.raises(ValueError, match="unknown task"):
        episode_plan("mt10", ["reach-v3", "bogus"], 2, seed=0)
    with pytest.raises(ValueError, match="unknown suite"):
        episode_plan("mt99", None, 2, seed=0)
    with pytest.raises(ValueError, match="num_envs=0"):
        make_schedule_env("mt10", [EpisodeSpec("reach-v3", 0, 0)], num_envs=0)


def test_variation_seeds_differ_and_are_stable():
    plan = episode_plan("mt10", TASKS, 3, seed=0)
    assert len({p.variation_seed for p in plan}) == 6
    assert sorted(p.episode for p in plan) == list(range(6))
    assert plan == episode_plan("mt10", TASKS, 3, seed=0)
    assert variation_seed(1, "reach-v3", 0) != variation_seed(0, "reach-v3", 0)


# -- lookahead ---------------------------------------------------------------------------
@pytest.mark.parametrize("task", ["pick-place-v3", "drawer-close-v3"])
def test_lookahead_restores_bit_for_bit(task):
    steps = 30
    generator = torch.Generator().manual_seed(0)
    actions = torch.rand(steps, 4, generator=generator) * 2 - 1
    candidates = torch.rand(steps, 5, 4, generator=generator) * 2 - 1
    plain, looked = make_env(task, 5, max_steps=steps), make_env(task, 5, max_steps=steps)
    look = Lookahead(looked)
    td_plain, td_looked = plain.reset(), looked.reset()
    for t in range(steps):
        preview = look.batch(candidates[t])  # look at 5 other actions first
        assert preview.batch_size == (5,) and preview["observation"].dtype == torch.float32
        single = look(actions[t])
        td_plain["action"], td_looked["action"] = actions[t], actions[t].clone()
        out_plain, out_looked = plain.step(td_plain)["next"], looked.step(td_looked)["next"]
        for key in ("observation", "reward", "success", "done", "terminated", "truncated", "step_count"):
            assert torch.equal(out_plain[key], out_looked[key]), (t, key)
            assert torch.equal(single[key], out_plain[key]), (t, key)
        td_plain, td_looked = out_plain, out_looked


def test_lookahead_rejects_other_envs_and_bad_actions():
    from torchrl.envs import GymEnv

    with pytest.raises(TypeError, match="make_env"):
        Lookahead(GymEnv("Pendulum-v1"))
    env = make_env("reach-v3", 0, max_steps=10)
    env.reset()
    with pytest.raises(ValueError, match="expected \\(M, 4\\)"):
        Lookahead(env).batch(torch.zeros(4))


# -- policy ------------------------------------------------------------------------------
def test_token_policy_outputs_are_its_own_probabilities(policy):
    td = TensorDict({"observation": torch.randn(6, 39), "task_onehot": torch.eye(10)[:6]}, [6])
    out = policy(td.clone())
    probs = torch.softmax(policy.action_logits(td), -1)
    tokens = out["vla_action", "tokens"][:, 0]
    assert torch.equal(tokens, probs.argmax(-1))
    assert torch.allclose(out["token_probs"], probs.sort(-1, descending=True).values[..., :10])
    assert torch.allclose(out["chosen_token_probs"], probs.max(-1).values)
    entropy = torch.distributions.Categorical(probs=probs).entropy()
    assert torch.allclose(out["token_entropy"], entropy, atol=1e-5)
    assert torch.equal(out["action"], policy.decode(tokens))
    assert torch.equal(out["vla_action", "chunk"][:, 0], out["action"])
    assert torch.equal(tokenize(out["action"]), tokens)
    # The schema's log-prob is the sum of the chosen tokens' log-probabilities.
    assert torch.allclose(out["vla_action", "log_probs"], probs.max(-1).values.log().sum(-1), atol=1e-5)
    assert out["features"].shape == (6, 32)


def test_batch_invariant_policy_gives_each_row_what_it_gets_alone():
    # a batched matmul rounds differently from one row's; batch_invariant makes every output of a
    # row (features, logits, the greedy tokens, the signals) the bits it gets in a batch of its own
    torch.manual_seed(1)
    policy = TokenPolicy(num_tasks=10, hidden_sizes=[64, 64], batch_invariant=True)
    obs, tasks = torch.randn(12, 39) * 3, torch.eye(10)[torch.randint(0, 10, (12,))]
    batched = policy(TensorDict({"observation": obs, "task_onehot": tasks}, [12]))
    keys = [k for k in batched.keys(True, True) if k not in ("observation", "task_onehot")]
    assert ("vla_action", "logits") in keys and "features" in keys
    for i in range(12):
        alone = policy(TensorDict({"observation": obs[i].clone(), "task_onehot": tasks[i].clone()}, []))
        for key in keys:
            assert torch.equal(batched[key][i], alone[key]), (i, key)
    # the same function: without the flag the batch agrees to rounding
    policy.batch_invariant = False
    plain = policy(TensorDict({"observation": obs, "task_onehot": tasks}, [12]))
    assert torch.allclose(plain["features"], batched["features"], atol=1e-5)
    assert torch.allclose(plain["vla_action", "logits"], batched["vla_action", "logits"], atol=1e-4)


def test_token_policy_samples_only_under_random_exploration(policy):
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    td = TensorDict({"observation": torch.randn(1, 39).expand(4000, 39), "task_onehot": torch.eye(10)[[2] * 4000]}, [4000])
    logits = policy.action_logits(td[:1])[0].detach()
    greedy = policy(td.clone())["vla_action", "tokens"][:, 0]
    assert (greedy == logits.argmax(-1)).all()
    hot = TokenPolicy.from_checkpoint(policy.save(Path(tempfile.mkdtemp()) / "p.pt"), temperature=2.0)
    with set_exploration_type(ExplorationType.RANDOM):
        torch.manual_seed(0)
        sampled = hot(td.clone())
    tokens = sampled["vla_action", "tokens"][:, 0]
    probs = torch.softmax(logits, -1)
    assert torch.allclose(
        sampled["chosen_token_probs"], probs.gather(-1, tokens.T).T
    )  # the model's own (temperature-1) probabilities of what was sampled
    # The sampled tokens follow softmax(logits / 2): compare the first dimension's top bin frequency.
    tempered = torch.softmax(logits / 2.0, -1)
    top = int(tempered[0].argmax())
    frequency = float((tokens[:, 0] == top).float().mean())
    assert abs(frequency - float(tempered[0, top])) < 4 * (float(tempered[0, top]) / 4000) ** 0.5 + 1e-3
    with pytest.raises(ValueError, match="temperature"):
        TokenPolicy(num_tasks=10, temperature=0.0)


def test_uniform_tokenizer_bins_are_the_policy_bins():
    # The bins of the first TokenPolicy format: edges -1 + 2k/256, centres -1 + (2k + 1)/256.
    policy = TokenPolicy(num_tasks=1)
    centres = -1 + (2 * torch.arange(256, dtype=torch.float32) + 1) / 256
    assert torch.equal(policy.decode(torch.arange(256)), centres)
    edges = -1 + torch.arange(257, dtype=torch.float32) * (2 / 256)
    below = torch.nextafter(edges, torch.tensor(-2.0))
    values = torch.cat([edges, below, torch.linspace(-1.5, 1.5, 100_001)])
    expected = torch.clamp(torch.floor((values.clamp(-1, 1) + 1) / 2 * 256), 0, 255).long()
    assert torch.equal(tokenize(values), expected)


def test_checkpoint_roundtrip_and_mismatch(tmp_path, policy):
    path = policy.save(tmp_path / "p.pt")
    loaded = TokenPolicy.from_checkpoint(path)
    td = TensorDict({"observation": torch.randn(3, 39), "task_onehot": torch.eye(10)[:3]}, [3])
    assert torch.equal(loaded(td.clone())["action"], policy(td.clone())["action"])
    assert len(checkpoint_hash(path)) == 16
    with pytest.raises(ValueError, match="num_tasks: checkpoint 10, policy 5"):
        TokenPolicy(num_tasks=5, hidden_sizes=[32, 32]).load_checkpoint(path)
    with pytest.raises(ValueError, match="hidden_sizes"):
        TokenPolicy(num_tasks=10, hidden_sizes=[64, 64]).load_checkpoint(path)
    torch.save({"weights": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not a TokenPolicy checkpoint.*train_policy.py"):
        TokenPolicy.from_checkpoint(tmp_path / "other.pt")


def test_first_format_checkpoints_still_load(tmp_path, policy):
    # The first format: no tokenizer, the bin centres as a buffer of the policy.
    state = {k: v for k, v in policy.state_dict().items() if not k.startswith("action_tokenizer.")}
    state["bin_centres"] = -1 + (2 * torch.arange(256, dtype=torch.float32) + 1) / 256
    payload = {"format": "envs.TokenPolicy/1", "config": policy.config, "state_dict": state, "extra": {}}
    torch.save(payload, tmp_path / "v1.pt")
    loaded = TokenPolicy.from_checkpoint(tmp_path / "v1.pt")
    td = TensorDict({"observation": torch.randn(5, 39), "task_onehot": torch.eye(10)[:5]}, [5])
    for key in ("action", "token_probs", "features", ("vla_action", "tokens")):
        assert torch.equal(loaded(td.clone())[key], policy(td.clone())[key])
    state["bin_centres"] = torch.linspace(-1, 1, 256)
    torch.save(payload, tmp_path / "v1-other-bins.pt")
    with pytest.raises(ValueError, match="not the uniform bins.*train_policy.py"):
        TokenPolicy.from_checkpoint(tmp_path / "v1-other-bins.pt")


def test_demos_and_behaviour_cloning_fit_the_expert():
    demos = record_demos("mt10", num_demos=2, tasks=["reach-v3"], extra_steps=3)
    assert demos["action"].abs().max() <= 1 and int(demos["demo"].max()) == 1
    assert (demos["task_id"] == 0).all()
    policy = train_token_policy(demos, BCConfig(steps=300, hidden_sizes=[64, 64]), progress=False)
    td = TensorDict({"observation": demos["observation"], "task_onehot": torch.eye(10)[demos["task_id"]]}, len(demos))
    accuracy = (policy(td)["vla_action", "tokens"][:, 0] == tokenize(demos["action"])).float().mean()
    assert accuracy > 0.5  # chance is 1/256


# -- rollouts ----------------------------------------------------------------------------
def test_collect_episodes_follow_the_plan(tmp_path, monkeypatch, policy):
    # two workers take episodes from one shared cursor as they finish: each planned episode
    # comes once, is the one a standalone env of its variation plays, and no cursor file is left
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    plan = episode_plan("mt10", TASKS, 3, seed=3)
    episodes = [e for e in collect_episodes(policy, plan, suite="mt10", max_steps=12, frames_per_batch=30)]
    assert sorted(int(e["episode_index"][0]) for e in episodes) == list(range(6))
    by_index = {int(e["episode_index"][0]): e for e in episodes}
    for spec in plan:
        ep = by_index[spec.episode]
        assert ep.batch_size[0] <= 12 and (ep["task_id"] == MT10_IDS[spec.task]).all()
        env = make_schedule_env("mt10", [spec], max_steps=12, repeat=True)
        alone = env.rollout(12, policy)
        assert torch.equal(alone["observation"], ep["observation"][: len(alone)])
        assert torch.equal(alone["token_probs"], ep["token_probs"][: len(alone)])
    assert list(tmp_path.glob("tdqc-schedule-cursor-*")) == []


def test_collected_episodes_do_not_depend_on_envs_per_worker(policy):
    # one env per worker, and three stepped as a batch: the same episodes, every entry bit for bit
    # (sensor noise on, episodes cut by the step limit and by success), and the caller's policy untouched
    plan = episode_plan("mt10", TASKS, 3, seed=5)
    kwargs = dict(suite="mt10", max_steps=14, frames_per_batch=24, obs_noise=0.02)
    runs = {n: {int(e["episode_index"][0]): e for e in collect_episodes(policy, plan, envs_per_worker=n, **kwargs)}
            for n in (1, 3)}
    assert sorted(runs[1]) == sorted(runs[3]) == list(range(6))
    for index, episode in runs[1].items():
        other = runs[3][index]
        assert sorted(map(str, episode.keys(True, True))) == sorted(map(str, other.keys(True, True)))
        for key in episode.keys(True, True):
            assert torch.equal(episode[key], other[key]), (index, key)
    assert policy.batch_invariant is False


def test_collect_episodes_batches_envs_only_for_a_batch_invariant_policy(policy):
    from envs.diversity import ActionDiversity, DiverseTokenPolicy

    diverse = DiverseTokenPolicy(policy=policy, diversity=ActionDiversity(share=0.5))
    plan = episode_plan("mt10", TASKS, 1, seed=0)
    with pytest.raises(ValueError, match="envs_per_worker=4 needs a policy .* DiverseTokenPolicy has none"):
        next(collect_episodes(diverse, plan, suite="mt10", envs_per_worker=4))
    with pytest.raises(ValueError, match="envs_per_worker=0"):
        next(collect_episodes(policy, plan, suite="mt10", envs_per_worker=0))


def test_batched_schedule_env_shares_its_cursor_and_task_envs():
    plan = [EpisodeSpec(task, variation_seed(0, task, i), 2 * i + k) for i in range(3) for k, task in enumerate(TASKS)]
    checked = make_schedule_env("mt10", plan, max_steps=6, num_envs=3)
    check_env_specs(checked)
    checked.close()
    # check_env_specs resets and steps, which takes schedule entries: a fresh env for the rest
    env = make_schedule_env("mt10", plan, max_steps=6, num_envs=3)
    td = env.reset()
    assert env.batch_size == (3,) and td["observation"].shape == (3, 39) and td["task_id"].shape == (3, 1)
    # the three envs took the schedule's first three entries, one each
    assert td["episode_index"].view(-1).tolist() == [0, 1, 2]
    assert td["task_id"].view(-1).tolist() == [MT10_IDS[t] for t in ("reach-v3", "drawer-close-v3", "reach-v3")]
    schedules = env.base_env._env.envs
    pool = schedules[0].pool
    assert all(s.pool is pool for s in schedules)
    # two reach episodes at once: the pool built a second reach env, and still one drawer-close env
    assert (pool.size("reach-v3"), pool.size("drawer-close-v3")) == (2, 1)
    # each env plays its episode as a standalone env of the same entry does
    actions = torch.rand(6, 3, 4) * 2 - 1
    steps = []
    for t in range(6):
        td["action"] = actions[t]
        td = env.step(td)
        steps.append(td["next", "observation"].clone())
        td = td["next"].clone()
    for row, spec in enumerate(plan[:3]):
        alone = make_schedule_env("mt10", [spec], max_steps=6, repeat=True)
        ta = alone.reset()
        for t in range(6):
            ta["action"] = actions[t, row]
            ta = alone.step(ta)
            assert torch.equal(ta["next", "observation"], steps[t][row]), (row, t)
            ta = ta["next"].clone()
    env.close()


def test_task_env_pool_lends_and_builds_on_demand():
    pool = TaskEnvPool(["reach-v3"], max_steps=10)
    first = pool.borrow("reach-v3")
    second = pool.borrow("reach-v3")
    assert first is not second and pool.size("reach-v3") == 2
    pool.give_back("reach-v3", first)
    assert pool.borrow("reach-v3") is first and pool.size("reach-v3") == 2
    assert pool.size("push-v3") == 0
    other = pool.borrow("push-v3")  # a task it did not start with: built
    assert pool.size("push-v3") == 1 and other.unwrapped.__class__.__name__.startswith("SawyerPush")
    pool.close()


def test_shared_schedule_cursor_hands_out_every_entry_once(tmp_path, monkeypatch):
    from concurrent.futures import ThreadPoolExecutor

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    cursor = ScheduleCursor(shared=True)
    # each take opens the file anew, so concurrent takers exclude each other as processes do
    with ThreadPoolExecutor(8) as pool:
        taken = list(pool.map(lambda _: cursor.take(), range(400)))
    assert sorted(taken) == list(range(400))
    cursor.close()
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_collected_dataset_valid_and_resume_equals_uninterrupted(tmp_path, policy):
    kwargs = dict(suite="mt10", tasks=TASKS, num_episodes=3, seed=0, max_steps=15, frames_per_batch=40, progress=False)
    full = collect_dataset(policy, tmp_path / "full", shard_size=2, policy_hash="abc", **kwargs)
    td, meta = load_dataset(full)
    index = validate_trajectories(td, required_keys=SIGNALS)
    assert len(index) == 6 and td["token_probs"].shape[1:] == (4, 10) and td["features"].shape[1:] == (32,)
    assert meta["collected_tasks"] == TASKS and meta["policy_hash"] == "abc" and meta["seed"] == 0
    # the contract: task_id indexes metadata["tasks"]
    assert [meta["tasks"][k] for k in index.task_id.tolist()] == [TASKS[0]] * 3 + [TASKS[1]] * 3
    assert [e["variation_seed"] for e in meta["episodes"]] == [variation_seed(0, TASKS[i // 3], i % 3) for i in range(6)]
    assert index.task_id.tolist() == [0, 0, 0, 5, 5, 5]
    assert not (tmp_path / "full.partial").exists()

    # interrupted after one shard, then resumed: the same dataset
    assert collect_dataset(policy, tmp_path / "resumed", shard_size=2, policy_hash="abc", max_new_episodes=2, **kwargs) is None
    shards = sorted((tmp_path / "resumed.partial").glob("shard-*"))
    assert len(shards) == 1 and not (tmp_path / "resumed").exists()
    with pytest.raises(ValueError, match="holds a different collection"):
        collect_dataset(policy, tmp_path / "resumed", shard_size=2, policy_hash="other", **kwargs)
    resumed = collect_dataset(policy, tmp_path / "resumed", shard_size=2, policy_hash="abc", **kwargs)
    td2, meta2 = load_dataset(resumed)
    assert td2.batch_size == td.batch_size and set(td2.keys(True, True)) == set(td.keys(True, True))
    for key in td.keys(True, True):
        assert torch.equal(td[key], td2[key]), key
    meta.pop("command"), meta2.pop("command")
    assert json.dumps(meta, sort_keys=True) == json.dumps(meta2, sort_keys=True)


# -- cache -------------------------------------------------------------------------------
def test_cache_home_and_atomic_writes(tmp_path, monkeypatch):
    from envs.cache import atomic_dir, cache_home, cache_path

    monkeypatch.setenv("TORCHRL_TDQC_HOME", str(tmp_path / "home"))
    assert cache_home() == tmp_path / "home" and cache_path("a", "b") == tmp_path / "home" / "a" / "b"
    monkeypatch.delenv("TORCHRL_TDQC_HOME")
    assert str(cache_home()).endswith(".cache/torchrl_tdqc")
    monkeypatch.setenv("TORCHRL_TDQC_HOME", str(tmp_path))
    target = tmp_path / "out"
    with atomic_dir(target) as tmp:
        (tmp / "x").write_text("1")
    with pytest.raises(RuntimeError):
        with atomic_dir(target) as tmp:
            (tmp / "x").write_text("2")
            raise RuntimeError("interrupted")
    # the failed write left the previous folder intact and no temporary behind
    assert (target / "x").read_text() == "1"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]
    # a folder outside the cache is not the cache's to replace
    monkeypatch.setenv("TORCHRL_TDQC_HOME", str(tmp_path / "elsewhere"))
    with pytest.raises(FileExistsError):
        with atomic_dir(target):
            pass
    assert (target / "x").read_text() == "1"


# -- graded-suite knobs ------------------------------------------------------------------
def _expert_successes(obs_noise: float, action_noise: float, seeds=range(6), steps=80) -> list[float]:
    """The scripted reach expert through the schedule env, one seeded variation per episode."""
    from metaworld.policies import ENV_POLICY_MAP

    from envs.factory import MetaWorldSchedule

    env = MetaWorldSchedule("mt10", [EpisodeSpec("reach-v3", variation_seed(7, "reach-v3", i), i) for i in seeds],
                            max_steps=steps, obs_noise=obs_noise, action_noise=action_noise)
    expert, outcomes, first_obs = ENV_POLICY_MAP["reach-v3"](), [], []
    for _ in seeds:
        obs, _ = env.reset()
        first_obs.append(obs["observation"])
        success = 0.0
        for _ in range(steps):
            obs, _, terminated, truncated, info = env.step(np.clip(expert.get_action(obs["observation"]), -1, 1))
            success = max(success, float(info["success"][0]))
            if terminated or truncated:
                break
        outcomes.append(success)
    env.close()
    return outcomes, np.stack(first_obs)


def test_deployment_noise_lowers_success_and_is_seeded():
    clean, clean_obs = _expert_successes(0.0, 0.0)
    noisy, noisy_obs = _expert_successes(0.1, 0.0)
    assert sum(clean) == len(clean)  # the expert reaches every goal without noise
    assert sum(noisy) < sum(clean)   # a sensor noise of 0.1 (the goal is within 0.05) makes it miss
    assert not np.allclose(clean_obs, noisy_obs)
    again, again_obs = _expert_successes(0.1, 0.0)  # the noise is a function of the variation seed
    assert again == noisy and np.array_equal(again_obs, noisy_obs)
    shaky, _ = _expert_successes(0.0, 1.0)
    assert sum(shaky) < sum(clean)
    with pytest.raises(ValueError, match="obs_noise=-0.1"):
        make_schedule_env("mt10", [EpisodeSpec("reach-v3", 1, 0)], obs_noise=-0.1)


def test_knobs_are_in_the_cache_keys_and_the_metadata(tmp_path, policy):
    from envs.datasets import dataset_path

    default = BCConfig()
    fewer = BCConfig(task_num_demos={"door-open-v3": 1, "reach-v3": 5})  # reach-v3 at the default count
    assert fewer.name() == default.name().replace("-n5-", "-n5-door-open1-")
    assert fewer.task_demo_counts()["door-open-v3"] == 1 and fewer.task_demo_counts()["push-v3"] == 5
    with pytest.raises(ValueError, match="unknown tasks \\['door-opn-v3'\\]"):
        BCConfig(task_num_demos={"door-opn-v3": 1}).name()
    assert dataset_path("mt10").name == dataset_path("mt10", obs_noise=0.0).name
    assert dataset_path("mt10", obs_noise=0.01, action_noise=0.2).name.startswith(
        "mt10-all-ep50-seed0-max500-obsnoise0.01-actnoise0.2-by-")
    path = collect_dataset(policy, tmp_path / "noisy", suite="mt10", tasks=["reach-v3"], num_episodes=1, max_steps=4,
                           progress=False, obs_noise=0.01, action_noise=0.2)
    _, meta = load_dataset(path)
    assert meta["deployment"] == {"obs_noise": 0.01, "action_noise": 0.2}


def test_per_task_demo_counts_select_each_tasks_first_demos(monkeypatch):
    import envs.bc as bc

    full = record_demos("mt10", num_demos=3, tasks=["reach-v3", "push-v3"], extra_steps=1)
    counts = {"reach-v3": 1, "push-v3": 2}
    chosen = bc._first_demos(full, {t: counts.get(t, 3) for t in bc.suite_tasks("mt10")}, "mt10")
    assert sorted(torch.unique(chosen["demo"]).tolist()) == [0, 3, 4]  # reach's first, push's first two
    assert torch.equal(chosen[chosen["task_id"] == 0]["observation"], full[full["demo"] == 0]["observation"])
    # noise-free: recording only the demos used gives the very steps cut from the longer recording
    short = record_demos("mt10", num_demos=3, task_num_demos=counts, tasks=["reach-v3", "push-v3"], extra_steps=1)
    for key in ("observation", "action", "task_id"):
        assert torch.equal(short[key], chosen[key])
    # with action noise the generator runs through the tasks: the longer recording is cut instead
    asked = []
    monkeypatch.setattr(bc, "load_demos", lambda suite, **kw: asked.append(kw) or full)
    noisy = bc._select_demos(BCConfig(num_demos=3, task_num_demos=counts, action_noise=0.1))
    assert asked == [dict(num_demos=3, action_noise=0.1)] and torch.equal(noisy["observation"], chosen["observation"])
    bc._select_demos(BCConfig(num_demos=3, task_num_demos=counts))
    assert asked[-1] == dict(num_demos=3, task_num_demos={**{t: 3 for t in bc.suite_tasks("mt10")}, **counts},
                             action_noise=0.0)
    with pytest.raises(ValueError, match=r"task_num_demos\['push-v3'\]=0"):
        record_demos("mt10", task_num_demos={"push-v3": 0}, tasks=["push-v3"])


def test_mt50_is_metaworlds_fifty_tasks_each_solved_by_its_scripted_expert():
    from metaworld.env_dict import ML45_V3, MT50_V3
    from metaworld.policies import ENV_POLICY_MAP

    from envs.suites import ML45_TEST_TASKS, SUITES

    assert SUITES["mt50"] == tuple(MT50_V3) and len(set(SUITES["mt50"])) == 50
    assert set(ML45_TEST_TASKS) == set(ML45_V3["test"]) and set(ML45_TEST_TASKS) < set(SUITES["mt50"])
    assert set(SUITES["mt10"]) | set(SUITES["mt5x"]) < set(SUITES["mt50"])
    def solves(env, expert, variation_seed):
        env.unwrapped.set_task(sample_variation(env.unwrapped, seed=variation_seed))
        obs, _ = env.reset()
        for _ in range(500):
            obs, _, _, truncated, info = env.step(np.clip(expert.get_action(obs), -1.0, 1.0))
            if info["success"] > 0:
                return True
            if truncated:
                return False
        return False

    unsolved = []
    for task in SUITES["mt50"]:
        env = task_env(task)  # MetaWorld's builder without MT1's 50 training goals: seconds faster per task
        env.get_wrapper_attr("toggle_sample_tasks_on_reset")(False)
        # a scripted expert misses the odd variation; the suite needs one that it solves
        if not any(solves(env, ENV_POLICY_MAP[task](), seed) for seed in range(3)):
            unsolved.append(task)
        env.close()
    assert unsolved == []
