"""Exact continuation outcomes on real MetaWorld physics equal plain replays from a fresh env."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data.vla import UniformActionTokenizer
from torchrl.modules.vla import VLAWrapperBase

from envs.action_ranking import probe_greedy_episode
from envs.factory import make_env
from envs.lookahead import Lookahead
from torchrl_tdqc.modules import token_signals
from torchrl_tdqc.search import SamplingTokenPolicy

TASK, VARIATION = "reach-v3", 4


class Reacher(VLAWrapperBase):
    """A token-head TorchRL VLA heading for the reach goal (so continuations can succeed): logits
    peak at the bin nearest ``10 * (goal - hand)`` per dimension. Besides the VLA schema it
    writes the predictors' signals and features, as the MetaWorld token policy does."""

    def __init__(self):
        super().__init__(
            input_mode="preprocessed", observation_key="observation", action_dim=4, chunk_size=1,
            action_head="tokens", vocab_size=256, output_mode="both", return_logits=True,
            action_tokenizer=UniformActionTokenizer(256, low=-1.0, high=1.0),
        )
        self.register_buffer("centres", -1 + (2 * torch.arange(256) + 1) / 256)
        self.out_keys = [*self.out_keys, "action", "token_probs", "token_entropy", "chosen_token_probs", "features"]

    def action_logits(self, td):
        obs = td["observation"]
        target = torch.cat([(10 * (obs[..., 36:39] - obs[..., 0:3])).clamp(-1, 1), torch.zeros_like(obs[..., :1])], -1)
        return -(self.centres - target.unsqueeze(-1)).abs() * 100

    def decode(self, tokens):
        return self.centres[tokens]

    def _predict(self, td):
        return self.action_logits(td).flatten(-2)

    def forward(self, td, **kwargs):
        td = super().forward(td, **kwargs)
        tokens = td["vla_action", "tokens"][..., 0, :]
        signals = token_signals(self.action_logits(td), tokens, top_k=3)
        td["action"] = self.decode(tokens)
        td["token_probs"] = signals.token_probs
        td["token_entropy"] = signals.token_entropy
        td["chosen_token_probs"] = signals.chosen_token_probs
        td["features"] = td["observation"][..., :3]
        return td


def _replay(max_steps, prefix, action, policy):
    """A fresh env: the prefix's actions, ``action``, then greedy play until done."""
    env = make_env(TASK, VARIATION, max_steps=max_steps)
    td = env.reset()
    observations = []
    for a in [*prefix, action]:
        td = env.step(td.set("action", a))
        observations.append(td["next", "observation"])
        if td["next", "done"]:
            break
        td = td["next"].clone()
    else:
        rollout = env.rollout(max_steps, SamplingTokenPolicy(policy=policy), tensordict=td, auto_reset=False)
        observations += list(rollout["next", "observation"])
        td = rollout[-1]
    return bool(td["next", "success"]), int(td["next", "step_count"]), torch.stack(observations[len(prefix):])


@pytest.mark.parametrize("max_steps, action", [(60, [1.0, -1.0, 0.0, 0.0]), (60, [-0.2, 0.3, 0.1, 1.0]), (12, [0.0, 0.0, 0.0, 0.0])])
def test_continuation_equals_a_replay_from_a_fresh_env(max_steps, action):
    policy = Reacher()
    env = make_env(TASK, VARIATION, max_steps=max_steps)
    td = env.reset()
    prefix = []
    for _ in range(5):
        td = SamplingTokenPolicy(policy=policy)(td)
        prefix.append(td["action"].clone())
        td = env.step(td)["next"].clone()
    look = Lookahead(env)
    before = look(torch.zeros(4))
    result = look.continuation(torch.tensor(action), policy, record=3)
    success, end_step, observations = _replay(max_steps, prefix, torch.tensor(action), policy)
    assert (result.success, result.end_step) == (success, end_step)
    assert success == (max_steps == 60)  # the reacher reaches within 60 steps, not within 12
    assert torch.equal(result.first_steps["observation"], observations[:3])
    # The env is left exactly where it was.
    assert torch.equal(look(torch.zeros(4))["observation"], before["observation"])


