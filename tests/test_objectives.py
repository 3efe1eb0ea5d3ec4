"""TDQCLoss and SafeCumulativeLoss: targets against formulas, masking, keys, estimators, updaters."""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F
from scipy.stats import norm
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import HardUpdate, SoftUpdate
from torchrl.objectives.utils import ValueEstimators

from torchrl_tdqc.data import build_dataset, episode_replay_buffer, to_padded_episodes
from torchrl_tdqc.modules import MLPSuccessPredictor, RecurrentSuccessPredictor, ValueHead, start_head_at
from torchrl_tdqc.objectives import (
    SafeCumulativeLoss,
    TDQCLoss,
    cumulative_failure_score,
    hl_gauss_projection,
    rollout_class_weights,
)

torch.set_num_threads(1)

LENGTHS = (4, 2, 3)
LABELS = (1.0, 0.0, 1.0)
VALUES = (
    [0.6, 0.7, 0.8, 0.9],
    [0.4, 0.3],
    [0.5, 0.55, 0.65],
)


def identity_value_net(num_bins: int | None = None) -> TensorDictSequential:
    """``state_value`` = the ``"x"`` entry (a probability), through a Linear(1, 1) = identity on logits."""
    linear = nn.Linear(1, 1)
    with torch.no_grad():
        linear.weight.fill_(1.0)
        linear.bias.zero_()
    return TensorDictSequential(
        TensorDictModule(linear, in_keys=["logit_x"], out_keys=["state_value_logits"]),
        ValueHead(num_bins=num_bins),
    )


def three_episodes() -> TensorDict:
    """Three episodes of lengths 4, 2, 3, padded to [3, 4], with known per-step values."""
    eps = []
    for values in VALUES:
        v = torch.tensor(values).unsqueeze(-1)
        eps.append(TensorDict({"logit_x": torch.logit(v), "task_id": torch.zeros(len(values), dtype=torch.long)},
                              [len(values)]))
    return to_padded_episodes(build_dataset(eps, labels=list(LABELS)))


def td_lambda_reference(values, label, lmbda):
    """G_t = r_t + (1 - lmbda) v_{t+1} + lmbda G_{t+1}, G_{T-1} = label (gamma = 1)."""
    out = [0.0] * len(values)
    out[-1] = label
    for t in range(len(values) - 2, -1, -1):
        out[t] = (1 - lmbda) * values[t + 1] + lmbda * out[t + 1]
    return out


def padded_targets(per_episode):
    out = torch.zeros(3, 4)
    for i, row in enumerate(per_episode):
        out[i, : len(row)] = torch.tensor(row)
    return out


@pytest.mark.parametrize(
    "estimator, kwargs, reference",
    [
        (ValueEstimators.TD0, {}, lambda v, y: v[1:] + [y]),
        (ValueEstimators.TD1, {}, lambda v, y: [y] * len(v)),
        (ValueEstimators.TDLambda, {"lmbda": 0.8}, lambda v, y: td_lambda_reference(v, y, 0.8)),
        (ValueEstimators.TDLambda, {"lmbda": 0.5}, lambda v, y: td_lambda_reference(v, y, 0.5)),
        (ValueEstimators.TDLambda, {"lmbda": 0.0}, lambda v, y: v[1:] + [y]),
    ],
)
def test_targets_match_formulas_on_three_padded_episodes(estimator, kwargs, reference):
    loss = TDQCLoss(identity_value_net(), class_weights=None)
    loss.make_value_estimator(estimator, **kwargs)
    batch = three_episodes()
    target = loss.value_targets(batch).squeeze(-1)
    expected = padded_targets([reference(v, y) for v, y in zip(VALUES, LABELS)])
    torch.testing.assert_close(target, expected, atol=1e-5, rtol=0)
    # the label sits on each episode's last real step: never on padding, never shifted
    assert torch.all(target[~batch["mask"]] == 0)


