"""The monitor's compiled step (``fused=True``): the numbers of the eager step and the episode pass."""
from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.envs import Compose, GymEnv, InitTracker, SerialEnv, StepCounter, TransformedEnv
from torchrl.modules import set_recurrent_mode

from torchrl_tdqc.conformal import EarlyStoppingMonitor
from torchrl_tdqc.modules import MLPSuccessPredictor, RecurrentSuccessPredictor, VLATokenSignals, token_signals
from torchrl_tdqc.modules.fused import FusedGRUStep, fused_token_signals, fused_unsupported

ARCHITECTURES = [
    {},
    {"num_layers": 2},
    {"projection_layers": 0},
    {"head_hidden": 0},
    {"projection_layers": 1, "hidden_size": 16, "projection_size": 12},
]


def _last_linear(net: RecurrentSuccessPredictor) -> torch.nn.Linear:
    return [m for m in net.module[2].modules() if isinstance(m, torch.nn.Linear)][-1]


def _predictor(seed=0, **kwargs) -> RecurrentSuccessPredictor:
    torch.manual_seed(seed)
    net = RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=kwargs.pop("hidden_size", 32), **kwargs)
    with torch.no_grad():  # spread the outputs so that a band is crossed on some steps only
        _last_linear(net).weight.mul_(8.0)
    return net.eval()


@pytest.mark.parametrize("kwargs", ARCHITECTURES)
@pytest.mark.parametrize("rows", [1, 3])
def test_fused_step_equals_the_eager_step(kwargs, rows):
    net = _predictor(**kwargs)
    step = FusedGRUStep(net)
    gen = torch.Generator().manual_seed(rows)
    x = torch.rand(rows, 4, 10, generator=gen)
    hidden = torch.randn(rows, step.num_layers, step.hidden_size, generator=gen)
    is_init = (torch.arange(rows) == 1).reshape(rows, 1)  # row 1 restarts from zero
    band = torch.rand(rows, generator=gen)
    with torch.no_grad():
        for h in (hidden, None):
            logits, value, next_hidden = net.step(x, h, is_init)
            out = step(x, h, is_init, band)
            for mine, theirs in zip(out[:3], (logits, value, next_hidden)):
                assert mine.shape == theirs.shape and mine.dtype == theirs.dtype
                torch.testing.assert_close(mine, theirs, atol=1e-6, rtol=0)
            failure, stop, finite = out[3:]
            torch.testing.assert_close(failure, 1 - out[1], atol=0, rtol=0)
            assert stop.dtype == torch.bool and torch.equal(stop, failure > band.reshape(rows, 1)) and finite


def test_fused_step_sees_weights_changed_in_place():
    net = _predictor()
    step = FusedGRUStep(net)
    x, init = torch.rand(1, 4, 10), torch.ones(1, 1, dtype=torch.bool)
    band = torch.full((1,), 0.5)
    before = step(x, None, init, band)[1]
    optimizer = torch.optim.SGD(net.parameters(), lr=1.0)
    loss = net.step(x, None, init)[0].sum()
    loss.backward()
    optimizer.step()  # in place, as training does
    with torch.no_grad():
        after, expected = step(x, None, init, band)[1], net.step(x, None, init)[1]
    assert not torch.allclose(before, after)
    torch.testing.assert_close(after, expected, atol=1e-6, rtol=0)
    net.load_state_dict(_predictor(seed=9).state_dict())  # copies in place too
    with torch.no_grad():
        torch.testing.assert_close(step(x, None, init, band)[1], net.step(x, None, init)[1], atol=1e-6, rtol=0)


def test_fused_unsupported_names_what_is_missing():
    assert fused_unsupported(_predictor()) is None
    cases = {
        "LSTM": RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=8, rnn="lstm"),
        "categorical value head": RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=8, num_bins=5),
        "not a RecurrentSuccessPredictor": MLPSuccessPredictor("features", 5),
        "float32": RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=8).double(),
    }
    for needle, predictor in cases.items():
        assert needle in fused_unsupported(predictor)
        with pytest.raises(ValueError, match=f"fused=True .*{needle}"):
            EarlyStoppingMonitor(predictor=predictor, band=0.5, fused=True)


