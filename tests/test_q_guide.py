"""The action-conditioned success predictor Q(h_t, a) and the simulator-free search it drives.

- the TD target TDQCLoss gives a Q-guide, on hand-built episodes whose targets are
  computed by hand: SARSA's bootstrap through the action taken at t + 1, the label at the end;
- a Q-guide that knows which candidate succeeds (hand-set, and trained on a tiny case
  where the candidate's identity decides success) makes ``selection="q"`` pick what an
  oracle (the exact-outcome lookahead search) picks;
- ``selection="q"`` makes no simulator call, carries the guide's state, keeps the threshold;
- bad inputs are refused naming the key and the shape.
"""
from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.envs import Compose, EnvBase, InitTracker, StepCounter, TransformedEnv
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.data.vla import UniformActionTokenizer
from torchrl.modules import set_recurrent_mode
from torchrl.modules.vla import VLAWrapperBase

from torchrl_tdqc.data import build_dataset, to_padded_episodes
from torchrl_tdqc.modules import RecurrentQGuide, ValueHead
from torchrl_tdqc.objectives import TDQCLoss
from torchrl_tdqc.search import ValueGuidedPolicy, candidate_tokens

torch.set_num_threads(1)

D, K = 2, 9  # action dimensions, tokens per dimension
TOP_K = 4  # the guide's top-k token probabilities
GOOD = 3  # in the candidate-identity cases, success iff the first token is GOOD
Q_KEYS = dict(value="state_action_value", value_logits="state_action_value_logits")


# ---------------------------------------------------------------------------- helpers
class TableQ(nn.Module):
    """Q(h, a) = table[a[0]]: a hand-set guide whose every value is known."""

    def __init__(self, table):
        super().__init__()
        self.logits = nn.Parameter(torch.logit(torch.tensor(table, dtype=torch.float64)).float())

    def forward(self, action):
        return self.logits[action[..., 0]].unsqueeze(-1)


def table_guide(table, action_key="action_tokens"):
    return TensorDictSequential(
        TensorDictModule(TableQ(table), [action_key], ["state_action_value_logits"]),
        ValueHead(in_key="state_action_value_logits", out_key="state_action_value"),
    )


def episode(actions, history=None):
    t = len(actions)
    return TensorDict(
        {
            "action_tokens": torch.tensor(actions, dtype=torch.int64).reshape(t, 1),
            "token_probs": torch.rand(t, D, TOP_K) if history is None else history,
            "task_id": torch.zeros(t, dtype=torch.int64),
        },
        [t],
    )


class UniformPolicy(VLAWrapperBase):
    """A token VLA on ``"observation"`` with learnable logits (zero: uniform candidates)."""

    def __init__(self):
        super().__init__(
            input_mode="preprocessed", observation_key="observation", action_dim=D, chunk_size=1,
            action_head="tokens", vocab_size=K, output_mode="both", return_logits=True,
            action_tokenizer=UniformActionTokenizer(K, low=-1.0, high=1.0),
        )
        self.head = nn.Linear(2, D * K)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def _predict(self, td):
        return self.head(td["observation"])


GOOD_ACTION = float(UniformActionTokenizer(K, low=-1.0, high=1.0).decode(torch.tensor([GOOD]))[0])


class GoalTokenEnv(EnvBase):
    """One step decides the episode: success iff the first action component is GOOD's bin.

    Counts its simulator steps (``steps``), whoever makes them.
    """

    def __init__(self, max_steps: int = 6):
        super().__init__(batch_size=torch.Size([]))
        self.max_steps = max_steps
        self.observation_spec = Composite(observation=Unbounded(shape=(2,)))
        self.action_spec = Bounded(-1.0, 1.0, shape=(D,))
        self.reward_spec = Unbounded(shape=(1,))
        self.t = 0
        self.steps = 0

    def _reset(self, tensordict=None):
        self.t = 0
        return TensorDict({"observation": torch.zeros(2), "done": torch.zeros(1, dtype=torch.bool),
                           "terminated": torch.zeros(1, dtype=torch.bool)}, [])

    def _succeeds(self, action):
        return bool(torch.isclose(action[0], torch.tensor(GOOD_ACTION)))

    def _step(self, tensordict):
        self.steps += 1
        self.t += 1
        action = tensordict["action"]
        return TensorDict({"observation": action.clone(), "reward": torch.zeros(1),
                           "done": torch.tensor([self.t >= self.max_steps]),
                           "terminated": torch.tensor([False])}, [])

    def _set_seed(self, seed):
        return seed

    def lookahead(self, td, actions):
        """The oracle's exact one-step lookahead: each candidate's outcome, the env untouched."""
        self.steps += len(actions)
        success = torch.stack([torch.tensor([self._succeeds(a)]) for a in actions])
        return TensorDict({"observation": actions.clone(), "success": success,
                           "done": torch.ones(len(actions), 1, dtype=torch.bool)}, [len(actions)])


