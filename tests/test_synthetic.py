"""The synthetic task's exact values, and TDQC reaching the Bayes-optimal Brier on it."""
from __future__ import annotations

import itertools
import math

import pytest
import torch
from torchrl.objectives.utils import ValueEstimators

from torchrl_tdqc.data import episode_index, to_padded_episodes, validate_trajectories
from torchrl_tdqc.data.synthetic import HiddenProgressTask, two_step_example
from torchrl_tdqc.metrics import sequential_brier
from torchrl_tdqc.modules import STATIC_SCORES, RecurrentSuccessPredictor, StaticSuccessScorer
from torchrl_tdqc.objectives import TDQCLoss
from torchrl_tdqc.training import fit_predictor, predict_padded, quantile_brier, stepwise_brier

torch.set_num_threads(1)


def test_dataset_follows_the_contract_and_is_deterministic():
    task = HiddenProgressTask()
    td = task.sample(200, seed=3)
    index = validate_trajectories(td, required_keys=["token_probs", "token_entropy", "chosen_token_probs", "features"])
    assert len(index) == 200 and len(torch.unique(index.task_id)) == task.num_tasks
    assert 0.3 < index.success.mean() < 0.9 and index.length.min() < index.length.max()
    assert (td["token_probs"][..., :-1] >= td["token_probs"][..., 1:]).all()
    assert td["token_probs"].shape[1:] == (3, 5) and td["features"].shape[1:] == (8,)
    assert (td["chosen_token_probs"] <= td["token_probs"][..., 0] + 1e-6).all()
    torch.testing.assert_close(task.sample(200, seed=3)["features"], td["features"])
    assert not torch.equal(task.sample(200, seed=4)["features"][:50], td["features"][:50])
    torch.testing.assert_close(task.success_probability(td), td["true_value"])


def _brute_force_value(task, obs, k):
    """P(success | o_0..o_t) by enumerating every hidden path (independent of the forward filter)."""
    table, q, r = task._table, task._table["hazard"][k].double(), task._table["give_up"][k].double()
    init, trans = table["init"][k].double(), table["transition"][k].double()
    lik = torch.exp(task._log_likelihood(obs))  # [t + 1, S]
    t_last = obs.shape[0] - 1
    num = den = 0.0
    for path in itertools.product(range(3), repeat=obs.shape[0]):
        weight = init[path[0]] * lik[0, path[0]]
        for t in range(1, len(path)):
            s, s_next = path[t - 1], path[t]
            weight = weight * (1 - q[s]) * (1 - r[s]) * trans[s, s_next] * lik[t, s_next]
        num += float(weight * task._state_value[k, t_last, path[-1]])
        den += float(weight)
    return num / den


def test_true_value_equals_brute_force_enumeration_of_hidden_paths():
    task = HiddenProgressTask()
    padded = to_padded_episodes(task.sample(30, seed=5))
    checked = 0
    for i in range(30):
        length = int(padded["mask"][i].sum())
        k = int(padded["task_id"][i, 0])
        for t in range(min(length, 5)):
            expected = _brute_force_value(task, padded["observation"][i, : t + 1], k)
            assert padded["true_value"][i, t, 0].item() == pytest.approx(expected, abs=1e-5)
            checked += 1
    assert checked > 60


def test_true_value_is_calibrated_against_sampled_outcomes():
    td = HiddenProgressTask().sample(4000, seed=7)
    first = td["is_init"].squeeze(-1)
    value, label = td["true_value"][first].squeeze(-1).double(), td["success"][first].squeeze(-1).double()
    for lo, hi in ((0.0, 0.5), (0.5, 0.75), (0.75, 1.01)):
        sel = (value >= lo) & (value < hi)
        sigma = math.sqrt(float((value[sel] * (1 - value[sel])).mean()) / int(sel.sum()))
        assert abs(float(label[sel].mean() - value[sel].mean())) < 4 * sigma


# ---------------------------------------------------------------------------------------------
# Learning: each target reaches the Bayes-optimal Brier on held-out episodes
# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def splits():
    task = HiddenProgressTask()
    return {
        name: to_padded_episodes(task.sample(n, seed=seed, first_episode_id=10_000 * seed))
        for name, n, seed in (("train", 1500, 0), ("val", 300, 1), ("test", 1000, 2))
    }


