"""The simulator-free Q-guide inside the search experiment: counted MetaWorld steps, per-method depths."""
from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf

from envs import search_experiment
from envs.policy import TokenPolicy
from torchrl_tdqc.modules import RecurrentSuccessPredictor

metaworld_env = pytest.importorskip("metaworld.sawyer_xyz_env")

TASK, STEPS, EPISODES = "reach-v3", 12, 2


def _cfg(**search):
    return OmegaConf.create(dict(
        episodes_per_task=EPISODES, variation_seed_offset=5000, max_steps=STEPS,
        search=dict(num_candidates=3, temperature=1.5, include_greedy=True, dedupe=True, depth=4, margin=0.0,
                    search_until_step=None, search_every=1, **search),
        q_guide=dict(history="token_probs", hidden_size=8, action_embed_size=4, head_hidden=8),
    ))


@pytest.fixture
def raw_steps(monkeypatch):
    """Counts every MetaWorld physics step (the executed ones and any lookahead's)."""
    calls = []
    step = metaworld_env.SawyerXYZEnv.step

    def counted(self, action):
        calls.append(1)
        return step(self, action)

    monkeypatch.setattr(metaworld_env.SawyerXYZEnv, "step", counted)
    return calls


def _guides():
    torch.manual_seed(0)
    policy = TokenPolicy(num_tasks=10)
    shapes = dict(history_shape=[policy.action_dim, 10], action_shape=[1, policy.action_dim], num_tokens=policy.vocab_size)
    guide = search_experiment.build_q_guide(shapes, _cfg()).eval().requires_grad_(False)
    rnn = RecurrentSuccessPredictor("token_probs", (policy.action_dim, 10), hidden_size=8).eval().requires_grad_(False)
    return policy, {search_experiment.Q_GUIDE: guide, "RNN-TDQC": rnn}


def _play(names, raw_steps, cfg):
    policy, guides = _guides()
    counts = {}
    rows = []
    for method in search_experiment.parse_methods(names):
        before = len(raw_steps)
        rows += search_experiment.evaluate_task(TASK, "mt10", [method], policy, guides, 0, cfg)
        counts[method.name] = len(raw_steps) - before
    return rows, counts


def test_the_q_guide_takes_no_simulator_step_in_the_experiment(raw_steps):
    rows, counts = _play(["greedy", "Q-TDQC", "Q-TDQC@0.3", "RNN-TDQC/H1", "RNN-TDQC"], raw_steps, _cfg())
    by = {name: [r for r in rows if r["method"] == name] for name in counts}
    for name in ("greedy", "Q-TDQC", "Q-TDQC@0.3"):
        # exactly the executed steps: no physics step beyond the episode's own
        assert counts[name] == sum(r["length"] for r in by[name]), name
        assert all(r["extra_sim_steps"] == 0 for r in by[name])
    assert sum(r["searched_steps"] for r in by["Q-TDQC"]) == sum(r["length"] for r in by["Q-TDQC"])
    # the counter sees lookaheads: the simulator methods' extra steps are all physics steps
    for name, depth in (("RNN-TDQC/H1", 1), ("RNN-TDQC", 4)):
        extra = sum(r["extra_sim_steps"] for r in by[name])
        assert extra > 0 and counts[name] == sum(r["length"] for r in by[name]) + extra, name
        assert extra <= 3 * depth * sum(r["searched_steps"] for r in by[name])
    assert all(r["seconds"] > 0 for r in rows)


def test_a_method_depth_overrides_the_config_depth(raw_steps):
    rows, _ = _play(["RNN-TDQC/H1"], raw_steps, _cfg())
    rows_default, _ = _play(["RNN-TDQC"], raw_steps, _cfg())
    one_step = OmegaConf.merge(_cfg(), {"search": {"depth": 1}})
    rows_h1, _ = _play(["RNN-TDQC"], raw_steps, one_step)
    keys = ("success", "length", "extra_sim_steps", "searched_steps", "deviated_steps")
    # RNN-TDQC/H1 under depth 4 plays exactly what RNN-TDQC plays under depth 1
    assert [[r[k] for k in keys] for r in rows] == [[r[k] for k in keys] for r in rows_h1]
    assert [r["extra_sim_steps"] for r in rows_default] != [r["extra_sim_steps"] for r in rows]