def test_probing_leaves_the_greedy_episode_unchanged_and_greedy_rows_match_it():
    policy = Reacher()
    plain = make_env(TASK, VARIATION, max_steps=40).rollout(40, SamplingTokenPolicy(policy=policy))
    probed = probe_greedy_episode(
        make_env(TASK, VARIATION, max_steps=40), policy, num_candidates=4, temperature=1.5, probe_every=7,
        generator=torch.Generator().manual_seed(0), include_greedy=True, dedupe=True, depth=2,
    )
    assert torch.equal(probed.steps["next", "observation"], plain["next", "observation"])
    assert probed.success == bool(plain["next", "success"].any())
    assert [p.step for p in probed.probes] == list(range(0, len(plain), 7))
    for p in probed.probes:
        assert p.outcome[0] == float(probed.success)  # greedy's continuation is the episode itself
        assert torch.equal(p.tokens[0], p.tokens[1])  # include_greedy: candidate 0 is greedy
        assert len({tuple(r) for r in p.tokens[1:].tolist()}) == len(p.tokens) - 1  # dedupe
        assert all(la.batch_size[0] <= 2 and "token_probs" in la.keys() for la in p.lookahead)
    with pytest.raises(ValueError, match="probe_every"):
        probe_greedy_episode(make_env(TASK, VARIATION, max_steps=5), policy, num_candidates=2, temperature=1.0, probe_every=0)


def test_ranking_script_guides_and_summary():
    from envs import ranking_experiment as action_ranking

    assert action_ranking.parse_guides(["rnn-tdqc", "random"]) == (["RNN-TDQC", "random"], ["RNN-TDQC"])
    for names, match in [([], "empty"), (["max_prob"], "learned"), (["SAFE-MLP"], "learned"), (["beam"], "neither"),
                         (["random", "random"], "repeated")]:
        with pytest.raises(ValueError, match=match):
            action_ranking.parse_guides(names)
    # Two states of one failed greedy episode: at step 0 candidate 2 rescues it; the guide ranks it first.
    rows = []
    for state, step, outcomes, scores in [(0, 0, [0, 0, 1], [0.2, 0.1, 0.9]), (1, 70, [0, 0, 0], [0.3, 0.2, 0.1])]:
        for r, (o, s) in enumerate(zip(outcomes, scores)):
            rows.append(dict(state=state, step=step, episode="0/t/0", is_greedy=r == 0, outcome=float(o), **{"score/g": s}))
    summary = action_ranking.summarise_group(rows, ["score/g"], early_step=60)
    assert (summary["greedy"], summary["oracle"], summary["headroom"]["rescuable"]) == (0.0, 1.0, 1)
    assert summary["guides"]["g"] == dict(auc=1.0, pairs=1, auc_states=1, auc_early=1.0, pairs_early=1,
                                          one_deviation=1.0, deviated=1.0, top_rescues=1.0, random_rescues=0.5)


def test_deep_lookahead_equals_stepping_the_env_and_counts_every_step():
    from envs.search import MetaWorldLookahead, value_guided_policy

    policy = Reacher()
    env = make_env(TASK, VARIATION, max_steps=30)
    td = env.reset()
    actions = torch.tensor([[1.0, -1.0, 0.0, 0.0], [-0.5, 0.5, 0.2, 0.0]])
    deep = MetaWorldLookahead(env, policy=policy, depth=3)(td, actions)
    assert deep.batch_size == (2, 3)
    for m in range(2):
        twin = make_env(TASK, VARIATION, max_steps=30)
        step = twin.reset().set("action", actions[m])
        for h in range(3):
            step = twin.step(step)
            for key in ("observation", "reward", "done", "step_count"):
                assert torch.equal(deep[m, h][key], step["next", key]), (m, h, key)
            step = SamplingTokenPolicy(policy=policy)(step["next"].clone())
    search = value_guided_policy(env, policy, None, selection="entropy", num_candidates=3, depth=2, dedupe=False)
    rollout = env.rollout(4, search)
    assert rollout["extra_sim_steps"].squeeze(-1).tolist() == [6, 6, 6, 6]
    with pytest.raises(ValueError, match="needs the policy"):
        MetaWorldLookahead(env, depth=2)