class CountingLookahead:
    def __init__(self):
        self.calls = 0

    def __call__(self, td, actions):
        self.calls += 1
        raise AssertionError("the simulator-free search called its lookahead")


def constant_predictor(value=0.5):
    return TensorDictModule(lambda obs: torch.full((*obs.shape[:-1], 1), value), ["observation"], ["state_value"])


def recurrent_guide(seed=0, **kwargs):
    torch.manual_seed(seed)
    return RecurrentQGuide(history_shape=(D, TOP_K), action_shape=(1, D), num_tokens=K, hidden_size=8, **kwargs)


def make_env(guide=None, max_steps=6):
    transforms = [InitTracker(), StepCounter()]
    if guide is not None:
        transforms.append(guide.make_tensordict_primer())
    return TransformedEnv(GoalTokenEnv(max_steps=max_steps), Compose(*transforms))


# ---------------------------------------------------------------------------- the TD target
TABLE = [0.2, 0.7, 0.4]  # Q(h, a) by the action's first token: max_a Q = 0.7 everywhere


def test_td_target_bootstraps_through_the_action_taken_next_and_ends_on_the_label():
    # a success of 4 steps, a failure of 3; the actions are the ones taken
    batch = to_padded_episodes(build_dataset([episode([1, 0, 2, 1]), episode([2, 2, 0])], labels=[1, 0]))
    loss = TDQCLoss(table_guide(TABLE), class_weights=None)
    loss.set_keys(**Q_KEYS)
    targets = loss.value_targets(batch).squeeze(-1)
    # by hand: y_t = Q(h_{t+1}, a_{t+1}) (reward 0 before the end), y_T = the label;
    # a Q-learning target would be max_a Q = 0.7 at every non-terminal step instead
    expected = torch.tensor([[0.2, 0.4, 0.7, 1.0], [0.4, 0.2, 0.0, 0.0]])  # the last 0.0 is padding
    torch.testing.assert_close(targets, expected)
    # and the loss itself: the mean squared error of Q(h_t, a_t) against them over the 7 real steps
    # values [0.7, 0.2, 0.4, 0.7] and [0.4, 0.4, 0.2]
    by_hand = (0.5**2 + 0.2**2 + 0.3**2 + 0.3**2 + 0.0**2 + 0.2**2 + 0.2**2) / 7
    out = loss(batch)
    assert float(out["loss_value"].detach()) == pytest.approx(by_hand, abs=1e-6)
    assert float(out["target_mean"]) == pytest.approx((0.2 + 0.4 + 0.7 + 1.0 + 0.4 + 0.2 + 0.0) / 7, abs=1e-6)


def test_td_lambda_target_of_a_q_guide_by_hand():
    # TD(lambda) mixes the SARSA bootstraps: y_t = r + (1 - l) Q(h_{t+1}, a_{t+1}) + l y_{t+1}
    batch = to_padded_episodes(build_dataset([episode([1, 0, 2, 1])], labels=[1]))
    loss = TDQCLoss(table_guide(TABLE), class_weights=None)
    loss.set_keys(**Q_KEYS)
    loss.make_value_estimator("tdlambda", lmbda=0.5)
    y3 = 1.0
    y2 = 0.5 * 0.7 + 0.5 * y3
    y1 = 0.5 * 0.4 + 0.5 * y2
    y0 = 0.5 * 0.2 + 0.5 * y1
    torch.testing.assert_close(loss.value_targets(batch).reshape(-1), torch.tensor([y0, y1, y2, y3]))