def _steps(num_steps: int, batch: tuple[int, ...], seed: int = 0) -> TensorDict:
    """``[T, *batch]`` steps of a token head: logits, tokens, their top-10 probabilities, counts, starts."""
    gen = torch.Generator().manual_seed(seed)
    logits = 3 * torch.randn(num_steps, *batch, 1, 4, 256, generator=gen)
    length = 7
    step_count = (torch.arange(num_steps) % length).reshape(num_steps, *([1] * len(batch)), 1).expand(num_steps, *batch, 1)
    return TensorDict(
        {
            ("vla_action", "logits"): logits,
            ("vla_action", "tokens"): logits.argmax(-1),
            "token_probs": torch.softmax(logits[..., 0, :, :], -1).topk(10, -1).values,
            "step_count": step_count.clone(),
            "is_init": step_count == 0,
        },
        [num_steps, *batch],
    )


def _monitored(monitor: EarlyStoppingMonitor, steps: TensorDict, keys: list) -> TensorDict:
    """Each step through the monitor with the recurrent state carried, as ``step_mdp`` does."""
    out, state = [], None
    with torch.no_grad():
        for t in range(steps.batch_size[0]):
            td = steps[t].select(*keys).clone()
            if state is not None:
                td.set("recurrent_state", state)
            td = monitor(td)
            state = td.get(("next", "recurrent_state"))
            out.append(td.exclude("next", "recurrent_state"))
    return torch.stack(out)


@pytest.mark.parametrize("batch", [(1,), (3,), (2, 2)])
@pytest.mark.parametrize("with_signals", [False, True])
@pytest.mark.parametrize("running_max", [False, True])
def test_fused_monitor_equals_the_episode_pass_and_the_eager_monitor(batch, with_signals, running_max):
    net = _predictor(seed=1)
    steps = _steps(21, batch)
    band = torch.linspace(0.3, 0.7, 5)  # shorter than an episode: its last value after step 4
    keys = ([("vla_action", "logits"), ("vla_action", "tokens")] if with_signals else ["token_probs"])
    keys = keys + ["step_count", "is_init"]

    def monitor(fused: bool) -> EarlyStoppingMonitor:
        signals = VLATokenSignals(top_k=10, fused=fused) if with_signals else None
        return EarlyStoppingMonitor(predictor=net, band=band, signals=signals, fused=fused, running_max=running_max)

    fused, eager = _monitored(monitor(True), steps, keys), _monitored(monitor(False), steps, keys)
    episodes = steps.select("token_probs", "is_init").movedim(0, -1)  # [*batch, T]
    with torch.no_grad(), set_recurrent_mode(True):
        expected = 1 - net(episodes)["state_value"].movedim(-2, 0)
    torch.testing.assert_close(fused["failure_score"], expected, atol=1e-6, rtol=0)
    for key in ("state_value", "state_value_logits", "failure_score", "band") + (("failure_score_max",) if running_max else ()):
        assert fused[key].shape == eager[key].shape and fused[key].dtype == eager[key].dtype
        torch.testing.assert_close(fused[key], eager[key], atol=1e-6, rtol=0)
    if with_signals:
        for key in ("token_probs", "token_entropy", "chosen_token_probs"):
            torch.testing.assert_close(fused[key], eager[key], atol=1e-6, rtol=0)
    score = fused["failure_score_max"] if running_max else fused["failure_score"]
    assert torch.equal(fused["stop"], score > fused["band"])
    margin = (score - fused["band"]).abs() > 1e-5  # away from a tie the decisions are the eager ones
    assert torch.equal(fused["stop"][margin], eager["stop"][margin])
    assert fused["stop"].any() and not fused["stop"].all()


