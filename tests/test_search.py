"""Tests for value-guided test-time action search (torchrl_tdqc.search).

A small deterministic TorchRL env (a point moved by its action) with an exact
save/step/restore lookahead, a tiny token policy and hand-made predictors let every
decision of the search be recomputed independently.
"""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Compose, EnvBase, InitTracker, StepCounter, TransformedEnv
from torchrl.data.vla import UniformActionTokenizer
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type
from torchrl.modules import GRUModule, set_recurrent_mode
from torchrl.modules.vla import TinyVLA, VLAWrapperBase

from torchrl_tdqc.modules import token_signals
from torchrl_tdqc.search import SamplingTokenPolicy, ValueGuidedPolicy, candidate_tokens, exact_outcome_scores

TOP_K = 4  # the predictors' top-k token probabilities

D, K = 2, 9  # action dimensions, bins per dimension
SPEED = 0.25
GOAL = torch.tensor([0.6, -0.4])


class PointEnv(EnvBase):
    """A point in the plane; the action moves it by ``SPEED * action``. Deterministic."""

    def __init__(self, max_steps: int = 8):
        super().__init__(batch_size=torch.Size([]))
        self.max_steps = max_steps
        self.observation_spec = Composite(observation=Unbounded(shape=(2,)))
        self.action_spec = Bounded(-1.0, 1.0, shape=(D,))
        self.reward_spec = Unbounded(shape=(1,))
        self.pos = torch.zeros(2)
        self.t = 0

    def _reset(self, tensordict=None):
        self.pos = torch.tensor([-0.5, 0.3])
        self.t = 0
        return TensorDict(
            {
                "observation": self.pos.clone(),
                "done": torch.zeros(1, dtype=torch.bool),
                "terminated": torch.zeros(1, dtype=torch.bool),
            },
            [],
        )

    def _step(self, tensordict):
        self.pos = self.pos + SPEED * tensordict["action"].clamp(-1, 1)
        self.t += 1
        reached = bool((self.pos - GOAL).norm() < 0.1)
        done = reached or self.t >= self.max_steps
        return TensorDict(
            {
                "observation": self.pos.clone(),
                "reward": torch.tensor([float(reached)]),
                "done": torch.tensor([done]),
                "terminated": torch.tensor([reached]),
            },
            [],
        )

    def _set_seed(self, seed):
        return seed

    def sim_state(self):
        return self.pos.clone(), self.t

    def lookahead(self, td: TensorDictBase, actions: torch.Tensor) -> TensorDictBase:
        """Save, step the simulator once per candidate, restore: exact by construction."""
        pos, t = self.sim_state()
        next_obs = []
        for action in actions:
            next_obs.append(self._step(TensorDict({"action": action}, []))["observation"])
            self.pos, self.t = pos.clone(), t
        return TensorDict({"observation": torch.stack(next_obs)}, [actions.shape[0]])


class TinyTokenPolicy(VLAWrapperBase):
    """A linear token-head TorchRL VLA on ``"observation"`` (D x K bins, chunk size 1).

    It writes only TorchRL's VLA schema (tokens, chunk, logits, log-probs): the search
    derives the predictors' signals and the env action itself.
    """

    def __init__(self, seed: int = 0):
        super().__init__(
            input_mode="preprocessed",
            observation_key="observation",
            action_dim=D,
            chunk_size=1,
            action_head="tokens",
            vocab_size=K,
            output_mode="both",
            action_tokenizer=UniformActionTokenizer(K, low=-1.0, high=1.0),
            return_logits=True,
        )
        gen = torch.Generator().manual_seed(seed)
        self.weight = torch.nn.Parameter(torch.randn(2, D * K, generator=gen) * 3)
        self.bias = torch.nn.Parameter(torch.randn(D * K, generator=gen))
        self.batch_shapes: list[tuple[int, ...]] = []

    def _predict(self, td):
        return td["observation"] @ self.weight + self.bias

    def action_logits(self, td):
        """Test helper: the logits ``[..., D, K]``."""
        return self._predict(td).unflatten(-1, (D, K))

    def decode(self, tokens):
        """Test helper: bin centres, computed independently of the tokenizer."""
        return -1.0 + (tokens.float() + 0.5) * (2.0 / K)

    def forward(self, td, **kwargs):
        self.batch_shapes.append(tuple(td.batch_size))
        return super().forward(td, **kwargs)


