"""An ensemble policy's members' disagreement: the mutual information it records, and the methods that
read it beside the token probabilities (an input joined when the episodes are loaded)."""
from __future__ import annotations

import dataclasses

import pytest
import torch
from tensordict import TensorDict

from envs.policy import TokenPolicy
from torchrl_tdqc.data import save_dataset
from torchrl_tdqc.data.synthetic import HiddenProgressTask
from torchrl_tdqc.experiment.methods import (
    DISAGREEMENT_INPUT_KEY,
    METHODS,
    STEP_BUDGET,
    JoinedInputsSpec,
    MethodSpec,
    join_inputs,
)
from torchrl_tdqc.experiment.protocol import run_protocol
from torchrl_tdqc.experiment.signals import TOKEN_SIGNALS, episode_signal_values

from test_progress import EVALUATION, SPLIT, TRAIN  # the derived-input methods' small protocol


def _inputs(n: int = 6, seed: int = 0) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    return TensorDict({"observation": 3 * torch.randn(n, 39, generator=gen),
                       "task_onehot": torch.eye(4)[torch.arange(n) % 4]}, [n])


def _entropy(probs: torch.Tensor) -> torch.Tensor:
    return -(probs * probs.clamp_min(1e-30).log()).sum(-1)


def test_the_disagreement_is_the_mutual_information_between_token_and_member():
    torch.manual_seed(0)
    policy = TokenPolicy(num_tasks=4, hidden_sizes=[16], ensemble_size=3)
    td = _inputs()
    with torch.no_grad():
        out = policy(td.clone())
        members = policy.member_logits(td).double().softmax(-1)  # [K, n, D, bins]
    expected = _entropy(members.mean(0)) - _entropy(members).mean(0)
    assert out["token_disagreement"].shape == (6, 4)
    torch.testing.assert_close(out["token_disagreement"].double(), expected, atol=2e-6, rtol=0)
    assert bool((out["token_disagreement"] >= 0).all()) and float(expected.min()) > 1e-4
    # the mixture's entropy holds the members' own uncertainty too: it is never below the disagreement
    assert bool((out["token_entropy"] >= out["token_disagreement"]).all())
    assert "token_disagreement" in policy.out_keys


@torch.no_grad()
def test_members_that_agree_disagree_by_zero_and_a_single_policy_writes_none():
    torch.manual_seed(0)
    single = TokenPolicy(num_tasks=4, hidden_sizes=[16])
    copies = TokenPolicy.ensemble([single, single, single])
    td = _inputs()
    out = copies(td.clone())
    assert float(out["token_disagreement"].abs().max()) < 1e-5
    assert float(out["token_entropy"].min()) > 1.0  # uncertain members that agree: no disagreement
    alone = single(td.clone())
    assert "token_disagreement" not in alone.keys() and "token_disagreement" not in single.out_keys
    torch.testing.assert_close(alone["token_entropy"], out["token_entropy"], atol=1e-5, rtol=0)


@torch.no_grad()
def test_a_row_disagrees_as_it_does_alone_in_a_batch_invariant_policy_and_on_the_general_path():
    torch.manual_seed(1)
    policy = TokenPolicy(num_tasks=4, hidden_sizes=[16], ensemble_size=2, batch_invariant=True)
    td = _inputs(5)
    batched = policy(td.clone())["token_disagreement"]
    for i in range(5):
        assert torch.equal(batched[i], policy(td[i].clone())["token_disagreement"])
    # the base class's general path (an output tensordict of its own) writes the same numbers
    general = policy(td.clone(), tensordict_out=td.clone())["token_disagreement"]
    assert torch.equal(general, batched)


def test_the_disagreement_signal_reads_the_recorded_key():
    signal = next(s for s in TOKEN_SIGNALS if s.name == "disagreement")
    td = HiddenProgressTask(num_tasks=2).sample(8, seed=0)
    assert "token_disagreement" in signal.missing_input(td)
    value = torch.arange(td.shape[0], dtype=torch.float32).unsqueeze(-1).expand(-1, 2)
    td.set("token_disagreement", value.clone())
    got = episode_signal_values(td, [signal], window=2)["disagreement"]
    starts = torch.nonzero(td.get("is_init").reshape(-1)).reshape(-1)
    assert got.tolist() == pytest.approx([float(s) + 0.5 for s in starts])  # the mean of steps s and s + 1