def test_recurrent_guide_targets_are_its_own_values_at_the_next_taken_action():
    guide = RecurrentQGuide(history_shape=(D, TOP_K), action_shape=(D,), num_tokens=K, hidden_size=8)
    guide.set_keys(action="action_tokens")
    eps = [TensorDict({"token_probs": torch.rand(t, D, TOP_K), "action_tokens": torch.randint(K, (t, D)),
                       "task_id": torch.zeros(t, dtype=torch.int64)}, [t]) for t in (4, 3)]
    batch = to_padded_episodes(build_dataset(eps, labels=[1, 0]))
    loss = TDQCLoss(guide, class_weights=None)
    loss.set_keys(**Q_KEYS)
    targets = loss.value_targets(batch).squeeze(-1)
    with torch.no_grad(), set_recurrent_mode(True):
        q = guide(batch.select(*guide.in_keys, strict=False)).get("state_action_value").squeeze(-1)
    torch.testing.assert_close(targets[0], torch.cat([q[0, 1:4], torch.tensor([1.0])]))
    torch.testing.assert_close(targets[1, :3], torch.cat([q[1, 1:3], torch.tensor([0.0])]))
    # another action at t + 1 changes the target at t (and only through Q(h_{t+1}, a_{t+1}))
    other = batch.clone()
    other["action_tokens"][0, 2] = (other["action_tokens"][0, 2] + 1) % K
    changed = loss.value_targets(other).squeeze(-1)
    assert not torch.equal(changed[0, 1], targets[0, 1])
    torch.testing.assert_close(changed[0, 2:], targets[0, 2:])


# ---------------------------------------------------------------------------- the search reaches the oracle
def oracle_and_q_choices(guide, seed, num=12, threshold=None, **kwargs):
    """The executed tokens of the exact-outcome lookahead search (the oracle) and of the Q-guide's."""
    env = GoalTokenEnv()
    # the first step of an episode, with the recurrent guide's state and is_init where it needs them
    td = make_env(guide if isinstance(guide, RecurrentQGuide) else None).reset()
    oracle = ValueGuidedPolicy(policy=UniformPolicy(), lookahead=env.lookahead, predictor=constant_predictor(),
                               num_candidates=num, top_k=TOP_K, generator=torch.Generator().manual_seed(seed))
    q_search = ValueGuidedPolicy(policy=UniformPolicy(), q_guide=guide, selection="q", num_candidates=num,
                                 top_k=TOP_K, threshold=threshold, generator=torch.Generator().manual_seed(seed),
                                 **kwargs)
    chosen = oracle(td.clone())["vla_action", "tokens"][0]
    out = q_search(td.clone())
    return chosen, out["vla_action", "tokens"][0], out


def candidates_of(seed, num=12):
    return candidate_tokens(torch.zeros(D, K), num, 1.5, generator=torch.Generator().manual_seed(seed))


def test_a_guide_that_knows_the_successful_candidate_picks_the_oracles_choice():
    table = [0.1] * K
    table[GOOD] = 0.9
    guide = table_guide(table, action_key="candidate")
    tried = 0
    for seed in range(6):
        cands = candidates_of(seed)
        succeeding = cands[:, 0] == GOOD
        if not succeeding.any() or bool(succeeding[0]):
            continue  # the case worth testing: a success exists and is not the first candidate
        tried += 1
        oracle, chosen, out = oracle_and_q_choices(guide, seed, q_action_key="candidate", q_candidates="tokens")
        assert int(oracle[0]) == GOOD
        assert torch.equal(chosen, oracle)  # both: the first candidate whose outcome is success
        assert torch.equal(chosen, cands[int(succeeding.nonzero()[0])])
        assert out["extra_sim_steps"].item() == 0 and out["searched"].item()
        assert float(out["state_action_value"]) == pytest.approx(0.9)
    assert tried >= 2