class CountingModule(TensorDictModuleBase):
    """Wraps a predictor, recording the batch shape of every call."""

    def __init__(self, module):
        super().__init__()
        self.module = module
        self.in_keys = module.in_keys
        self.out_keys = module.out_keys
        self.batch_shapes: list[tuple[int, ...]] = []
        self.calls: list[tuple[TensorDictBase, TensorDictBase]] = []

    def forward(self, td):
        self.batch_shapes.append(tuple(td.batch_size))
        inputs = td.clone()
        out = self.module(td)
        self.calls.append((inputs, out.clone()))
        return out


def goal_predictor():
    """P(success) rises as the observation nears GOAL: it prefers a known candidate."""

    def value(obs):
        return torch.sigmoid(-8.0 * (obs - GOAL).norm(dim=-1, keepdim=True) + 2.0)

    return TensorDictModule(value, ["observation"], ["state_value"])


def recurrent_predictor(seed: int = 0, hidden: int = 6):
    """A GRU over the policy's top-K probs, with a sigmoid head (TorchRL conventions)."""
    torch.manual_seed(seed)
    flatten = TensorDictModule(lambda p: p.flatten(-2), ["token_probs"], ["pred_in"])
    gru = GRUModule(input_size=D * 4, hidden_size=hidden, in_key="pred_in", out_key="embed")
    head = TensorDictModule(
        torch.nn.Sequential(torch.nn.Linear(hidden, 1), torch.nn.Sigmoid()), ["embed"], ["state_value"]
    )
    return TensorDictSequential(flatten, gru, head), gru


class SpyLookahead:
    def __init__(self, env):
        self.env = env
        self.calls: list[tuple[torch.Tensor, TensorDictBase]] = []

    def __call__(self, td, actions):
        out = self.env.lookahead(td, actions)
        self.calls.append((actions.clone(), out.clone()))
        return out


def make_env(primer_from=None, max_steps=8):
    transforms = [InitTracker(), StepCounter()]
    if primer_from is not None:
        transforms.append(primer_from.make_tensordict_primer())
    return TransformedEnv(PointEnv(max_steps=max_steps), Compose(*transforms))


def test_env_specs():
    check_env_specs(make_env())


def test_lookahead_leaves_env_exactly_as_before():
    torch.manual_seed(0)
    env, twin = make_env(), make_env()
    td, td_twin = env.reset(), twin.reset()
    actions = torch.rand(5, D) * 2 - 1
    for step in range(4):
        before = env.base_env.sim_state()
        next_obs = env.base_env.lookahead(td, actions)
        after = env.base_env.sim_state()
        assert torch.equal(before[0], after[0]) and before[1] == after[1]
        # Each looked-ahead observation is what a real step with that action gives.
        expected = td["observation"] + SPEED * actions
        torch.testing.assert_close(next_obs["observation"], expected)
        action = actions[step]
        td = env.step(td.set("action", action))
        td_twin = twin.step(td_twin.set("action", action))
        assert (td["next"] == td_twin["next"]).all()
        assert td["next", "step_count"].item() == step + 1
        td, td_twin = td["next"].clone(), td_twin["next"].clone()


def test_rollout_executes_the_candidate_the_predictor_prefers():
    torch.manual_seed(1)
    env = make_env()
    spy = SpyLookahead(env.base_env)
    policy = TinyTokenPolicy()
    search = ValueGuidedPolicy(
        policy=policy, lookahead=spy, predictor=goal_predictor(), num_candidates=6, temperature=1.5, top_k=TOP_K
    )
    rollout = env.rollout(8, search)
    steps = rollout.batch_size[0]
    assert len(spy.calls) == steps
    for t, (actions, _) in enumerate(spy.calls):
        # Independent computation: where each candidate lands, which is nearest the goal.
        landing = rollout[t]["observation"] + SPEED * actions
        best = int(torch.argmin((landing - GOAL).norm(dim=-1)))
        torch.testing.assert_close(rollout[t]["action"], actions[best])
        # The executed action's tokens and chosen-token probs describe it.
        tokens = rollout[t]["vla_action", "tokens"][0]
        torch.testing.assert_close(policy.decode(tokens), actions[best])
        torch.testing.assert_close(rollout[t]["vla_action", "chunk"][0], actions[best])
        probs = policy.action_logits(rollout[t]).softmax(-1)
        torch.testing.assert_close(
            rollout[t]["chosen_token_probs"], probs.gather(-1, tokens[:, None]).squeeze(-1)
        )
        torch.testing.assert_close(
            rollout[t]["vla_action", "log_probs"], probs.gather(-1, tokens[:, None]).log().sum()
        )
    # The env moved by exactly the executed actions: lookahead left no trace.
    torch.testing.assert_close(
        rollout["next", "observation"], rollout["observation"] + SPEED * rollout["action"]
    )
    assert rollout["next", "step_count"].squeeze(-1).tolist() == list(range(1, steps + 1))
    # Guided search reaches the goal the greedy policy misses.
    greedy = env.rollout(8, SamplingTokenPolicy(policy=policy, top_k=TOP_K))
    assert not greedy["next", "terminated"].any()
    assert rollout["next", "terminated"][-1].item()