@pytest.mark.parametrize("policy_kind", ["reacher", "token_mlp"])
def test_lockstep_deep_lookahead_equals_one_candidate_at_a_time(policy_kind):
    from envs.policy import TokenPolicy

    torch.manual_seed(0)
    policy = Reacher() if policy_kind == "reacher" else TokenPolicy(num_tasks=10)
    # Success ends the episode: the reacher's candidates reach the goal at different depths
    # (36 or 37 steps after step 2) and are padded to the 45 steps; the token MLP's are truncated.
    env = make_env(TASK, VARIATION, max_steps=60 if policy_kind == "reacher" else 12)
    td = env.reset()
    for _ in range(2):
        td = env.step(SamplingTokenPolicy(policy=policy)(td))["next"]
    look = Lookahead(env)
    actions = torch.rand(6, 4, generator=torch.Generator().manual_seed(1)) * 2 - 1
    before = env.base_env._env.current.unwrapped.data.qpos.copy()
    lockstep = look.batch(actions, policy=policy, depth=45)
    one_by_one = torch.stack([look.deep(a, policy, 45) for a in actions], 0)
    assert lockstep.batch_size == (6, 45)
    assert (lockstep.exclude("task_onehot") == one_by_one.exclude("task_onehot")).all()
    assert torch.equal(lockstep["task_onehot"], one_by_one["task_onehot"])
    assert (env.base_env._env.current.unwrapped.data.qpos == before).all()
    ended = lockstep["done"].squeeze(-1).int().argmax(-1).tolist()
    assert lockstep["done"][:, -1].all()
    if policy_kind == "reacher":
        assert len(set(ended)) > 1 and lockstep["success"][:, -1].all(), ended
    else:
        assert ended == [9] * 6  # truncated at the 12-step limit, 10 steps after step 2


def test_learned_guides_score_continuations_that_end_within_the_lookahead_by_their_outcome():
    import numpy as np
    from tensordict import TensorDict

    from envs.action_ranking import Probe
    from envs.ranking_experiment import guide_scores
    from torchrl_tdqc.modules import RecurrentSuccessPredictor

    torch.manual_seed(0)
    net = RecurrentSuccessPredictor("features", (3,), hidden_size=4)
    steps = lambda h: TensorDict({"features": torch.randn(h, 3), "token_entropy": torch.rand(h, 4)}, [h])  # noqa: E731
    # At step 5: row 0 runs past the lookahead, row 1 succeeds at step 6, row 2 fails at step 7 (the step limit).
    probe = Probe(step=5, tokens=torch.zeros(3, 4, dtype=torch.int64), outcome=torch.tensor([0.0, 1.0, 0.0]),
                  end_step=torch.tensor([200, 6, 7]), lookahead=[steps(2), steps(1), steps(2)])
    history = steps(6).select("features")
    scores = guide_scores(probe, history, ["RNN-TDQC", "probs_entropy"], {"RNN-TDQC": net}, np.random.default_rng(0), [1, 2])
    h1, h2 = scores["score/RNN-TDQC"], scores["score/RNN-TDQC@H2"]
    assert h1[1] == 1.0 and 0 < h1[2] < 1 and 0 < h1[0] < 1  # only row 1 ended within one step
    assert h2[1] == 1.0 and h2[2] == 0.0 and 0 < h2[0] < 1   # within two, row 2's failure is exact too
    # The guide's own estimate elsewhere; the entropy score is not a value and keeps its reading.
    assert h1[0] != h2[0] and scores["score/probs_entropy@H2"][2] == -float(probe.lookahead[2]["token_entropy"][-1].mean())