def test_padding_contributes_nothing_even_when_it_holds_garbage():
    batch = three_episodes()
    loss = TDQCLoss(identity_value_net(), class_weights=None)
    clean = loss(batch)["loss_value"]
    expected_rows = [
        [(v - t) ** 2 for v, t in zip(vals, vals[1:] + [y])] for vals, y in zip(VALUES, LABELS)
    ]
    flat = [x for row in expected_rows for x in row]
    assert clean.item() == pytest.approx(sum(flat) / len(flat), abs=1e-6)

    dirty = batch.clone()
    pad = ~dirty["mask"]
    dirty["logit_x"][pad] = float("nan")
    dirty["next", "reward"][pad] = 7.0
    dirty["next", "done"][pad] = False
    dirty["success"][pad] = 0.0
    out = loss(dirty)
    assert out["loss_value"].item() == pytest.approx(clean.item(), abs=1e-6)
    out["loss_value"].backward()
    grads = [p.grad for p in loss.value_network_params.values(True, True) if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)


def test_no_target_crosses_an_episode_in_a_row_holding_two_episodes():
    """Collector-style row: episode A (label 1) then episode B (label 0), then padding."""
    padded = three_episodes()
    row = torch.cat([padded[0], padded[1][:2]], 0)[None]  # [1, 6]
    loss = TDQCLoss(identity_value_net(), class_weights=None)
    target = loss.value_targets(row).squeeze()
    torch.testing.assert_close(target, torch.tensor([0.7, 0.8, 0.9, 1.0, 0.3, 0.0]), atol=1e-5, rtol=0)


def test_recurrent_next_values_come_from_the_whole_history():
    """TD(0) targets of a GRU critic = its own packed values one step later (target = online copy)."""
    torch.manual_seed(0)
    eps = [TensorDict({"features": torch.randn(t, 3), "task_id": torch.zeros(t, dtype=torch.long)}, [t])
           for t in (6, 3, 5)]
    batch = to_padded_episodes(build_dataset(eps, labels=[1, 0, 1]))
    net = RecurrentSuccessPredictor("features", 3, hidden_size=8)
    loss = TDQCLoss(net, class_weights=None)
    target = loss.value_targets(batch).squeeze(-1)
    with set_recurrent_mode(True):
        values = net(batch.select(*net.in_keys, strict=False))["state_value"].squeeze(-1)
    mask = batch["mask"]
    for i, length in enumerate(mask.sum(-1).tolist()):
        torch.testing.assert_close(target[i, : length - 1], values[i, 1:length], atol=1e-6, rtol=0)
        assert target[i, length - 1] == batch["success"][i, 0, 0]
    # TorchRL's own path (the next observation alone, zero state) would give something else
    single = values.new_tensor([float(net(batch[i, 1:2].select(*net.in_keys, strict=False).clone())["state_value"])
                                for i in range(3)])
    assert not torch.allclose(single, values[:, 1], atol=1e-4)


def test_truncated_rows_bootstrap_from_next_observation():
    """A row ending on a non-terminated step bootstraps from ("next", obs) through the history."""
    batch = three_episodes()[:, :2].clone()  # episode 0 cut after 2 steps; episode 2 after 2 steps
    batch["mask"] = torch.ones(3, 2, dtype=torch.bool)
    batch.set(("next", "logit_x"), torch.roll(three_episodes()["logit_x"], -1, 1)[:, :2])
    loss = TDQCLoss(identity_value_net(), class_weights=None)
    target = loss.value_targets(batch).squeeze(-1)
    torch.testing.assert_close(target, torch.tensor([[0.7, 0.8], [0.3, 0.0], [0.55, 0.65]]), atol=1e-5, rtol=0)
    batch.del_(("next", "logit_x"))
    with pytest.raises(ValueError, match="not terminated"):
        loss.value_targets(batch)


def test_bce_and_class_weights_match_manual_computation():
    batch = three_episodes()
    loss = TDQCLoss(identity_value_net(), loss_function="bce", class_weights="balanced")
    loss.make_value_estimator(ValueEstimators.TD1)
    out = loss(batch)
    w_fail, w_succ = 3 / (1 + 1), 3 / (2 + 1)  # N / (n_c + 1)
    num = den = 0.0
    for vals, y in zip(VALUES, LABELS):
        w = w_succ if y == 1 else w_fail
        for v in vals:
            num += w * -(y * math.log(v) + (1 - y) * math.log(1 - v))
            den += w
    assert out["loss_value"].item() == pytest.approx(num / den, rel=1e-5)
    assert tuple(x.item() for x in rollout_class_weights(torch.tensor([1.0, 0.0, 1.0]))) == pytest.approx((1.5, 1.0))
    fixed = TDQCLoss(identity_value_net(), loss_function="bce", class_weights=torch.tensor([w_fail, w_succ]))
    fixed.make_value_estimator(ValueEstimators.TD1)
    assert fixed(batch)["loss_value"].item() == pytest.approx(num / den, rel=1e-5)