def test_fused_monitor_in_a_torchrl_rollout():
    torch.manual_seed(3)
    net = RecurrentSuccessPredictor("observation", (3,), hidden_size=8).eval()
    with torch.no_grad():
        _last_linear(net).weight.mul_(8.0)
    monitor = EarlyStoppingMonitor(predictor=net, band=torch.full((12,), 0.5), fused=True)

    def make_env():
        env = TransformedEnv(GymEnv("Pendulum-v1"), Compose(InitTracker(), StepCounter(max_steps=12)))
        env.append_transform(monitor.make_tensordict_primer())
        return env

    torch.manual_seed(1)
    actor = TensorDictModule(torch.nn.Sequential(torch.nn.Linear(3, 1), torch.nn.Tanh()),
                             in_keys=["observation"], out_keys=["action"])
    env = SerialEnv(2, make_env)
    env.set_seed(0)
    with torch.no_grad():
        data = env.rollout(30, TensorDictSequential(monitor, actor), break_when_any_done=False)
        with set_recurrent_mode(True):
            offline = net(data.select("observation", "is_init"))["state_value"]
    assert data["failure_score"].shape == (2, 30, 1)
    torch.testing.assert_close(data["failure_score"], 1 - offline, atol=1e-6, rtol=0)
    torch.testing.assert_close(data["stop"], data["failure_score"] > 0.5)


def test_fused_monitor_refuses_nan_and_keeps_the_recurrent_checks():
    net = _predictor()
    monitor = EarlyStoppingMonitor(predictor=net, band=0.5, fused=True)
    td = TensorDict({"token_probs": torch.rand(1, 4, 10), "step_count": torch.ones(1, 1, dtype=torch.int64)}, [1])
    with pytest.raises(KeyError, match=r"'is_init'.*InitTracker"):
        monitor(td.clone())
    td["is_init"] = torch.zeros(1, 1, dtype=torch.bool)
    with pytest.raises(KeyError, match="primer"):
        monitor(td.clone())
    td["recurrent_state"] = torch.zeros(1, 1, 32)
    wrong = td.clone().set("token_probs", torch.rand(1, 4, 9))
    with pytest.raises(ValueError, match=r"input_shape=\(4, 10\).*expected \[\.\.\., 4, 10\]"):
        monitor(wrong)
    with torch.no_grad():
        _last_linear(net).bias.fill_(float("nan"))
    with pytest.raises(ValueError, match="NaN or inf"):
        monitor(td.clone())


def test_fused_token_signals_equal_token_signals():
    gen = torch.Generator().manual_seed(4)
    logits = 3 * torch.randn(5, 2, 4, 256, generator=gen)
    logits[0, 1, 0, :20] = 1.5  # ties among the top tokens
    tokens = torch.randint(256, (5, 2, 4), generator=gen)
    for chunk in (0, 1):
        expected = token_signals(logits[:, chunk], tokens[:, chunk], top_k=10)
        probs, entropy, chosen = fused_token_signals(logits, tokens, 10, chunk_step=chunk)
        torch.testing.assert_close(probs, expected.token_probs, atol=1e-6, rtol=0)
        torch.testing.assert_close(entropy, expected.token_entropy, atol=1e-6, rtol=0)
        torch.testing.assert_close(chosen, expected.chosen_token_probs, atol=1e-6, rtol=0)
    td = TensorDict({("vla_action", "logits"): logits.reshape(5, 2, 4, 256)[:, None].expand(5, 3, 2, 4, 256),
                     ("vla_action", "tokens"): tokens[:, None].expand(5, 3, 2, 4)}, [5, 3])
    eager = VLATokenSignals(chunk_step=1)(td.clone())
    fused = VLATokenSignals(chunk_step=1, fused=True)(td.clone())
    for key in ("token_probs", "token_entropy", "chosen_token_probs"):
        assert fused[key].shape == eager[key].shape
        torch.testing.assert_close(fused[key], eager[key], atol=1e-6, rtol=0)