def test_a_guide_trained_where_the_candidate_decides_success_reaches_the_oracle():
    # Two-step episodes: the first action decides (success iff its first token is GOOD), the
    # second step's history shows the outcome, the actions are uniformly random (off-greedy).
    gen = torch.Generator().manual_seed(0)
    start = torch.softmax(torch.zeros(D, K), -1)[:, :TOP_K]  # the uniform policy's top-k probs
    eps, labels = [], []
    for _ in range(256):
        actions = torch.randint(K, (2, 1, D), generator=gen)
        label = float(actions[0, 0, 0] == GOOD)
        shown = start.clone()
        shown[0, 0] = 0.5 + label  # what the env showed after the decisive action
        eps.append(TensorDict({"token_probs": torch.stack([start, shown]), ("vla_action", "tokens"): actions,
                               "task_id": torch.zeros(2, dtype=torch.int64)}, [2]))
        labels.append(label)
    batch = to_padded_episodes(build_dataset(eps, labels=labels))
    guide = recurrent_guide(seed=0)
    loss = TDQCLoss(guide, class_weights=None, delay_value=False)
    loss.set_keys(**Q_KEYS)
    opt = torch.optim.Adam(guide.parameters(), lr=1e-2)
    for _ in range(300):
        opt.zero_grad()
        loss(batch)["loss_value"].backward()
        opt.step()
    guide.eval()
    probe = TensorDict({"token_probs": start.expand(K, D, TOP_K), "is_init": torch.ones(K, 1, dtype=torch.bool),
                        ("vla_action", "tokens"): torch.stack([torch.tensor([[k, 0]]) for k in range(K)])}, [K])
    with torch.no_grad():
        q = guide(probe)["state_action_value"].squeeze(-1)
    assert float(q[GOOD]) > 0.8 and float(q[torch.arange(K) != GOOD].max()) < 0.2, q
    reached = 0
    for seed in range(6):
        if not (candidates_of(seed)[:, 0] == GOOD).any():
            continue
        oracle, chosen, out = oracle_and_q_choices(guide, seed)
        assert int(chosen[0]) == int(oracle[0]) == GOOD  # a successful candidate, as the oracle's
        assert out["extra_sim_steps"].item() == 0
        reached += 1
    assert reached >= 2


# ---------------------------------------------------------------------------- no simulator
def test_simulator_free_search_makes_no_simulator_call_and_carries_the_guide_state():
    guide = recurrent_guide(seed=1)
    env = make_env(guide)
    spy = CountingLookahead()
    search = ValueGuidedPolicy(policy=UniformPolicy(), lookahead=spy, q_guide=guide, selection="q",
                               num_candidates=8, top_k=TOP_K, generator=torch.Generator().manual_seed(0))
    rollout = env.rollout(6, search, break_when_any_done=False)
    assert spy.calls == 0
    assert env.base_env.steps == 6  # the executed steps only
    assert rollout["searched"].all() and (rollout["extra_sim_steps"] == 0).all()
    # the guide's value at each step is Q(h_t, executed a_t): recompute it over the trajectory
    traj = rollout.select("token_probs", "is_init", ("vla_action", "tokens")).unsqueeze(0)
    with torch.no_grad(), set_recurrent_mode(True):
        again = guide(traj)["state_action_value"][0]
    torch.testing.assert_close(rollout["state_action_value"], again)
    # the executed candidate is the best-scored one: no other candidate beats it at the first step
    first = rollout[0]
    cands = candidate_tokens(torch.zeros(D, K), 8, 1.5, generator=torch.Generator().manual_seed(0))
    probe = first.select("token_probs", "is_init", *guide.recurrent_state_keys).expand(8).clone()
    probe.set(("vla_action", "tokens"), cands.unsqueeze(1))
    with torch.no_grad():
        scores = guide(probe)["state_action_value"].squeeze(-1)
    assert torch.equal(first["vla_action", "tokens"][0], cands[int(scores.argmax())])


def test_simulator_free_search_needs_no_lookahead_at_all():
    guide = recurrent_guide()
    env = make_env(guide)
    search = ValueGuidedPolicy(policy=UniformPolicy(), q_guide=guide, selection="q", num_candidates=4, top_k=TOP_K)
    rollout = env.rollout(3, search)
    assert env.base_env.steps == 3 and (rollout["extra_sim_steps"] == 0).all()


@pytest.mark.parametrize("with_predictor", [False, True])
def test_threshold_searches_only_where_the_failure_is_high(with_predictor):
    table = [0.1] * K
    table[GOOD] = 0.9
    guide = table_guide(table, action_key="candidate")
    common = dict(policy=UniformPolicy(), q_guide=guide, selection="q", q_action_key="candidate",
                  q_candidates="tokens", num_candidates=12, top_k=TOP_K)
    td = TensorDict({"observation": torch.zeros(2)}, [])
    greedy = UniformPolicy()
    # the uniform policy's greedy tokens are 0: Q = 0.1, a predicted failure of 0.9
    for threshold, searched in ((0.95, False), (0.5, True)):
        predictor = dict(predictor=constant_predictor(0.1)) if with_predictor else {}
        search = ValueGuidedPolicy(threshold=threshold, generator=torch.Generator().manual_seed(1), **common,
                                   **predictor)
        out = search(td.clone())
        assert out["searched"].item() is searched and out["extra_sim_steps"].item() == 0
        if not searched:
            greedy_tokens = greedy(td.clone())["vla_action", "tokens"]
            assert torch.equal(out["vla_action", "tokens"], greedy_tokens)
            assert float(out["state_action_value"]) == pytest.approx(0.1)  # Q of the executed greedy action
    # a confident state predictor skips the search even where the Q-guide would not
    confident = ValueGuidedPolicy(threshold=0.5, predictor=constant_predictor(0.99), **common)
    assert not confident(td.clone())["searched"].item()


