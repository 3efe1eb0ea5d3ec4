"""The action-ranking diagnostic (torchrl_tdqc.search_diagnostics) against independent references."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from sklearn.metrics import roc_auc_score
from tensordict import TensorDict

from torchrl_tdqc.modules import MLPSuccessPredictor, RecurrentSuccessPredictor
from torchrl_tdqc.search_diagnostics import (
    continuation_values,
    deviation_success,
    ranking_auc,
    search_headroom,
    top_choice_success,
)


def _random_table(rng, states=12, candidates=6):
    rows = []
    for s in range(states):
        greedy = int(rng.random() < 0.4)
        for c in range(candidates + 1):
            outcome = greedy if c == 0 else int(rng.random() < 0.3)
            rows.append(dict(state=s, episode=s // 4, step=10 * (s % 4), is_greedy=c == 0, outcome=outcome,
                             score=float(np.round(rng.random(), 1))))  # rounding makes ties
    return {k: np.array([r[k] for r in rows]) for k in rows[0]}


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ranking_auc_is_sklearn_auc_per_state_weighted_by_pairs(seed):
    table = _random_table(np.random.default_rng(seed))
    result = ranking_auc(table["score"], table["outcome"], table["state"])
    aucs, weights = [], []
    for s in np.unique(table["state"]):
        mine = table["state"] == s
        y = table["outcome"][mine]
        if 0 < y.sum() < len(y):
            aucs.append(roc_auc_score(y, table["score"][mine]))
            weights.append(y.sum() * (len(y) - y.sum()))
    assert result.states == len(aucs) and result.pairs == sum(weights)
    assert result.auc == pytest.approx(np.average(aucs, weights=weights))


def test_ranking_auc_ignores_pairs_across_states():
    # A guide that only knows which state is easier: pooled ROC-AUC 1.0, within-state AUC chance.
    score = [0.9, 0.9, 0.1, 0.1]
    outcome = [1, 1, 0, 0]
    assert roc_auc_score(outcome, score) == 1.0
    result = ranking_auc(score, outcome, [0, 0, 1, 1])
    assert result.pairs == 0 and np.isnan(result.auc)
    assert ranking_auc([0.5, 0.5, 0.1, 0.9], [1, 0, 1, 0], [0, 0, 1, 1]).auc == pytest.approx(0.25)


def test_headroom_counts_by_hand():
    # state 0: greedy fails, 1 of 2 candidates succeeds (rescuable); state 1: greedy fails, none does;
    # state 2: greedy succeeds, one candidate fails (at risk); state 3: greedy succeeds, all do.
    outcome = [0, 1, 0, 0, 0, 0, 1, 0, 1, 1, 1, 1]
    state = np.repeat([0, 1, 2, 3], 3)
    is_greedy = np.tile([True, False, False], 4)
    h = search_headroom(outcome, state, is_greedy)
    assert (h.states, h.greedy_fails, h.rescuable, h.at_risk) == (4, 2, 1, 1)
    assert h.rescuable_share == 0.25 and h.at_risk_share == 0.25 and h.good_candidate_share == 0.25


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_guide_that_knows_the_exact_outcome_reaches_the_oracle(seed):
    rng = np.random.default_rng(seed)
    table = _random_table(rng, states=16)
    # One greedy outcome per episode, as a deterministic greedy episode has.
    per_episode = rng.random(4) < 0.4
    greedy_rows = table["is_greedy"]
    table["outcome"][greedy_rows] = per_episode[table["episode"][greedy_rows]].astype(int)
    args = (table["outcome"], table["state"], table["is_greedy"], table["episode"], table["step"])
    oracle = deviation_success(*args)
    knowing = deviation_success(*args, score=table["outcome"].astype(float))
    assert knowing.success == oracle.success and knowing.deviated == oracle.deviated
    # The oracle by hand: an episode succeeds if greedy does or some probed candidate does.
    expected = [
        float(per_episode[e] or table["outcome"][(table["episode"] == e) & ~table["is_greedy"]].any())
        for e in range(4)
    ]
    assert oracle.success == pytest.approx(np.mean(expected)) and oracle.greedy == pytest.approx(per_episode.mean())
    # A guide that ranks backwards can only lose against the oracle.
    assert deviation_success(*args, score=1.0 - table["outcome"]).success <= oracle.success


def test_deviation_uses_the_first_state_in_step_order():
    # Episode 0's states listed late-first: the guide deviates at step 0 (outcome 0), not at step 10.
    outcome = [0, 1, 0, 0]
    state = [5, 5, 3, 3]
    step = [10, 10, 0, 0]
    is_greedy = [True, False, True, False]
    result = deviation_success(outcome, state, is_greedy, [0, 0, 0, 0], step, score=[0.1, 0.9, 0.1, 0.9])
    assert result.success == 0.0 and result.deviated == 1.0
    assert deviation_success(outcome, state, is_greedy, [0] * 4, step, score=[0.1, 0.9, 0.1, 0.9], margin=0.9).deviated == 0.0


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: ranking_auc([0.1, 0.2], [1, 0.5], [0, 0]), "0/1"),
        (lambda: ranking_auc([0.1, 0.2], [1, 0], [0]), "expected 2"),
        (lambda: ranking_auc([[0.1]], [1], [0]), "one-dimensional"),
        (lambda: ranking_auc([np.nan, 0.2], [1, 0], [0, 0]), "NaN"),
        (lambda: search_headroom([1, 0], [0, 0], [True, True]), "exactly one greedy"),
        (lambda: deviation_success([1, 0, 0, 0], [0, 0, 1, 1], [True, False] * 2, [0] * 4, [0, 0, 1, 1]), "differ"),
    ],
)
def test_bad_tables_are_rejected(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_continuation_values_equal_step_by_step_recurrence():
    torch.manual_seed(0)
    net = RecurrentSuccessPredictor("token_probs", (2, 3), hidden_size=5).eval()
    history = TensorDict({"token_probs": torch.rand(6, 2, 3)}, [6])
    candidates = TensorDict({"token_probs": torch.rand(4, 2, 2, 3)}, [4, 2])
    values = continuation_values(net, history, candidates)
    # Independent: carry the GRU state one step at a time, as an env rollout does.
    for c in range(4):
        steps = torch.cat([history["token_probs"], candidates["token_probs"][c]], 0)
        state = torch.zeros(1, 5)
        for t, tp in enumerate(steps):
            td = TensorDict({"token_probs": tp, "is_init": torch.tensor([t == 0]), "recurrent_state": state}, [])
            out = net(td)
            state = out["next", "recurrent_state"]
        assert values[c].item() == pytest.approx(out["state_value"].item(), abs=1e-6)
    mlp = MLPSuccessPredictor("token_probs", (2, 3), hidden_size=4).eval()
    last = mlp(candidates[:, -1].clone())["state_value"].reshape(4)
    assert torch.allclose(continuation_values(mlp, history, candidates), last)
    with pytest.raises(ValueError, match=r"\[C, H\]"):
        continuation_values(net, history, candidates[:, 0])


@pytest.mark.parametrize("seed", [0, 1])
def test_top_choice_success_by_hand(seed):
    table = _random_table(np.random.default_rng(seed))
    top, chance, states = top_choice_success(table["score"], table["outcome"], table["state"])
    expected_top, expected_chance = [], []
    for s in np.unique(table["state"]):
        mine = np.flatnonzero(table["state"] == s)
        best = max(mine, key=lambda r: (table["score"][r], -r))  # highest score, first row on ties
        expected_top.append(table["outcome"][best])
        expected_chance.append(table["outcome"][mine].mean())
    assert states == len(expected_top)
    assert top == pytest.approx(np.mean(expected_top)) and chance == pytest.approx(np.mean(expected_chance))
    # A guide scoring the exact outcome always picks a success where one exists.
    exact = top_choice_success(table["outcome"], table["outcome"], table["state"])[0]
    assert exact == pytest.approx(np.mean([table["outcome"][table["state"] == s].max() for s in np.unique(table["state"])]))


def test_action_values_equal_the_q_guide_carried_step_by_step():
    import torch
    from tensordict import TensorDict

    from torchrl_tdqc.modules import RecurrentQGuide
    from torchrl_tdqc.search_diagnostics import action_values

    torch.manual_seed(0)
    q = RecurrentQGuide(history_shape=(2, 3), action_shape=(1, 2), num_tokens=5, hidden_size=6).eval()
    history = TensorDict({"token_probs": torch.rand(4, 2, 3)}, [4])
    candidates = torch.randint(5, (3, 2))
    values = action_values(q, history, candidates)
    # step by step, the state carried as a rollout carries it, the candidate at the last step
    state = torch.zeros(1, 6)
    for t in range(4):
        step = TensorDict({"token_probs": history["token_probs"][t].expand(3, 2, 3),
                           "is_init": torch.full((3, 1), t == 0), "q_recurrent_state": state.expand(3, 1, 6).clone(),
                           ("vla_action", "tokens"): candidates.reshape(3, 1, 2)}, [3])
        out = q(step)
        state = out["next", "q_recurrent_state"][0]
    torch.testing.assert_close(values, out["state_action_value"].reshape(3))