def test_join_inputs_flattens_and_concatenates_in_order_and_names_a_missing_key():
    td = TensorDict({"a": torch.arange(12.).reshape(1, 2, 3, 2), "b": torch.tensor([[[7.], [8.]]])}, [1, 2])
    joined = join_inputs(td, ("a", "b"), "ab")
    assert joined["ab"].tolist() == [[[0., 1., 2., 3., 4., 5., 7.], [6., 7., 8., 9., 10., 11., 8.]]]
    assert "ab" not in td.keys()  # a copy: the caller's episodes are left as they were
    with pytest.raises(KeyError, match=r"lack \['c'\].*have \['a', 'b'\]"):
        join_inputs(td, ("a", "c"), "ac")
    from torchrl_tdqc.modules import JoinedInputs, join_signals

    with pytest.raises(ValueError, match=r"leading dims differ"):
        join_signals([torch.zeros(2, 4, 10), torch.zeros(3, 4)], [2, 1])
    with pytest.raises(ValueError, match=r"event_dims=\[2, -1\]; expected ints >= 0"):
        JoinedInputs(["a", "b"], [2, -1], "ab")
    with pytest.raises(ValueError, match="at least two recorded keys"):
        JoinedInputsSpec(name="x", display="x", family="learned", group="g", in_key="a", source_keys=("a",),
                         predictor="gru", loss="tdqc", estimator="td0", loss_function="l2")


def test_scaled_sources_are_multiplied_after_the_integers_become_floats_and_bad_scales_are_named():
    steps = torch.tensor([[0, 1, 250, 499]])
    td = TensorDict({"a": torch.ones(1, 4, 2), "step_count": steps}, [1, 4])
    joined = join_inputs(td, ("a", "step_count"), "a_time", (2.0, 1.0 / STEP_BUDGET))["a_time"]
    assert joined.dtype == torch.float32
    assert joined[0, :, :2].tolist() == [[2.0, 2.0]] * 4
    assert joined[0, :, 2].tolist() == pytest.approx([0.0, 0.002, 0.5, 0.998], abs=1e-7)
    from torchrl_tdqc.modules import JoinedInputs

    # online, StepCounter's [..., 1] entry: the same numbers, to the bit
    online = JoinedInputs(["a", "step_count"], [1, 1], "a_time", scales=[2.0, 1.0 / STEP_BUDGET])(
        TensorDict({"a": torch.ones(4, 2), "step_count": steps.reshape(4, 1)}, [4]))["a_time"]
    assert torch.equal(online, joined[0])
    for bad in ([1.0], [1.0, 0.0], [1.0, float("nan")], [True, 1.0], [1.0, -2.0]):
        with pytest.raises(ValueError, match=r"scales=.*expected 2 finite numbers > 0"):
            JoinedInputs(["a", "step_count"], [1, 1], "a_time", scales=bad)
    with pytest.raises(ValueError, match=r"JoinedInputsSpec 'x': scales=\[1.0\]; expected 2"):
        JoinedInputsSpec(name="x", display="x", family="learned", group="g", in_key="ab", source_keys=("a", "b"),
                         source_scales=(1.0,), predictor="gru", loss="tdqc", estimator="td0", loss_function="l2")


def _with_disagreement(td: TensorDict, *, store_joined: str | None) -> TensorDict:
    td = td.clone()
    gen = torch.Generator().manual_seed(3)
    probs = td.get("token_probs")
    td.set("token_disagreement", torch.rand(*probs.shape[:-1], generator=gen))
    if store_joined is not None:
        parts = [probs.flatten(1).float(), td.get("token_disagreement").flatten(1)]
        if store_joined != DISAGREEMENT_INPUT_KEY:  # the elapsed-time input: the step count over the budget
            parts.append(td.get("step_count").unsqueeze(-1).float() * (1.0 / STEP_BUDGET))
        td.set(store_joined, torch.cat(parts, -1))
    return td