# ---------------------------------------------------------------------------- bad inputs
def guide_step(num=3, **entries):
    guide = recurrent_guide()
    td = TensorDict({"token_probs": torch.rand(num, D, TOP_K), "is_init": torch.ones(num, 1, dtype=torch.bool),
                     ("vla_action", "tokens"): torch.randint(K, (num, 1, D))}, [num])
    for key, value in entries.items():
        if value is None:
            del td[key]
        else:
            td.set(key if key != "tokens" else ("vla_action", "tokens"), value)
    return guide, td


@pytest.mark.parametrize(
    "entries, error, match",
    [
        (dict(tokens=torch.rand(3, 1, D)), TypeError, r"\('vla_action', 'tokens'\) has dtype torch.float32 \(shape \(3, 1, 2\)\)"),
        (dict(tokens=torch.zeros(3, 1, D, dtype=torch.bool)), TypeError, r"dtype torch.bool"),
        (dict(tokens=torch.randint(K, (3, D))), ValueError, r"\('vla_action', 'tokens'\) has shape \(3, 2\); expected \[\*batch, 1, 2\] = \[3, 1, 2\]"),
        (dict(tokens=torch.full((3, 1, D), K)), ValueError, r"token ids in \[9, 9\]; expected \[0, 9\)"),
        (dict(token_probs=torch.rand(3, D, TOP_K + 1)), ValueError, r"'token_probs' has shape \(3, 2, 5\); expected \[\*batch, 2, 4\]"),
        (dict(token_probs=None), ValueError, r"history key 'token_probs' not found"),
    ],
)
def test_guide_refuses_bad_inputs_naming_key_and_shape(entries, error, match):
    guide, td = guide_step(**entries)
    with pytest.raises(error, match=match):
        guide(td)


def test_guide_refuses_a_missing_action_key():
    guide, td = guide_step()
    del td["vla_action", "tokens"]
    with pytest.raises(ValueError, match=r"action key \('vla_action', 'tokens'\) not found.*\[3, 1, 2\]"):
        guide(td)


def test_continuous_guide_refuses_token_ids():
    guide = RecurrentQGuide(history_shape=(3,), action_shape=(D,), hidden_size=8).set_keys(history="features",
                                                                                             action="action")
    td = TensorDict({"features": torch.rand(2, 3), "is_init": torch.ones(2, 1, dtype=torch.bool),
                     "action": torch.randint(K, (2, D))}, [2])
    with pytest.raises(TypeError, match=r"'action' has dtype torch.int64 \(shape \(2, 2\)\).*continuous"):
        guide(td)
    td["action"] = torch.rand(2, D)
    assert guide(td)["state_action_value"].shape == (2, 1)


def test_loss_refuses_a_batch_without_the_action():
    batch = to_padded_episodes(build_dataset([episode([1, 0, 2])], labels=[1])).exclude("action_tokens")
    loss = TDQCLoss(table_guide(TABLE), class_weights=None)
    loss.set_keys(**Q_KEYS)
    with pytest.raises(ValueError, match="'action_tokens'.*not found"):
        loss(batch)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        (dict(q_guide=None), ValueError, "pass q_guide"),
        (dict(selection="value", predictor=constant_predictor(), lookahead=GoalTokenEnv().lookahead), ValueError,
         "selection=.q. only"),
        (dict(q_value_key="q"), ValueError, "must write 'q'"),
        (dict(q_candidates="logits"), ValueError, "q_candidates"),
        (dict(q_action_key="observation"), ValueError, "does not read"),
        (dict(q_guide=table_guide(TABLE)), ValueError, "no tensor_keys.action"),
        (dict(q_guide=table_guide(TABLE), q_action_key="action_tokens"), ValueError, "no num_tokens"),
        (dict(selection="value", lookahead=None, q_guide=None, predictor=constant_predictor()), TypeError,
         "lookahead must be callable"),
    ],
)
def test_search_refuses_a_bad_q_configuration(kwargs, error, match):
    defaults = dict(policy=UniformPolicy(), q_guide=recurrent_guide(), selection="q", top_k=TOP_K)
    defaults.update(kwargs)
    with pytest.raises(error, match=match):
        ValueGuidedPolicy(**defaults)