def test_recurrent_state_advances_on_executed_steps_only():
    torch.manual_seed(2)
    predictor, gru = recurrent_predictor()
    counting = CountingModule(predictor)
    env = make_env(primer_from=gru)
    spy = SpyLookahead(env.base_env)
    policy = TinyTokenPolicy(seed=3)
    search = ValueGuidedPolicy(policy=policy, lookahead=spy, predictor=counting, num_candidates=5, top_k=TOP_K)
    rollout = env.rollout(8, search)
    steps = rollout.batch_size[0]
    rnn = gru.gru if hasattr(gru, "gru") else gru.lstm
    head = predictor[2].module

    # Recurrent-mode recomputation over the executed episode reproduces the online values.
    with set_recurrent_mode(True), torch.no_grad():
        replay = predictor(rollout.select("token_probs", "is_init").unsqueeze(0).clone())
    torch.testing.assert_close(replay["state_value"].squeeze(0), rollout["state_value"])

    # Each decision, recomputed with torch.nn.GRU from scratch on the executed prefix
    # followed by one candidate's next-step probs.
    executed_inputs = rollout["token_probs"].flatten(-2)
    candidate_calls = [out for inp, out in counting.calls if inp.batch_size == (5,)]
    with torch.no_grad():
        for t, (actions, next_obs) in enumerate(spy.calls):
            cand = token_signals(policy.action_logits(next_obs), top_k=TOP_K).token_probs.flatten(-2)
            prefix, _ = rnn(executed_inputs[: t + 1].unsqueeze(0))
            values = []
            for i in range(actions.shape[0]):
                seq = torch.cat([executed_inputs[: t + 1], cand[i : i + 1]])
                out, _ = rnn(seq.unsqueeze(0))
                values.append(head(out[0, -1]))
            values = torch.cat(values)
            # The candidates were scored from the state after the executed prefix.
            scored = candidate_calls[t]
            torch.testing.assert_close(scored["recurrent_state"][:, -1], prefix[0, -1].expand(5, -1))
            torch.testing.assert_close(scored["state_value"].squeeze(-1), values)
            torch.testing.assert_close(rollout[t]["action"], actions[int(values.argmax())])
    # One predictor forward over M candidates per searched step, not M; after the first
    # step the executed candidate's lookahead forward is the step's own.
    assert counting.batch_shapes == [()] + [(5,)] * steps


def test_batched_candidate_queries_and_counters():
    torch.manual_seed(3)
    predictor, gru = recurrent_predictor(seed=1)
    counting = CountingModule(predictor)
    env = make_env(primer_from=gru, max_steps=6)
    policy = TinyTokenPolicy(seed=5)
    lookahead = SpyLookahead(env.base_env)
    search = ValueGuidedPolicy(policy=policy, lookahead=lookahead, predictor=counting, num_candidates=7, top_k=TOP_K)
    rollout = env.rollout(6, search)
    steps = rollout.batch_size[0]
    # One policy and one predictor forward per searched step: the executed candidate's
    # lookahead forward serves as the next step's.
    assert policy.batch_shapes == [()] + [(7,)] * steps
    assert counting.batch_shapes == [()] + [(7,)] * steps
    assert all(a.shape == (7, D) for a, _ in lookahead.calls) and len(lookahead.calls) == steps
    assert rollout["searched"].shape == (steps, 1) and rollout["searched"].all()
    assert rollout["extra_sim_steps"].dtype == torch.int64
    assert rollout["extra_sim_steps"].sum().item() == 7 * steps
    # Only P(success) and the carried state come back from the predictor.
    assert not {"embed", "pred_in"} & set(rollout.keys())