def test_a_continuous_q_guide_reads_the_decoded_action_and_takes_no_simulator_step(raw_steps):
    policy, guides = _guides()
    cfg = OmegaConf.merge(_cfg(), {"q_guide": {"action": "action"}})
    shapes = dict(history_shape=[policy.action_dim, 10], action_shape=[policy.action_dim], num_tokens=None)
    guide = search_experiment.build_q_guide(shapes, cfg).eval().requires_grad_(False)
    assert guide.num_tokens is None and guide.tensor_keys.action == "action"
    guides[search_experiment.Q_GUIDE] = guide
    method = search_experiment.parse_methods(["Q-TDQC"])
    rows = search_experiment.evaluate_task(TASK, "mt10", method, policy, guides, 0, cfg)
    assert len(raw_steps) == sum(r["length"] for r in rows) and all(r["extra_sim_steps"] == 0 for r in rows)
    assert sum(r["searched_steps"] for r in rows) == sum(r["length"] for r in rows)


def test_reusing_lookaheads_across_methods_changes_no_episode_and_saves_physics(raw_steps, monkeypatch):
    # the experiment's methods replay the same variations with the same candidate stream: where two of
    # them reach a state with the same candidates, the second reads the first's exact lookahead
    names = ["lookahead", "RNN-TDQC", "RNN-TDQC@0.2", "RNN-TDQC/H1"]
    policy, guides = _guides()
    methods = search_experiment.parse_methods(names)
    fresh = search_experiment.evaluate_task(TASK, "mt10", methods, policy, guides, 0, _cfg(reuse_lookahead=False))
    simulated = len(raw_steps)
    caches, real = [], search_experiment.LookaheadCache

    def spy():
        caches.append(real())
        return caches[-1]

    monkeypatch.setattr(search_experiment, "LookaheadCache", spy)
    shared = search_experiment.evaluate_task(TASK, "mt10", methods, policy, guides, 0, _cfg(reuse_lookahead=True))
    reused = len(raw_steps) - simulated
    drop = lambda rows: [{k: v for k, v in r.items() if k != "seconds"} for r in rows]  # noqa: E731
    assert drop(shared) == drop(fresh)  # every episode, every count, bit for bit
    (cache,) = caches
    assert cache.hits > 0 and len(cache) == cache.misses
    # the hits are physics not stepped again; each method is still charged its extra steps
    assert sum(r["length"] for r in shared) < reused < simulated


def test_branched_rollouts_join_only_the_seen_tasks_training_episodes(tmp_path, monkeypatch):
    """q_guide.branches: the branches of the held-out tasks never reach the Q-guide; the others join
    its training episodes under ids of their own, with the keys both hold."""
    from tensordict import TensorDict

    from torchrl_tdqc.data import build_dataset, episode_index, save_dataset

    def episodes(task_ids, length, offset):
        return [TensorDict({"token_probs": torch.full((length, 4, 3), (offset + i) / 1000), "action": torch.zeros(length, 4),
                            "task_id": torch.full((length,), t)}, [length]) for i, t in enumerate(task_ids)]

    rollouts = build_dataset(episodes([0, 0, 0, 1, 1, 1, 2, 2, 2], 5, 0),
                             labels=[1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0])
    rollouts.set("extra", torch.zeros(rollouts.shape[0]))  # a key the branches lack: left out of the joined train
    path = save_dataset(rollouts, tmp_path / "rollouts", {"tasks": ["a", "b", "c"]})
    branches = build_dataset(episodes([0, 1, 2, 2], 3, 100), labels=[1.0, 1.0, 0.0, 1.0])
    monkeypatch.setattr(search_experiment, "prepare_dataset", lambda *a, **k: path)
    monkeypatch.setattr(search_experiment, "q_guide_branches", lambda cfg: branches)
    cfg = OmegaConf.create(dict(dataset=dict(kind="path", path=str(path)), split=dict(seed=0, train_fraction=0.67),
                                q_guide=dict(diversity=None, branches=dict(variations_per_task=1))))
    plain = search_experiment.q_guide_split(OmegaConf.merge(cfg, {"q_guide": {"branches": None}}), [2])
    joined = search_experiment.q_guide_split(cfg, [2])
    assert torch.equal(joined.val_seen.get("token_probs"), plain.val_seen.get("token_probs"))
    added = episode_index(joined.train).episode.numpy()[len(episode_index(plain.train)):]
    assert len(added) == 2 and added.min() > int(plain.train.get("episode").max())
    starts = episode_index(joined.train).start.numpy()[len(episode_index(plain.train)):]
    assert [float(joined.train.get("token_probs")[s, 0, 0]) for s in starts] == pytest.approx([0.1, 0.101])  # tasks 0 and 1, not 2
    assert "extra" not in joined.train.keys() and set(joined.train.keys()) <= set(plain.train.keys())