@pytest.mark.parametrize("name", ["RNN-TDQC-disagreement", "RNN-BCE-disagreement", "RNN-TDQC-disagreement-time"])
def test_the_protocol_on_the_joined_input_equals_it_on_a_stored_one(tmp_path, name):
    """Joined when loaded (train, val-seen and every scored split) or stored in the dataset: the same
    network and the same numbers to the last bit."""
    td = HiddenProgressTask(num_tasks=4).sample(120, seed=0)
    meta = {"tasks": ["a", "b", "c", "d"]}
    spec = METHODS[name]
    joined = save_dataset(_with_disagreement(td, store_joined=None), tmp_path / "joined", meta)
    stored = save_dataset(_with_disagreement(td, store_joined=spec.in_key), tmp_path / "stored", meta)
    sources = ("token_probs", "token_disagreement") + (("step_count",) if name.endswith("-time") else ())
    assert spec.signal_keys == sources and not spec.input_recorded
    plain = MethodSpec(**{f.name: getattr(spec, f.name) for f in dataclasses.fields(MethodSpec)})
    runs = [run_protocol([method], str(path), tuning_seeds=[], eval_seeds=[1], split=SPLIT, train=TRAIN,
                         evaluation=EVALUATION).eval_results[0]
            for method, path in ((spec, joined), (plain, stored))]
    assert runs[0].splits == runs[1].splits and runs[0].training == runs[1].training


@pytest.mark.parametrize("name, event_dims, size", [("RNN-TDQC-disagreement", (2, 1), 44),
                                                     ("RNN-TDQC-disagreement-time", (2, 1, 1), 45)])
def test_a_joined_input_monitor_online_in_a_metaworld_rollout_scores_as_the_offline_pass(name, event_dims, size):
    """JoinedInputs after the ensemble policy (as the monitor's ``signals``) gives the recurrent predictor,
    step by step in a TorchRL rollout, the input join_inputs builds from the recorded episode (the
    elapsed time from the env's ``StepCounter``, as the dataset records it)."""
    from tensordict.nn import TensorDictSequential
    from torchrl.modules import set_recurrent_mode

    from envs.factory import make_env
    from torchrl_tdqc.conformal import EarlyStoppingMonitor
    from torchrl_tdqc.modules import RecurrentSuccessPredictor

    torch.manual_seed(0)
    policy = TokenPolicy(num_tasks=10, hidden_sizes=[16], ensemble_size=2)
    spec = METHODS[name]
    net = RecurrentSuccessPredictor(spec.in_key, (size,), hidden_size=8).eval()
    monitor = EarlyStoppingMonitor(predictor=net, band=torch.full((15,), 0.5), signals=spec.online_inputs(event_dims))
    env = make_env("reach-v3", 3, max_steps=15).append_transform(monitor.make_tensordict_primer())
    with torch.no_grad():
        data = env.rollout(15, TensorDictSequential(policy, monitor))
        recorded = data.unsqueeze(0)
        recorded.set("step_count", recorded.get("step_count").squeeze(-1))  # [1, T], as a dataset holds it
        joined = join_inputs(recorded, spec.source_keys, spec.in_key, spec.source_scales)
        with set_recurrent_mode(True):
            offline = net(joined.select(spec.in_key, "is_init"))["state_value"][0]
    assert data[spec.in_key].shape == (15, size)
    if name.endswith("-time"):
        assert data[spec.in_key][:, -1].tolist() == pytest.approx([t / STEP_BUDGET for t in range(15)], abs=1e-7)
    torch.testing.assert_close(data["failure_score"], 1 - offline, atol=1e-6, rtol=0)
    with pytest.raises(KeyError, match=r"lacks \['token_disagreement'.*after the policy"):
        spec.online_inputs(event_dims)(TensorDict({"token_probs": torch.rand(4, 10)}, []))