def test_kept_next_step_forwards_equal_fresh_ones_and_need_the_same_inputs():
    torch.manual_seed(3)
    predictor, gru = recurrent_predictor(seed=1)
    env = make_env(primer_from=gru, max_steps=6)
    policy = TinyTokenPolicy(seed=5)
    search = ValueGuidedPolicy(policy=policy, lookahead=env.base_env.lookahead, predictor=predictor,
                               num_candidates=7, top_k=TOP_K)
    rollout = env.rollout(6, search)
    # The policy signals written at each step are a fresh greedy forward on that step's inputs.
    fresh = token_signals(policy.action_logits(rollout), top_k=TOP_K)
    torch.testing.assert_close(rollout["token_probs"], fresh.token_probs)
    torch.testing.assert_close(rollout["token_entropy"], fresh.token_entropy)
    # A step whose inputs differ from the kept ones (here: another observation) runs the policy itself.
    td = env.reset()
    search(td.clone())
    policy.batch_shapes.clear()
    search(td.set("observation", td["observation"] + 0.5))
    assert policy.batch_shapes[0] == ()


def test_infinite_threshold_never_searches_and_matches_greedy():
    torch.manual_seed(4)
    predictor, gru = recurrent_predictor(seed=2)
    env = make_env(primer_from=gru)
    policy = TinyTokenPolicy(seed=6)
    spy = SpyLookahead(env.base_env)
    search = ValueGuidedPolicy(
        policy=policy, lookahead=spy, predictor=predictor, num_candidates=4, threshold=math.inf, top_k=TOP_K
    )
    # Under RANDOM exploration (a collector's default) the search still reads the VLA greedily.
    with set_exploration_type(ExplorationType.RANDOM):
        guided = env.rollout(8, search)
    greedy = env.rollout(8, SamplingTokenPolicy(policy=policy, top_k=TOP_K))
    assert spy.calls == []
    assert not guided["searched"].any() and guided["extra_sim_steps"].sum().item() == 0
    torch.testing.assert_close(guided["action"], greedy["action"])
    torch.testing.assert_close(guided["vla_action", "tokens"], greedy["vla_action", "tokens"])
    logits = policy.action_logits(guided)
    assert torch.equal(guided["vla_action", "tokens"][:, 0], logits.argmax(-1))


def test_threshold_searches_exactly_when_predicted_failure_exceeds_it():
    torch.manual_seed(5)
    env = make_env()
    spy = SpyLookahead(env.base_env)
    predictor = goal_predictor()
    threshold = 0.95
    search = ValueGuidedPolicy(
        policy=TinyTokenPolicy(seed=1), lookahead=spy, predictor=predictor, num_candidates=3,
        threshold=threshold, top_k=TOP_K,
    )
    rollout = env.rollout(8, search)
    failure = 1 - predictor(rollout.select("observation").clone())["state_value"]
    expected = failure > threshold
    assert expected.any() and not expected.all(), "the test needs both kinds of steps"
    assert torch.equal(rollout["searched"], expected)
    assert torch.equal(rollout["extra_sim_steps"], expected.long() * 3)
    assert len(spy.calls) == int(expected.sum())


def test_entropy_selection_picks_the_lowest_mean_entropy_candidate():
    torch.manual_seed(6)
    env = make_env()
    spy = SpyLookahead(env.base_env)
    policy = TinyTokenPolicy(seed=2)
    search = ValueGuidedPolicy(policy=policy, lookahead=spy, selection="entropy", num_candidates=6, top_k=TOP_K)
    rollout = env.rollout(5, search)
    assert "state_value" not in rollout.keys()
    for t, (actions, next_obs) in enumerate(spy.calls):
        probs = policy.action_logits(next_obs).softmax(-1)
        mean_entropy = -(probs * probs.log()).sum(-1).mean(-1)
        torch.testing.assert_close(rollout[t]["action"], actions[int(torch.argmin(mean_entropy))])


def test_runs_inside_a_collector():
    torch.manual_seed(7)
    predictor, gru = recurrent_predictor(seed=3)
    env = make_env(primer_from=gru, max_steps=5)
    search = ValueGuidedPolicy(
        policy=TinyTokenPolicy(seed=4), lookahead=env.base_env.lookahead, predictor=predictor,
        num_candidates=3, top_k=TOP_K,
    )
    collector = Collector(env, search, frames_per_batch=10, total_frames=20)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    data = torch.cat(batches)
    assert data["searched"].all() and torch.all(data["extra_sim_steps"] == 3)
    # The env moved by exactly the executed actions.
    torch.testing.assert_close(data["next", "observation"], data["observation"] + SPEED * data["action"])
    # Recurrent state carried across steps and reset at each episode start.
    with set_recurrent_mode(True), torch.no_grad():
        replay = predictor(data.select("token_probs", "is_init").unsqueeze(0).clone())
    torch.testing.assert_close(replay["state_value"].squeeze(0), data["state_value"])


