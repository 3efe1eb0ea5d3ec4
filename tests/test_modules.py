"""Success predictors and static scorers."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from sklearn.isotonic import IsotonicRegression
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import Composite, Unbounded
from torchrl.envs import Compose, EnvBase, InitTracker, TransformedEnv
from torchrl.modules import set_recurrent_mode

from torchrl_tdqc.data import build_dataset, to_padded_episodes
from torchrl_tdqc.modules import (
    STATIC_SCORES,
    BPTTGRU,
    MLPSuccessPredictor,
    RecurrentSuccessPredictor,
    StaticSuccessScorer,
    ValueHead,
    start_head_at,
    static_uncertainty,
    value_support,
)

torch.set_num_threads(1)


class ReplayEnv(EnvBase):
    """Emits a fixed sequence of ``"features"``, one per step, then is done."""

    def __init__(self, features: torch.Tensor):
        super().__init__(batch_size=torch.Size([]))
        self.sequence = features
        self.observation_spec = Composite(features=Unbounded(shape=features.shape[-1:]))
        self.action_spec = Unbounded(shape=(1,))
        self.reward_spec = Unbounded(shape=(1,))
        self.t = 0

    def _reset(self, tensordict):
        self.t = 0
        return TensorDict(
            {"features": self.sequence[0], "done": torch.zeros(1, dtype=torch.bool),
             "terminated": torch.zeros(1, dtype=torch.bool)}, []
        )

    def _step(self, tensordict):
        self.t += 1
        done = self.t >= len(self.sequence)
        obs = self.sequence[min(self.t, len(self.sequence) - 1)]
        return TensorDict(
            {"features": obs, "reward": torch.zeros(1), "done": torch.tensor([done]),
             "terminated": torch.tensor([done])}, []
        )

    def _set_seed(self, seed):
        return seed


def episodes(lengths=(7, 3, 5), dim=4, seed=0):
    gen = torch.Generator().manual_seed(seed)
    eps = [TensorDict({"features": torch.randn(t, dim, generator=gen), "task_id": torch.zeros(t, dtype=torch.long)}, [t])
           for t in lengths]
    return to_padded_episodes(build_dataset(eps, labels=[1, 0, 1][: len(lengths)]))


@pytest.mark.parametrize("rnn, num_bins", [("gru", None), ("lstm", None), ("gru", 11)])
def test_recurrent_mode_equals_step_by_step_rollout_with_primers(rnn, num_bins):
    torch.manual_seed(0)
    padded = episodes()
    net = RecurrentSuccessPredictor("features", 4, hidden_size=16, rnn=rnn, num_bins=num_bins)
    with set_recurrent_mode(True):
        packed = net(padded.select(*net.in_keys, strict=False))["state_value"].squeeze(-1)
    act = TensorDictModule(lambda v: torch.zeros_like(v), in_keys=["state_value"], out_keys=["action"])
    policy = TensorDictSequential(net, act)
    for i, length in enumerate(padded["mask"].sum(-1).tolist()):
        env = TransformedEnv(ReplayEnv(padded["features"][i, :length]), Compose(InitTracker(), net.make_tensordict_primer()))
        rollout = env.rollout(max_steps=length, policy=policy)
        assert rollout.batch_size == torch.Size([length])
        torch.testing.assert_close(rollout["state_value"].squeeze(-1), packed[i, :length], atol=1e-5, rtol=1e-5)
        assert rollout["state_value"].min() > 0 and rollout["state_value"].max() < 1


@pytest.mark.parametrize(
    "batch, steps, in_size, hidden, dtype, batch_first, use_last, h0_grad",
    [
        (16, 200, 32, 32, torch.float32, True, False, False),  # a predictor's training batch
        (3, 17, 5, 7, torch.float32, True, True, True),  # odd sizes: vector kernels' tails
        (4, 12, 3, 5, torch.float64, False, True, False),
        (1, 1, 2, 3, torch.float32, True, False, True),
    ],
)
def test_bptt_gru_equals_torch_gru_bit_for_bit(batch, steps, in_size, hidden, dtype, batch_first, use_last, h0_grad):
    # the hand-written backward through time calls autograd's kernels in autograd's order, so
    # outputs and every gradient (input, initial state, each weight) are nn.GRU's exactly
    torch.manual_seed(0)
    ref = torch.nn.GRU(in_size, hidden, batch_first=batch_first).to(dtype)
    torch.manual_seed(0)
    ours = BPTTGRU(in_size, hidden, batch_first=batch_first).to(dtype)
    shape = (batch, steps) if batch_first else (steps, batch)
    x, h0 = torch.randn(*shape, in_size, dtype=dtype), 0.5 * torch.randn(1, batch, hidden, dtype=dtype)
    w_out, w_last = torch.randn(*shape, hidden, dtype=dtype), torch.randn(1, batch, hidden, dtype=dtype)
    results = []
    # ours three times: TorchScript runs its loops' first calls unoptimised and then optimised
    for gru in (ref, ours, ours, ours):
        gru.zero_grad(set_to_none=True)
        xx, hh = x.clone().requires_grad_(True), h0.clone().requires_grad_(h0_grad)
        out, last = gru(xx, hh)
        ((out * w_out).sum() + ((last * w_last).sum() if use_last else 0)).backward()
        grads = [xx.grad, *(p.grad for p in gru.parameters())] + ([hh.grad] if h0_grad else [])
        results.append([out.detach(), last.detach(), *grads])
    for run in results[1:]:
        for a, b in zip(results[0], run):
            assert a.dtype == b.dtype and torch.equal(a, b)


def test_bptt_gru_loops_are_compiled_and_their_python_fallback_gives_the_same_numbers():
    from torchrl_tdqc.modules import gru as gru_module

    forward, backward = gru_module._loop("forward"), gru_module._loop("backward")
    for loop in (forward, backward):
        assert isinstance(loop.scripted, torch.jit.ScriptFunction)
    torch.manual_seed(0)
    steps, batch, hidden = 9, 3, 5
    gates, h0 = torch.randn(steps, batch, 3 * hidden), torch.randn(batch, hidden)
    weight, bias = torch.randn(3 * hidden, hidden), torch.randn(3 * hidden)
    grad_out, grad_last = torch.randn(steps, batch, hidden), torch.randn(1, batch, hidden)
    fuse_on_cpu = torch._C._jit_can_fuse_on_cpu()
    torch._C._jit_override_can_fuse_on_cpu(True)  # a user's fuser setting must not change the numbers
    try:
        _compare_loops(gru_module, forward, backward, gates, h0, weight, bias, grad_out, grad_last)
    finally:
        torch._C._jit_override_can_fuse_on_cpu(fuse_on_cpu)


def _compare_loops(gru_module, forward, backward, gates, h0, weight, bias, grad_out, grad_last):
    with torch.no_grad():
        for _ in range(3):  # a profiling executor would optimise from the second call on
            out, saved = forward(gates, h0, weight, bias)
            ref_out, ref_saved = gru_module._forward_steps(gates, h0, weight, bias)
            assert torch.equal(out, ref_out) and all(torch.equal(a, b) for a, b in zip(saved, ref_saved))
            for grads in ((grad_out, grad_last), (grad_out, None), (None, grad_last)):
                ours, ref = backward(saved, weight, *grads), gru_module._backward_steps(saved, weight, *grads)
                assert all(torch.equal(a, b) for a, b in zip(ours, ref))


def _graph_nodes(tensor: torch.Tensor) -> set[str]:
    seen, todo = set(), [tensor.grad_fn]
    while todo:
        node = todo.pop()
        if node is not None and node.name() not in seen:
            seen.add(node.name())
            todo.extend(n for n, _ in node.next_functions)
    return seen


def test_bptt_gru_runs_torch_gru_where_it_does_not_apply():
    x = torch.randn(2, 5, 3, requires_grad=True)
    assert "_GRULayerBackward" in _graph_nodes(BPTTGRU(3, 4, batch_first=True)(x)[0])
    # two layers, or no gradient wanted: nn.GRU's own pass
    assert "_GRULayerBackward" not in _graph_nodes(BPTTGRU(3, 4, num_layers=2, batch_first=True)(x)[0])
    with torch.no_grad():
        assert BPTTGRU(3, 4, batch_first=True)(x)[0].grad_fn is None


def test_hidden_state_resets_at_is_init_within_a_row():
    torch.manual_seed(0)
    padded = episodes(lengths=(4, 3))
    net = RecurrentSuccessPredictor("features", 4, hidden_size=8)
    joined = torch.cat([padded[0, :4], padded[1, :3]], 0)[None]  # two episodes in one row
    with set_recurrent_mode(True):
        separate = net(padded.select(*net.in_keys, strict=False))["state_value"].squeeze(-1)
        together = net(joined.select(*net.in_keys, strict=False))["state_value"].squeeze(-1)[0]
    torch.testing.assert_close(together, torch.cat([separate[0, :4], separate[1, :3]]), atol=1e-6, rtol=0)
    # outside recurrent mode each step is scored from a zero state: different from the history-aware output
    with pytest.warns(UserWarning, match="outside recurrent mode"):
        single = net(padded.select(*net.in_keys, strict=False))["state_value"].squeeze(-1)
    assert not torch.allclose(single[0, 1:4], separate[0, 1:4], atol=1e-4)


def test_categorical_head_is_the_expectation_over_linspace():
    head = ValueHead(num_bins=5)
    logits = torch.tensor([[0.0, 1.0, 2.0, -1.0, 0.5]])
    out = head(TensorDict({"state_value_logits": logits}, [1]))["state_value"]
    expected = (torch.softmax(logits, -1) * torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0])).sum(-1, keepdim=True)
    torch.testing.assert_close(out, expected)
    torch.testing.assert_close(value_support(3), torch.tensor([0.0, 0.5, 1.0]))
    net = RecurrentSuccessPredictor("features", 4, hidden_size=8, num_bins=21)
    with set_recurrent_mode(True):
        td = net(episodes().select(*net.in_keys, strict=False))
    assert td["state_value_logits"].shape[-1] == 21 and td["state_value"].shape[-1] == 1


@pytest.mark.parametrize("num_bins, sigma_ratio", [(None, 0.75), (21, 0.75), (21, 2.0), (5, 0.75)])
def test_start_head_at_makes_every_output_the_value(num_bins, sigma_ratio):
    torch.manual_seed(0)
    net = RecurrentSuccessPredictor("features", 4, hidden_size=8, num_bins=num_bins)
    start_head_at(net, 0.7, sigma_ratio=sigma_ratio)
    with set_recurrent_mode(True):
        value = net(episodes().select(*net.in_keys, strict=False))["state_value"]
    # the mean of the (floored) HL-Gauss projection of 0.7: a Gaussian sum over the bins, by hand
    if num_bins is None:
        expected = 0.7
    else:
        z = torch.linspace(0, 1, num_bins, dtype=torch.float64)
        w = 1 / (num_bins - 1)
        edges = torch.cat([z - w / 2, z[-1:] + w / 2])
        cdf = torch.tensor([0.5 * (1 + math.erf((e - 0.7) / (sigma_ratio * w * math.sqrt(2)))) for e in edges.tolist()])
        probs = (cdf[1:] - cdf[:-1]) / (cdf[-1] - cdf[0])
        probs = probs.clamp_min(1e-6)
        expected = float((probs / probs.sum() * z).sum())
    torch.testing.assert_close(value, torch.full_like(value, expected), atol=1e-5, rtol=0)
    assert abs(expected - 0.7) < 0.01


def test_start_head_at_rejects_bad_values_and_modules():
    net = MLPSuccessPredictor("features", 3, num_bins=5)
    for bad in (0.0, 1.0, -0.1, True, "0.5"):
        with pytest.raises(ValueError, match="value="):
            start_head_at(net, bad)
    with pytest.raises(ValueError, match="one ValueHead"):
        start_head_at(torch.nn.Linear(3, 1), 0.5)


def test_mlp_predictor_is_per_step_and_flattens_token_probs():
    torch.manual_seed(0)
    net = MLPSuccessPredictor("token_probs", (3, 5), hidden_size=8)
    x = torch.rand(2, 6, 3, 5)
    full = net(TensorDict({"token_probs": x}, [2, 6]))["state_value"]
    one = net(TensorDict({"token_probs": x[:, 2]}, [2]))["state_value"]
    torch.testing.assert_close(full[:, 2], one)
    assert full.shape == (2, 6, 1)


def _static_reference(kind, probs, entropy, is_init):
    """Per-row numpy recomputation of the five static scores (docs/evaluation.rst, Methods)."""
    probs, entropy = probs.numpy().astype(np.float64), entropy.numpy().astype(np.float64)
    surprise = -np.log(probs)
    per_step = {
        "max_prob": surprise.max(-1), "avg_prob": surprise.mean(-1), "avg_entropy": entropy.mean(-1),
    }
    base = per_step.get(kind) if not kind.startswith("running") else per_step[kind.removeprefix("running_")]
    if not kind.startswith("running"):
        return base
    out = np.zeros_like(base)
    for b in range(base.shape[0]):
        total, count = 0.0, 0
        for t in range(base.shape[1]):
            if is_init[b, t]:
                total, count = 0.0, 0
            total += base[b, t]
            count += 1
            out[b, t] = total / count
    return out


@pytest.mark.parametrize("kind", STATIC_SCORES)
def test_static_scores_match_an_independent_computation(kind):
    gen = torch.Generator().manual_seed(1)
    probs = torch.rand(3, 6, 4, generator=gen).clamp_min(0.05)
    entropy = torch.rand(3, 6, 4, generator=gen) * 2
    is_init = torch.zeros(3, 6, dtype=torch.bool)
    is_init[:, 0] = True
    is_init[1, 3] = True  # a second episode starting mid-row
    score = static_uncertainty(kind, chosen_token_probs=probs, token_entropy=entropy, is_init=is_init)
    np.testing.assert_allclose(score.numpy(), _static_reference(kind, probs, entropy, is_init), rtol=1e-5, atol=1e-6)


def test_static_scorer_map_is_isotonic_fitted_on_training_only():
    from torchrl_tdqc.data.synthetic import HiddenProgressTask

    task = HiddenProgressTask()
    train = to_padded_episodes(task.sample(150, seed=0))
    test = to_padded_episodes(task.sample(60, seed=1))
    scorer = StaticSuccessScorer(kind="avg_entropy").fit(train)
    out = scorer(test.clone())
    mask = train["mask"]
    reference = IsotonicRegression(increasing="auto", out_of_bounds="clip", y_min=0, y_max=1).fit(
        train["token_entropy"].mean(-1)[mask].double().numpy(), train["success"].squeeze(-1)[mask].double().numpy()
    )
    expected = reference.predict(test["token_entropy"].mean(-1)[test["mask"]].double().numpy())
    got = out["state_value"].squeeze(-1)[test["mask"]].double().numpy()
    np.testing.assert_allclose(got, np.clip(expected, 1e-6, 1 - 1e-6), atol=1e-5)
    assert ((got > 0) & (got < 1)).all()
    # scoring other data does not move the map
    scorer(to_padded_episodes(task.sample(30, seed=5)))
    torch.testing.assert_close(scorer(test.clone())["state_value"], out["state_value"])
    # the fitted map is monotone in the score
    order = np.argsort(test["token_entropy"].mean(-1)[test["mask"]].numpy())
    diffs = np.diff(got[order])
    assert (diffs >= -1e-9).all() or (diffs <= 1e-9).all()


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="rnn"):
        RecurrentSuccessPredictor("features", 4, rnn="rnn")
    with pytest.raises(ValueError, match="input_shape"):
        RecurrentSuccessPredictor("features", (4, 0))
    with pytest.raises(ValueError, match="num_bins"):
        MLPSuccessPredictor("features", 4, num_bins=1)
    with pytest.raises(ValueError, match="kind"):
        StaticSuccessScorer(kind="min_prob")
    with pytest.raises(RuntimeError, match="fit"):
        StaticSuccessScorer(kind="avg_prob")(TensorDict({"chosen_token_probs": torch.rand(2, 3, 4)}, [2, 3]))
    with pytest.raises(ValueError, match="is_init"):
        static_uncertainty("running_avg_prob", chosen_token_probs=torch.rand(2, 3, 4))
    with pytest.raises(ValueError, match=r"\[B, T\]"):
        StaticSuccessScorer(kind="avg_prob").fit(TensorDict({}, [3]))
    with pytest.raises(ValueError, match="'mask'"):
        StaticSuccessScorer(kind="avg_prob").fit(TensorDict({"chosen_token_probs": torch.rand(2, 3, 4)}, [2, 3]))


@pytest.mark.parametrize("rnn", ["gru", "lstm"])
def test_wrong_input_shape_is_named_by_the_predictor(rnn):
    net = RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=8, rnn=rnn)
    step = TensorDict({"token_probs": torch.rand(3, 4, 9), "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3])
    # not torch's "mat1 and mat2 shapes cannot be multiplied" from inside the projection
    with pytest.raises(ValueError, match=r"input_shape=\(4, 10\).*\(3, 4, 9\).*\[\.\.\., 4, 10\]"):
        net(step)
    with pytest.raises(ValueError, match=r"input_shape=\(4, 10\)"), set_recurrent_mode(True):
        net(step.unsqueeze(0))
    if rnn == "gru":
        with pytest.raises(ValueError, match=r"input_shape=\(4, 10\)"):
            net.step(torch.rand(3, 40), None, torch.ones(3, 1, dtype=torch.bool))
    assert net(step.set("token_probs", torch.rand(3, 4, 10)))["state_value"].shape == (3, 1)