def test_the_q_guide_scores_each_row_action_without_the_lookahead():
    import numpy as np
    from tensordict import TensorDict

    from envs.action_ranking import Probe
    from envs.ranking_experiment import guide_scores, parse_guides
    from torchrl_tdqc.modules import RecurrentQGuide
    from torchrl_tdqc.search_diagnostics import action_values

    assert parse_guides(["q-tdqc", "RNN-TDQC"]) == (["Q-TDQC", "RNN-TDQC"], ["RNN-TDQC"])
    torch.manual_seed(0)
    q = RecurrentQGuide(history_shape=(3,), action_shape=(1, 4), num_tokens=8, hidden_size=4).set_keys(history="features")
    steps = lambda h: TensorDict({"features": torch.randn(h, 3)}, [h])  # noqa: E731
    tokens = torch.randint(8, (3, 4))
    # row 1 succeeds within the lookahead: a value guide would read 1.0, the Q-guide cannot see it
    probe = Probe(step=5, tokens=tokens, outcome=torch.tensor([0.0, 1.0, 0.0]), end_step=torch.tensor([200, 6, 200]),
                  lookahead=[steps(2), steps(1), steps(2)])
    history = steps(6)
    scores = guide_scores(probe, history, ["Q-TDQC"], {"Q-TDQC": q}, np.random.default_rng(0), [1, 2])
    expected = action_values(q, history, tokens).numpy()
    np.testing.assert_array_equal(scores["score/Q-TDQC"], expected)
    np.testing.assert_array_equal(scores["score/Q-TDQC@H2"], expected)
    assert 0 < expected[1] < 1


@pytest.mark.parametrize("max_steps", [40, 36])  # greedy succeeds at step 38: within 40, not within 36
def test_a_branch_is_the_greedy_prefix_the_candidate_and_its_continuation_labelled_with_its_exact_outcome(max_steps):
    """Each branched rollout (envs.branches) equals a replay from a fresh env: the greedy episode's first
    t actions, the candidate, then greedy play; its label is that replay's outcome, and it keeps the
    candidate and the continuation's first ``horizon`` steps where an action was taken."""
    from envs.branches import BranchSettings, play_branches
    from envs.factory import EpisodeSpec

    policy, horizon = Reacher(), 5
    settings = BranchSettings(variations_per_task=1, probe_every=8, max_probe_step=32, num_candidates=3,
                              temperature=3.0, horizon=horizon, max_steps=max_steps)
    rows = play_branches(policy, "mt10", [EpisodeSpec(TASK, VARIATION, 0)], settings)
    plain = make_env(TASK, VARIATION, max_steps=max_steps).rollout(max_steps, SamplingTokenPolicy(policy=policy))
    task, greedy, label = rows[0]
    assert task == TASK and torch.equal(greedy["action"], plain["action"]) and label == float(plain["next", "success"].any())
    assert len(rows) > 3
    for _, branch, label in rows[1:]:
        differs = (branch["action"][: len(plain)] != plain["action"][: branch.shape[0]]).any(-1)
        t = int(torch.nonzero(differs)[0])
        assert t in (0, 8, 16, 24, 32) and torch.equal(branch["token_probs"][: t + 1], plain["token_probs"][: t + 1])
        success, end_step, observations = _replay(max_steps, list(plain["action"][:t]), branch["action"][t], policy)
        assert label == float(success)
        taken = min(horizon, end_step - t - 1)
        assert branch.shape[0] == t + 1 + taken
        replayed = policy(TensorDict({"observation": observations[:taken]}, [taken]))
        assert torch.equal(branch["action"][t + 1:], replayed["action"])
        assert torch.equal(branch["token_probs"][t + 1:], replayed["token_probs"])


def test_branch_settings_are_checked_and_name_their_cache_key():
    from envs.branches import BranchSettings

    assert BranchSettings().name() == "branches-v5-every10-until60-M4-T1.5-H80-max200-s0"
    with pytest.raises(ValueError, match=r"q_guide.branches.horizon=0"):
        BranchSettings(horizon=0)
    with pytest.raises(ValueError, match="temperature"):
        BranchSettings(temperature=-1.0)