def test_sampling_policy_draws_from_the_tempered_distribution():
    policy = TinyTokenPolicy(seed=0)
    gen = torch.Generator().manual_seed(0)
    sampler = SamplingTokenPolicy(policy=policy, temperature=1.5, generator=gen, top_k=TOP_K)
    td = TensorDict({"observation": torch.tensor([0.1, -0.2])}, [])
    tokens = torch.stack([sampler(td.clone())["vla_action", "tokens"][0] for _ in range(3000)])
    expected = (policy.action_logits(td) / 1.5).softmax(-1)
    for d in range(D):
        freq = torch.bincount(tokens[:, d], minlength=K).float() / len(tokens)
        torch.testing.assert_close(freq, expected[d].detach(), atol=0.03, rtol=0)
    greedy = SamplingTokenPolicy(policy=policy, top_k=TOP_K)(td.clone())
    assert torch.equal(greedy["vla_action", "tokens"][0], policy.action_logits(td).argmax(-1))
    assert not greedy["searched"].item() and greedy["extra_sim_steps"].item() == 0


def _search(**kwargs):
    env = make_env()
    defaults = dict(policy=TinyTokenPolicy(), lookahead=env.base_env.lookahead, predictor=goal_predictor(), top_k=TOP_K)
    defaults.update(kwargs)
    return ValueGuidedPolicy(**defaults)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(num_candidates=0), ValueError, "num_candidates"),
        (dict(num_candidates=-3), ValueError, "num_candidates"),
        (dict(num_candidates=2.0), TypeError, "num_candidates"),
        (dict(temperature=0.0), ValueError, "temperature"),
        (dict(temperature=-1.0), ValueError, "temperature"),
        (dict(temperature=float("nan")), ValueError, "temperature"),
        (dict(predictor=TensorDictModule(torch.sigmoid, ["observation"], ["value"])), ValueError, "state_value"),
        (dict(predictor=None), ValueError, "predictor"),
        (dict(predictor=None, selection="entropy", threshold=0.3), ValueError, "predictor"),
        (dict(selection="beam"), ValueError, "selection"),
        (dict(threshold=float("nan")), ValueError, "threshold"),
        (dict(lookahead=None), TypeError, "lookahead"),
        (dict(policy=torch.nn.Linear(2, 2)), TypeError, "VLAWrapperBase"),
        (dict(policy=TinyVLA(action_dim=D, chunk_size=1)), ValueError, "token head"),
        (dict(policy=TinyVLA(action_dim=D, chunk_size=1, action_head="tokens", vocab_size=K)), ValueError,
         "action_tokenizer"),
        (dict(policy=TinyVLA(action_dim=D, chunk_size=2, action_head="tokens", vocab_size=K,
                             action_tokenizer=UniformActionTokenizer(K, low=-1.0, high=1.0))), ValueError,
         "chunk_size"),
    ],
)
def test_bad_arguments(kwargs, error, match):
    with pytest.raises(error, match=match):
        _search(**kwargs)
    with pytest.raises((ValueError, TypeError), match="temperature"):
        SamplingTokenPolicy(policy=TinyTokenPolicy(), temperature=0, top_k=TOP_K)


def test_bad_inputs_are_named():
    env = make_env()
    td = env.reset()
    bad_lookahead = _search(lookahead=lambda td, a: TensorDict({"observation": torch.zeros(2, 2)}, [2]))
    with pytest.raises(ValueError, match=r"batch_size \[10\]"):
        bad_lookahead(td.clone())
    with pytest.raises(ValueError, match="batch_size"):
        _search()(td.expand(3).clone())
    predictor, _ = recurrent_predictor()
    without_primer = _search(predictor=predictor)
    with pytest.raises(ValueError, match="make_tensordict_primer"):
        without_primer(td.clone())
    no_observation = _search(lookahead=lambda td, a: TensorDict({"obs": torch.zeros(10, 2)}, [10]))
    with pytest.raises(ValueError, match="policy's input keys"):
        no_observation(td.clone())