TARGETS = {
    "td0": dict(estimator=ValueEstimators.TD0, kwargs={}, loss_function="l2", num_bins=None, patience=5),
    "td_lambda": dict(estimator=ValueEstimators.TDLambda, kwargs={"lmbda": 0.8}, loss_function="l2", num_bins=None,
                      patience=5),
    "mc_bce": dict(estimator=ValueEstimators.TD1, kwargs={}, loss_function="bce", num_bins=None, patience=5),
    # cross-entropy on 21 bins sits near 0.5 for a few epochs before the value spreads out
    "categorical": dict(estimator=ValueEstimators.TD0, kwargs={}, loss_function="l2", num_bins=21, patience=10),
}


@pytest.mark.parametrize("name", list(TARGETS))
def test_trained_predictor_reaches_bayes_optimal_brier(splits, name):
    spec = TARGETS[name]
    torch.manual_seed(0)
    net = RecurrentSuccessPredictor("features", (8,), hidden_size=32, num_bins=spec["num_bins"])
    loss = TDQCLoss(net, loss_function=spec["loss_function"], class_weights=None)
    loss.make_value_estimator(spec["estimator"], **spec["kwargs"])
    fit_predictor(net, loss, splits["train"], splits["val"], epochs=25, lr=3e-3, batch_size=32,
                  patience=spec["patience"], seed=0)
    test = splits["test"]
    optimal = test["true_value"].squeeze(-1)
    predicted = predict_padded(net, test)
    quantile_gap = quantile_brier(predicted, test) - quantile_brier(optimal, test)
    step_gap = stepwise_brier(predicted, test) - stepwise_brier(optimal, test)
    print(f"{name}: quantile-averaged Brier gap {quantile_gap:+.4f}, per-step gap {step_gap:+.4f} (seed 0)")
    assert abs(quantile_gap) <= 0.01
    # per step the exact value is the minimiser: the gap is >= 0 up to sampling noise
    assert -0.003 <= step_gap <= 0.01


# ---------------------------------------------------------------------------------------------
# The paper's two-step example
# ---------------------------------------------------------------------------------------------
def _train_two_step(train, seed=0):
    torch.manual_seed(seed)
    net = RecurrentSuccessPredictor("features", (4,), hidden_size=16)
    loss = TDQCLoss(net, class_weights=None)
    fit_predictor(net, loss, train, train, epochs=40, lr=1e-2, batch_size=64, patience=None, seed=seed)
    return net


def _brier_at_steps(score, padded):
    label = padded["success"][:, 0, 0].numpy()
    result = sequential_brier(score.numpy(), padded["mask"].numpy(), label, quantiles=(0.0, 0.5))
    return result.pooled[0.0], result.pooled[0.5]


@pytest.mark.filterwarnings("ignore")  # sklearn/scipy warn that a constant score has no rank correlation
def test_two_step_static_scores_are_uninformative_while_tdqc_is_near_zero():
    train = to_padded_episodes(two_step_example(256, seed=0, first_action_prob=0.5))
    test = to_padded_episodes(two_step_example(256, seed=1, first_action_prob=0.5))
    index = episode_index(two_step_example(256, seed=1, first_action_prob=0.5))
    base = float(index.success.mean() * (1 - index.success.mean()))
    assert (test["chosen_token_probs"] == 0.5).all()  # the policy's confidence never moves
    for kind in STATIC_SCORES:
        scorer = StaticSuccessScorer(kind=kind).fit(train)
        brier = _brier_at_steps(scorer(test.clone())["state_value"].squeeze(-1), test)
        assert min(brier) >= base - 0.02, (kind, brier)  # no better than the base rate
    tdqc = _brier_at_steps(predict_padded(_train_two_step(train), test), test)
    assert max(tdqc) < 0.02, tdqc


def test_two_step_paper_policy_confidence_is_miscalibrated():
    """Paper's exact setting: every episode succeeds, the policy is 50/50 at s_1."""
    train = to_padded_episodes(two_step_example(64, seed=0))
    assert (train["success"] == 1).all()
    confidence = train["chosen_token_probs"].squeeze(-1)
    at_0, at_1 = _brier_at_steps(confidence, train)
    assert at_0 == pytest.approx(0.0) and at_1 == pytest.approx(0.25)
    tdqc = _brier_at_steps(predict_padded(_train_two_step(train), train), train)
    assert max(tdqc) < 0.01, tdqc