def test_hl_gauss_projection_matches_scipy_and_support_spacing():
    support = torch.linspace(0, 1, 11)
    width = 0.1  # 1 / (m - 1)
    for target in (0.0, 0.33, 0.5, 0.97):
        p = hl_gauss_projection(torch.tensor([[target]]), support).squeeze(0)
        edges = [z - width / 2 for z in support.tolist()] + [1 + width / 2]
        mass = [norm.cdf(b, target, 0.75 * width) - norm.cdf(a, target, 0.75 * width) for a, b in zip(edges, edges[1:])]
        expected = torch.tensor(mass) / sum(mass)
        torch.testing.assert_close(p, expected.float(), atol=1e-5, rtol=0)
    interior = hl_gauss_projection(torch.tensor([[0.42]]), support)
    assert (interior * support).sum().item() == pytest.approx(0.42, abs=2e-3)


def test_categorical_loss_is_cross_entropy_against_hl_gauss_of_td0_target():
    torch.manual_seed(0)
    eps = [TensorDict({"features": torch.randn(t, 3), "task_id": torch.zeros(t, dtype=torch.long)}, [t])
           for t in (4, 2)]
    batch = to_padded_episodes(build_dataset(eps, labels=[1, 0]))
    net = MLPSuccessPredictor("features", 3, hidden_size=8, num_bins=7)
    loss = TDQCLoss(net, class_weights=None)
    out = loss(batch)
    target = loss.value_targets(batch)
    logits = net(batch.select("features").clone())["state_value_logits"]
    ce = -(hl_gauss_projection(target, torch.linspace(0, 1, 7)) * torch.log_softmax(logits, -1)).sum(-1)
    mask = batch["mask"]
    assert out["loss_value"].item() == pytest.approx(ce[mask].mean().item(), rel=1e-5)
    values = net(batch.select("features").clone())["state_value"].squeeze(-1)
    torch.testing.assert_close(target.squeeze(-1)[0, :3], values[0, 1:4], atol=1e-6, rtol=0)


def test_categorical_td_started_at_the_rate_learns_a_case_with_a_known_answer():
    # Every step shows x ~ N(+-1, 0.3): success iff x > 0, so P(success | history) is 1 or 0 at
    # every step, while the constant answer (the rate, 0.75) has Brier 0.1875. The categorical
    # TD head as the calibration experiment trains it (start_head_at the training rate,
    # HL-Gauss sigma = 2 bins) must leave that constant for the known answer.
    from torchrl_tdqc.training import fit_predictor, predict_padded, stepwise_brier

    def episodes(seed, n=32, length=5):
        g = torch.Generator().manual_seed(seed)
        labels = [int(i % 4 != 0) for i in range(n)]
        eps = []
        for y in labels:
            x = torch.randn(length, 2, generator=g) * 0.3
            x[:, 0] += 2 * y - 1
            eps.append(TensorDict({"features": x, "task_id": torch.zeros(length, dtype=torch.long)}, [length]))
        return to_padded_episodes(build_dataset(eps, labels=labels))

    train, val = episodes(0), episodes(1)
    torch.manual_seed(0)
    net = start_head_at(RecurrentSuccessPredictor("features", 2, hidden_size=8, num_bins=21), 0.75, sigma_ratio=2.0)
    start = predict_padded(net, val)
    mask, success = val["mask"], val["success"][:, 0, 0].bool()
    assert float((start[mask] - 0.75).abs().max()) < 0.01
    loss = TDQCLoss(net, class_weights=None, sigma_ratio=2.0)
    fit_predictor(net, loss, train, val, epochs=40, lr=3e-3, batch_size=8, patience=None, target_update_interval=2,
                  seed=0)
    value = predict_padded(net, val)
    assert stepwise_brier(value, val) < 0.5 * 0.1875
    succ, fail = value[success][mask[success]].mean(), value[~success][mask[~success]].mean()
    assert succ - fail > 0.3