def test_include_greedy_keeps_greedy_unless_a_candidate_scores_higher():
    torch.manual_seed(8)
    env = make_env()
    policy = TinyTokenPolicy(seed=1)
    flat = TensorDictModule(lambda obs: torch.full((*obs.shape[:-1], 1), 0.5), ["observation"], ["state_value"])
    spy = SpyLookahead(env.base_env)
    search = ValueGuidedPolicy(
        policy=policy, lookahead=spy, predictor=flat, num_candidates=5, include_greedy=True, top_k=TOP_K
    )
    guided = env.rollout(8, search)
    greedy = env.rollout(8, SamplingTokenPolicy(policy=policy, top_k=TOP_K))
    # All candidates tie under a constant predictor: the first, greedy, one is executed.
    torch.testing.assert_close(guided["action"], greedy["action"])
    assert guided["searched"].all() and all(a.shape == (5, D) for a, _ in spy.calls)
    # With a discriminating predictor, the greedy action is candidate 0 and the best one is executed.
    spy = SpyLookahead(env.base_env)
    search = ValueGuidedPolicy(
        policy=policy, lookahead=spy, predictor=goal_predictor(), num_candidates=5, include_greedy=True, top_k=TOP_K
    )
    rollout = env.rollout(8, search)
    for t, (actions, _) in enumerate(spy.calls):
        torch.testing.assert_close(actions[0], policy.decode(policy.action_logits(rollout[t]).argmax(-1)))
        landing = rollout[t]["observation"] + SPEED * actions
        torch.testing.assert_close(rollout[t]["action"], actions[int(torch.argmin((landing - GOAL).norm(dim=-1)))])


@pytest.mark.parametrize("margin", [0.0, 0.003])
def test_margin_leaves_greedy_only_for_a_candidate_scored_more_than_margin_above_it(margin):
    env = make_env()
    policy = TinyTokenPolicy(seed=1)
    spy = SpyLookahead(env.base_env)
    search = ValueGuidedPolicy(policy=policy, lookahead=spy, predictor=goal_predictor(), num_candidates=6,
                               include_greedy=True, margin=margin, top_k=TOP_K,
                               generator=torch.Generator().manual_seed(4))
    rollout = env.rollout(10, search)
    value = goal_predictor().module
    held = left = 0
    for t, (actions, _) in enumerate(spy.calls):
        scores = value(rollout[t]["observation"] + SPEED * actions).squeeze(-1)
        best = int(torch.argmax(scores))
        expected = actions[best] if scores[best] - scores[0] > margin else actions[0]
        held += int(0 < scores[best] - scores[0] <= margin)
        left += int(scores[best] - scores[0] > margin)
        torch.testing.assert_close(rollout[t]["action"], expected)
    # The case decides both ways: a better-scored candidate held back by the margin, and one taken.
    assert left > 0 and (held > 0) == (margin > 0)


@pytest.mark.parametrize("success_key", ["success", None])
def test_a_lookahead_that_ends_scores_the_exact_outcome(success_key):
    env = make_env()
    # The guide rates candidate i at sigmoid(i): without exact outcomes the last one wins.
    rising = TensorDictModule(lambda obs: torch.sigmoid(obs[..., :1]), ["observation"], ["state_value"])
    seen = []

    def lookahead(td, actions, succeeds=2, fails=4):
        seen.append(actions.clone())
        num = actions.shape[0]
        done = torch.zeros(num, 1, dtype=torch.bool)
        success = torch.zeros(num, 1)
        done[fails] = True  # the episode ends there without success
        if succeeds is not None:
            done[succeeds], success[succeeds] = True, 1.0
        observation = torch.arange(num, dtype=torch.float32).unsqueeze(-1).expand(num, 2)
        return TensorDict({"observation": observation, "done": done, "success": success}, [num])

    chosen = {}
    for name, kwargs in (("success", {}), ("no success", dict(succeeds=None))):
        seen.clear()
        search = _search(lookahead=lambda td, a: lookahead(td, a, **kwargs), predictor=rising, num_candidates=5,
                         success_key=success_key)
        action = search(env.reset())["action"]
        chosen[name] = [i for i, a in enumerate(seen[0]) if torch.equal(a, action)]
    if success_key is None:
        assert 4 in chosen["success"] and 4 in chosen["no success"]
    else:
        # The success (exactly 1) beats every estimate; the failed end (exactly 0) loses to them all.
        assert 2 in chosen["success"] and 3 in chosen["no success"]


def test_exact_outcome_scores_replace_ended_lookaheads_by_their_outcome():
    values = torch.tensor([0.2, 0.9, 0.4, 0.7], dtype=torch.float64)
    succeeded = torch.tensor([True, False, False, True])
    ended = torch.tensor([True, True, False, False])  # success without the episode's end: still a success
    out = exact_outcome_scores(values, succeeded=succeeded, ended=ended)
    assert out.dtype == torch.float64 and out.tolist() == [1.0, 0.0, 0.4, 1.0]