def test_search_refuses_a_guide_of_another_action_layout():
    wrong = RecurrentQGuide(history_shape=(D, TOP_K), action_shape=(1, D + 1), num_tokens=K, hidden_size=8)
    with pytest.raises(ValueError, match=r"action_shape \(1, 3\) holds 3 entries; the policy's candidates have 2"):
        ValueGuidedPolicy(policy=UniformPolicy(), q_guide=wrong, selection="q", top_k=TOP_K)
    vocab = RecurrentQGuide(history_shape=(D, TOP_K), action_shape=(1, D), num_tokens=K + 1, hidden_size=8)
    with pytest.raises(ValueError, match="num_tokens=10 differs from the policy's vocab_size=9"):
        ValueGuidedPolicy(policy=UniformPolicy(), q_guide=vocab, selection="q", top_k=TOP_K)
    predictor_state = RecurrentQGuide(history_shape=(D, TOP_K), action_shape=(1, D), num_tokens=K, hidden_size=8,
                                      recurrent_state_key="recurrent_state")
    from torchrl_tdqc.modules import RecurrentSuccessPredictor

    predictor = RecurrentSuccessPredictor("token_probs", (D, TOP_K), hidden_size=8)
    with pytest.raises(ValueError, match="both carry recurrent state"):
        ValueGuidedPolicy(policy=UniformPolicy(), q_guide=predictor_state, predictor=predictor, selection="q",
                          top_k=TOP_K)


def test_search_refuses_a_step_without_the_guides_state():
    guide = recurrent_guide()
    search = ValueGuidedPolicy(policy=UniformPolicy(), q_guide=guide, selection="q", num_candidates=3, top_k=TOP_K)
    td = TensorDict({"observation": torch.zeros(2), "is_init": torch.ones(1, dtype=torch.bool)}, [])
    with pytest.raises(ValueError, match=r"q_guide input keys \['q_recurrent_state'\] missing.*make_tensordict_primer"):
        search(td)


def test_loss_without_the_guides_value_keys_says_to_set_them():
    batch = to_padded_episodes(build_dataset([episode([1, 0, 2])], labels=[1]))
    loss = TDQCLoss(table_guide(TABLE), class_weights=None)  # keys not set: it looks for "state_value"
    with pytest.raises(ValueError, match=r"wrote no 'state_value'.*'state_action_value'.*set_keys\(value="):
        loss(batch)


def test_white_box_guide_reads_the_policys_features():
    # the benchmark's token policy writes its hidden features; a Q-guide on them is set_keys(history=...)
    from envs.policy import TokenPolicy

    torch.manual_seed(0)
    policy = TokenPolicy(num_tasks=3)
    guide = RecurrentQGuide(history_shape=(64,), action_shape=(1, policy.action_dim), num_tokens=policy.vocab_size,
                            hidden_size=8).set_keys(history="features")
    search = ValueGuidedPolicy(policy=policy, q_guide=guide, selection="q", num_candidates=6, top_k=10,
                               generator=torch.Generator().manual_seed(3))
    td = TensorDict({"observation": torch.randn(39), "task_onehot": torch.eye(3)[1],
                     "is_init": torch.ones(1, dtype=torch.bool), "q_recurrent_state": torch.zeros(1, 8)}, [])
    out = search(td.clone())
    assert out["searched"].item() and out["extra_sim_steps"].item() == 0
    # recompute: the candidates the search drew, scored by the guide on the step's features
    logits = policy(td.clone())["vla_action", "logits"][0]
    cands = candidate_tokens(logits, 6, 1.5, generator=torch.Generator().manual_seed(3))
    probe = out.select("features", "is_init", "q_recurrent_state").expand(6).clone()
    probe.set(("vla_action", "tokens"), cands.unsqueeze(1))
    with torch.no_grad():
        scores = guide(probe)["state_action_value"].squeeze(-1)
    assert torch.equal(out["vla_action", "tokens"][0], cands[int(scores.argmax())])
    assert float(out["state_action_value"]) == pytest.approx(float(scores.max()))