def test_set_keys_renames_every_key():
    batch = three_episodes()
    reference = TDQCLoss(identity_value_net(), class_weights="balanced")(batch)["loss_value"]
    renamed = batch.clone()
    renamed.rename_key_("mask", "valid")
    renamed.rename_key_("success", "label")
    renamed.rename_key_(("next", "reward"), ("next", "r"))
    renamed.rename_key_(("next", "done"), ("next", "d"))
    renamed.rename_key_(("next", "terminated"), ("next", "term"))
    loss = TDQCLoss(identity_value_net(), class_weights="balanced")
    loss.set_keys(mask="valid", success="label", reward="r", done="d", terminated="term")
    torch.testing.assert_close(loss(renamed)["loss_value"], reference)
    # set_keys before make_value_estimator: the new estimator gets the names too
    loss.make_value_estimator(ValueEstimators.TDLambda, lmbda=0.5)
    assert loss.value_estimator.tensor_keys.reward == "r"
    loss(renamed)
    with pytest.raises(ValueError, match="'mask'"):
        TDQCLoss(identity_value_net())(renamed)


def test_switching_estimators_changes_targets_and_defaults_gamma_to_one():
    batch = three_episodes()
    loss = TDQCLoss(identity_value_net(), class_weights=None)
    td0 = loss.value_targets(batch)
    assert loss.value_type == ValueEstimators.TD0 and float(loss.value_estimator.gamma) == 1.0
    loss.make_value_estimator(ValueEstimators.TD1)
    td1 = loss.value_targets(batch)
    assert not torch.allclose(td0, td1)
    loss.make_value_estimator(ValueEstimators.TDLambda)
    assert float(loss.value_estimator.lmbda) == pytest.approx(0.8)
    loss.make_value_estimator(ValueEstimators.TD0)
    torch.testing.assert_close(loss.value_targets(batch), td0)
    with pytest.raises(NotImplementedError):
        loss.make_value_estimator(ValueEstimators.GAE)


def _params(td):
    return torch.cat([p.detach().reshape(-1) for p in td.values(True, True)])


def _train_step(loss, batch, optimizer):
    optimizer.zero_grad()
    loss(batch)["loss_value"].backward()
    optimizer.step()


def test_hard_and_soft_updates_move_the_target_parameters():
    torch.manual_seed(0)
    eps = [TensorDict({"features": torch.randn(t, 3), "task_id": torch.zeros(t, dtype=torch.long)}, [t])
           for t in (5, 3)]
    batch = to_padded_episodes(build_dataset(eps, labels=[1, 0]))
    net = RecurrentSuccessPredictor("features", 3, hidden_size=8)
    loss = TDQCLoss(net, class_weights=None)
    optimizer = torch.optim.SGD(net.parameters(), lr=0.5)
    hard = HardUpdate(loss, value_network_update_interval=2)  # copies every 3 steps
    torch.testing.assert_close(_params(loss.target_value_network_params), _params(loss.value_network_params))
    before = _params(loss.target_value_network_params)
    for _ in range(2):
        _train_step(loss, batch, optimizer)
        hard.step()
        torch.testing.assert_close(_params(loss.target_value_network_params), before)
    _train_step(loss, batch, optimizer)
    hard.step()
    torch.testing.assert_close(_params(loss.target_value_network_params), _params(loss.value_network_params))

    loss2 = TDQCLoss(net, class_weights=None)
    soft = SoftUpdate(loss2, tau=0.25)
    old_target = _params(loss2.target_value_network_params)
    _train_step(loss2, batch, optimizer)
    online = _params(loss2.value_network_params)
    soft.step()
    torch.testing.assert_close(
        _params(loss2.target_value_network_params), old_target + 0.25 * (online - old_target), atol=1e-6, rtol=1e-5
    )


def test_plain_torchrl_loop_with_an_episode_replay_buffer():
    torch.manual_seed(0)
    from torchrl_tdqc.data.synthetic import HiddenProgressTask

    padded = to_padded_episodes(HiddenProgressTask().sample(64, seed=0))
    buffer = episode_replay_buffer(padded, batch_size=16, generator=torch.Generator().manual_seed(0))
    net = RecurrentSuccessPredictor("token_probs", (3, 5), hidden_size=16)
    loss = TDQCLoss(net)
    updater = SoftUpdate(loss, tau=0.1)
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-2)
    start = _params(loss.target_value_network_params)
    first = None
    for _ in range(15):
        sample = buffer.sample()
        assert sample.batch_size == torch.Size([16, padded.batch_size[1]])
        out = loss(sample)
        first = first if first is not None else out["loss_value"].item()
        optimizer.zero_grad()
        out["loss_value"].backward()
        optimizer.step()
        updater.step()
    assert not torch.allclose(start, _params(loss.target_value_network_params))
    assert loss(padded)["loss_value"].item() < first