def test_margin_needs_the_greedy_candidate():
    with pytest.raises(ValueError, match="include_greedy"):
        _search(margin=0.1)
    with pytest.raises(ValueError, match="margin"):
        _search(margin=-0.1, include_greedy=True)


# ----------------------------------------------------------------------------- levers
class DeepLookahead:
    """Each candidate, then ``depth - 1`` greedy steps of ``policy``, on a PointEnv; ``[M, depth]``."""

    def __init__(self, env, policy, depth):
        self.env, self.policy, self.depth = env, policy, depth
        self.calls: list[torch.Tensor] = []

    def __call__(self, td, actions):
        self.calls.append(actions.clone())
        pos, t = self.env.sim_state()
        rows = []
        for action in actions:
            obs, done = [], []
            for h in range(self.depth):
                out = self.env._step(TensorDict({"action": action}, []))
                obs.append(out["observation"])
                done.append(out["done"])
                if out["done"]:
                    obs += [obs[-1]] * (self.depth - h - 1)
                    done += [done[-1]] * (self.depth - h - 1)
                    break
                action = self.policy.decode(self.policy.action_logits(out).argmax(-1))
            self.env.pos, self.env.t = pos.clone(), t
            rows.append(TensorDict({"observation": torch.stack(obs), "done": torch.stack(done)}, [self.depth]))
        return torch.stack(rows, 0)


def test_candidate_tokens_dedupe_keeps_first_occurrences_in_order():
    logits = torch.randn(D, K)
    gen = torch.Generator().manual_seed(0)
    raw = candidate_tokens(logits, 30, 0.3, generator=torch.Generator().manual_seed(0))
    unique = candidate_tokens(logits, 30, 0.3, generator=gen, dedupe=True)
    expected = []
    for row in raw.tolist():
        if row not in expected:
            expected.append(row)
    assert unique.tolist() == expected and len(expected) < 30
    greedy_first = candidate_tokens(logits, 30, 0.3, generator=torch.Generator().manual_seed(0), include_greedy=True,
                                    dedupe=True)
    assert greedy_first[0].tolist() == logits.argmax(-1).tolist()


def test_dedupe_looks_ahead_each_distinct_candidate_once():
    torch.manual_seed(9)
    env = make_env()
    spy = SpyLookahead(env.base_env)
    search = ValueGuidedPolicy(policy=TinyTokenPolicy(seed=2), lookahead=spy, predictor=goal_predictor(),
                               num_candidates=8, temperature=0.3, dedupe=True, top_k=TOP_K)
    rollout = env.rollout(8, search)
    sizes = [len(a) for a, _ in spy.calls]
    assert all(len({tuple(r) for r in a.tolist()}) == len(a) for a, _ in spy.calls)
    assert min(sizes) < 8  # at temperature 0.3 duplicates occur and are dropped
    assert rollout["extra_sim_steps"].squeeze(-1).tolist() == sizes


def test_depth_two_reads_the_guide_after_a_greedy_step_and_counts_both_steps():
    torch.manual_seed(10)
    env = make_env(max_steps=6)
    policy = TinyTokenPolicy(seed=4)
    deep = DeepLookahead(env.base_env, policy, depth=2)
    search = ValueGuidedPolicy(policy=policy, lookahead=deep, predictor=goal_predictor(), num_candidates=5,
                               top_k=TOP_K)
    rollout = env.rollout(6, search)
    steps = rollout.batch_size[0]
    for t, actions in enumerate(deep.calls):
        # Independent arithmetic: land with the candidate, then with the greedy action there.
        first = rollout[t]["observation"] + SPEED * actions
        greedy = policy.decode(policy.action_logits(TensorDict({"observation": first}, [5])).argmax(-1))
        second = first + SPEED * greedy.clamp(-1, 1)
        remaining = 6 - t  # steps before the episode's cap: the last step's lookahead ends after one
        landing = second if remaining >= 2 else first
        torch.testing.assert_close(rollout[t]["action"], actions[int(torch.argmin((landing - GOAL).norm(dim=-1)))])
    expected = [5 * min(2, 6 - t) for t in range(steps)]
    assert rollout["extra_sim_steps"].squeeze(-1).tolist() == expected