def test_safe_cumulative_loss_matches_manual_score():
    torch.manual_seed(0)
    eps = [TensorDict({"features": torch.randn(t, 3), "task_id": torch.zeros(t, dtype=torch.long)}, [t])
           for t in (4, 2, 3)]
    batch = to_padded_episodes(build_dataset(eps, labels=list(LABELS)))
    net = MLPSuccessPredictor("features", 3, hidden_size=8)
    loss = SafeCumulativeLoss(net, class_weights="balanced")
    out = loss(batch)
    value = net(batch.select("features").clone())["state_value"].squeeze(-1)
    num = den = 0.0
    w = {1.0: 3 / 3, 0.0: 3 / 2}
    for i, (length, y) in enumerate(zip(LENGTHS, LABELS)):
        s = torch.cumsum(1 - value[i, :length], 0)
        num += w[y] * (s if y == 1 else -s).sum().item()
        den += w[y] * length
    assert out["loss_value"].item() == pytest.approx(num / den, rel=1e-5)
    score = cumulative_failure_score(value.unsqueeze(-1), batch["is_init"])
    torch.testing.assert_close(score[0, :4], torch.cumsum(1 - value[0, :4], 0))
    out["loss_value"].backward()


def test_bad_inputs_raise_clear_errors():
    batch = three_episodes()
    with pytest.raises(ValueError, match="loss_function"):
        TDQCLoss(identity_value_net(), loss_function="huber")
    with pytest.raises(ValueError, match="class_weights"):
        TDQCLoss(identity_value_net(), class_weights="inverse")
    with pytest.raises(ValueError, match=r"\[2\]"):
        TDQCLoss(identity_value_net(), class_weights=torch.ones(3))
    with pytest.raises(TypeError, match="TensorDict module"):
        TDQCLoss(nn.Linear(1, 1))
    loss = TDQCLoss(identity_value_net())
    with pytest.raises(ValueError, match=r"\[B, T\]"):
        loss(batch[0])
    bad = batch.clone()
    bad["mask"] = bad["mask"].flip(-1)
    with pytest.raises(ValueError, match="padding must come after"):
        loss(bad)
    bad["mask"] = batch["mask"].float()
    with pytest.raises(TypeError, match="torch.bool"):
        loss(bad)
    with pytest.raises(ValueError, match="reward"):
        loss(batch.exclude(("next", "reward")))
    with pytest.raises(ValueError, match="B, T"):
        SafeCumulativeLoss(MLPSuccessPredictor("logit_x", 1))(batch[0])


def test_fit_predictor_is_deterministic_restores_best_and_stops_early():
    from torchrl_tdqc.data.synthetic import HiddenProgressTask
    from torchrl_tdqc.training import fit_predictor, predict_padded, stepwise_brier

    task = HiddenProgressTask()
    train, val = (to_padded_episodes(task.sample(32, seed=s)) for s in (0, 1))

    def run():
        torch.manual_seed(0)
        net = RecurrentSuccessPredictor("features", 8, hidden_size=8)
        records = []
        result = fit_predictor(net, TDQCLoss(net, class_weights=None), train, val, epochs=4, lr=1e-2,
                               batch_size=16, patience=2, seed=3, callback=records.append)
        return net, result, records

    net, result, records = run()
    _, again, _ = run()
    assert [r["val"] for r in result.history] == [r["val"] for r in again.history]
    assert records == result.history and 1 <= len(result.history) <= 4
    best = min([r["val"] for r in result.history])
    if result.best_epoch > 0:
        assert result.best_val == pytest.approx(best)
        stale = len(result.history) - result.best_epoch
        assert stale <= 2 or len(result.history) == 4
    assert stepwise_brier(predict_padded(net, val), val) == pytest.approx(result.best_val, abs=1e-6)
    for key, value in net.state_dict().items():
        torch.testing.assert_close(value, result.best_state[key])
    with pytest.raises(ValueError, match="train_padded"):
        fit_predictor(net, TDQCLoss(net), train[0], val)