def test_depth_scores_equal_a_recurrent_recomputation_of_the_lookahead():
    from torchrl_tdqc.search_diagnostics import continuation_values

    torch.manual_seed(11)
    predictor, gru = recurrent_predictor(seed=3)
    counting = CountingModule(predictor)
    env = make_env(primer_from=gru, max_steps=12)
    policy = TinyTokenPolicy(seed=7)
    deep = DeepLookahead(env.base_env, policy, depth=3)
    search = ValueGuidedPolicy(policy=policy, lookahead=deep, predictor=counting, num_candidates=4, top_k=TOP_K)
    rollout = env.rollout(5, search)
    for t, actions in enumerate(deep.calls):
        looked = DeepLookahead(env.base_env, policy, 3)  # recompute the lookahead from the executed state
        env.base_env.pos, env.base_env.t = rollout[t]["observation"].clone(), t
        looked_obs = looked(rollout[t], actions)
        candidates = looked_obs.set(
            "token_probs", token_signals(policy.action_logits(looked_obs), top_k=TOP_K).token_probs
        )
        values = continuation_values(predictor, rollout[: t + 1].select("token_probs"), candidates.select("token_probs"))
        torch.testing.assert_close(rollout[t]["action"], actions[int(values.argmax())])
    assert rollout["extra_sim_steps"].squeeze(-1).tolist() == [12] * 5


@pytest.mark.parametrize("rnn", ["gru", "lstm"])
def test_deep_scores_in_recurrent_mode_equal_step_by_step_scores(rnn):
    from torchrl_tdqc.modules import RecurrentSuccessPredictor

    torch.manual_seed(13)
    predictor = RecurrentSuccessPredictor("token_probs", (D, TOP_K), hidden_size=6, rnn=rnn)
    policy = TinyTokenPolicy(seed=8)
    rollouts, calls = [], []
    for sequence in (True, False):
        env = make_env(max_steps=12)
        env.append_transform(predictor.make_tensordict_primer())
        counting = CountingModule(predictor)
        search = ValueGuidedPolicy(policy=policy, lookahead=DeepLookahead(env.base_env, policy, depth=4),
                                   predictor=counting, num_candidates=5, generator=torch.Generator().manual_seed(0),
                                   top_k=TOP_K)
        assert search._sequence_predictor
        search._sequence_predictor = sequence  # the step-by-step loop, for reference
        rollouts.append(env.rollout(6, search))
        calls.append(counting.batch_shapes)
    torch.testing.assert_close(rollouts[0]["action"], rollouts[1]["action"])
    torch.testing.assert_close(rollouts[0]["state_value"], rollouts[1]["state_value"])
    # The current step, then per searched step the first looked-ahead step and the other three
    # as one [5, 3] sequence (the executed candidate's first step serves the next env step).
    assert calls[0][:5] == [(), (5,), (5, 3), (5,), (5, 3)]
    assert calls[1][:9] == [(), (5,), (5,), (5,), (5,), (5,), (5,), (5,), (5,)]


def test_search_every_searches_every_kth_step_within_the_window():
    env = make_env()
    spy = SpyLookahead(env.base_env)
    search = ValueGuidedPolicy(policy=TinyTokenPolicy(seed=1), lookahead=spy, predictor=goal_predictor(),
                               num_candidates=3, search_every=3, search_until_step=6, top_k=TOP_K)
    rollout = env.rollout(10, search)
    steps = rollout["step_count"].squeeze(-1).tolist()
    assert len(steps) >= 7 and rollout["searched"].squeeze(-1).tolist() == [s in (0, 3, 6) for s in steps]
    assert len(spy.calls) == 3 and "step_count" in search.in_keys
    with pytest.raises(ValueError, match="search_every"):
        _search(search_every=0)
    with pytest.raises(ValueError, match="StepCounter"):
        _search(search_every=2)(TensorDict({"observation": torch.zeros(2)}, []))


def test_search_until_step_searches_early_steps_only():
    torch.manual_seed(12)
    env = make_env()
    spy = SpyLookahead(env.base_env)
    search = ValueGuidedPolicy(policy=TinyTokenPolicy(seed=1), lookahead=spy, predictor=goal_predictor(),
                               num_candidates=3, search_until_step=2, top_k=TOP_K)
    rollout = env.rollout(8, search)
    steps = rollout["step_count"].squeeze(-1)
    assert rollout["searched"].squeeze(-1).tolist() == (steps <= 2).tolist()
    assert rollout["extra_sim_steps"].squeeze(-1).tolist() == [3 if s <= 2 else 0 for s in steps.tolist()]
    assert len(spy.calls) == 3 and "step_count" in search.in_keys
    with pytest.raises(ValueError, match="search_until_step"):
        _search(search_until_step=-1)
    no_counter = _search(search_until_step=3)
    with pytest.raises(ValueError, match="StepCounter"):
        no_counter(TensorDict({"observation": torch.zeros(2)}, []))