def _torchrl_monte_carlo(estimator_cls, batch, next_value, gamma=1.0, **kwargs):
    """TorchRL's own estimator on the loss's padded inputs, with any next values (they must not matter)."""
    mask = batch["mask"]
    pad = ~mask.unsqueeze(-1)
    lengths = mask.sum(-1)
    row_end = (torch.arange(mask.shape[1]) == (lengths - 1).unsqueeze(-1)).unsqueeze(-1)
    reward = torch.where(pad, 0.0, batch["next", "reward"])
    terminated = batch["next", "terminated"] | pad
    done = batch["next", "done"] | pad | row_end | terminated
    estimator = estimator_cls(gamma=gamma, value_network=None, deactivate_vmap=True, **kwargs)
    td = TensorDict({("next", "reward"): reward, ("next", "done"): done, ("next", "terminated"): terminated},
                    mask.shape)
    with torch.no_grad():
        out = estimator.value_estimate(td, next_value=torch.where(terminated, 0.0, next_value))
    return torch.where(pad, 0.0, out)


@pytest.mark.parametrize("estimator, kwargs", [(ValueEstimators.TD1, {}),
                                               (ValueEstimators.TDLambda, {"lmbda": 1.0, "vectorized": False})])
def test_monte_carlo_targets_are_torchrl_estimators_bit_for_bit_without_a_target_pass(estimator, kwargs):
    """TD(1) and TD(lambda = 1) at gamma = 1 skip the next-value pass and sum the rewards to come:
    the same bits as TorchRL's TD1 and TD(lambda) estimators given arbitrary next values."""
    from torchrl.objectives.value import TD1Estimator, TDLambdaEstimator

    generator = torch.Generator().manual_seed(0)
    lengths = [500, 37, 1, 260, 499, 12]
    eps = [TensorDict({"logit_x": torch.randn(n, 1, generator=generator), "task_id": torch.zeros(n, dtype=torch.long)},
                      [n]) for n in lengths]
    batch = to_padded_episodes(build_dataset(eps, labels=[1, 0, 1, 1, 0, 0]))
    net = identity_value_net()
    calls = []
    net.register_forward_hook(lambda *args: calls.append(1))
    loss = TDQCLoss(net, loss_function="bce", class_weights=None, delay_value=False)
    loss.make_value_estimator(estimator, **kwargs)
    ours = loss.value_targets(batch)
    assert calls == []  # no bootstrapped value was computed
    noise = torch.rand(batch["mask"].shape + (1,), generator=generator)
    for cls, extra in ((TD1Estimator, {}), (TDLambdaEstimator, {"lmbda": 1.0, "vectorized": False})):
        assert torch.equal(ours, _torchrl_monte_carlo(cls, batch, noise, **extra))
    # the label on every real step of its episode, 0 on padding
    expected = batch["success"] * batch["mask"].unsqueeze(-1)
    assert torch.equal(ours, expected)

    # rewards on many steps (not the contract's, still Monte-Carlo): the sum still to come, as TorchRL's
    dense = batch.clone()
    dense["next", "reward"] = torch.rand(dense["next", "reward"].shape, generator=generator) / 500
    torch.testing.assert_close(loss.value_targets(dense), _torchrl_monte_carlo(TD1Estimator, dense, noise),
                               rtol=1e-6, atol=1e-6)


def test_monte_carlo_with_discount_or_a_mid_row_reset_uses_torchrl_estimator():
    """Off the plain undiscounted path the loss hands the targets to TorchRL's estimator (still no target pass)."""
    from torchrl.objectives.value import TD1Estimator

    batch = three_episodes()
    loss = TDQCLoss(identity_value_net(), class_weights=None, delay_value=False)
    loss.make_value_estimator(ValueEstimators.TD1, gamma=0.9)
    noise = torch.rand(batch["mask"].shape + (1,))
    expected = _torchrl_monte_carlo(TD1Estimator, batch, noise, gamma=0.9)
    assert torch.equal(loss.value_targets(batch), expected)
    assert expected[0, 0, 0] == pytest.approx(0.9 ** 3)  # episode 0: 4 steps, label 1 at the end

    # a row that ends an episode at step 1 and goes on: the return restarts there, as TorchRL's does
    loss.make_value_estimator(ValueEstimators.TD1, gamma=1.0)
    reset = three_episodes()
    reset["next", "done"][0, 1] = True
    reset["next", "terminated"][0, 1] = True
    expected = _torchrl_monte_carlo(TD1Estimator, reset, noise)
    assert torch.equal(loss.value_targets(reset), expected)
    assert expected[0, :, 0].tolist() == [0.0, 0.0, 1.0, 1.0]
