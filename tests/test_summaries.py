"""Running summaries of the policy's signals and the per-step logistic methods that read them; the
elapsed-time methods share the same step budget."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_tdqc.data import save_dataset
from torchrl_tdqc.data.synthetic import HiddenProgressTask
from torchrl_tdqc.experiment.methods import (
    METHODS,
    STEP_BUDGET,
    SUMMARY_INPUT_KEY,
    SummaryInputsSpec,
    build_predictor,
)
from torchrl_tdqc.experiment.protocol import run_protocol
from torchrl_tdqc.modules import running_summaries

from test_progress import EVALUATION, SPLIT, TRAIN  # the derived-input methods' small protocol


def _loop_summaries(x: np.ndarray, window: int, budget: int) -> np.ndarray:
    """The same summaries, one step at a time in float64 numpy: an independent reference."""
    rows = []
    for t in range(x.shape[0]):
        so_far, last = x[: t + 1], x[max(0, t + 1 - window): t + 1]
        rows.append(np.concatenate([so_far.mean(0), last.mean(0), [math.log1p(t) / math.log1p(budget), t / budget]]))
    return np.stack(rows)


def test_running_summaries_equal_a_step_by_step_loop_and_read_no_later_step():
    gen = torch.Generator().manual_seed(0)
    a, b = torch.rand(3, 23, 4, generator=gen), torch.rand(3, 23, 2, generator=gen)
    steps = torch.arange(23).expand(3, 23)
    out = running_summaries([a, b], steps, window=5, budget=40)
    assert out.shape == (3, 23, 2 * 6 + 2) and out.dtype == torch.float32
    for i in range(3):
        expected = _loop_summaries(torch.cat([a[i], b[i]], -1).double().numpy(), 5, 40)
        np.testing.assert_allclose(out[i].numpy(), expected, rtol=0, atol=2e-6)
    # causal: changing steps from 10 on leaves steps 0..9 as they were
    a2 = a.clone()
    a2[:, 10:] = 100.0
    torch.testing.assert_close(running_summaries([a2, b], steps, window=5, budget=40)[:, :10], out[:, :10],
                               rtol=0, atol=0)


def test_running_summaries_name_bad_arguments():
    x, steps = torch.zeros(2, 4, 3), torch.arange(4).expand(2, 4)
    with pytest.raises(ValueError, match="no signals"):
        running_summaries([], steps)
    with pytest.raises(ValueError, match=r"window=0; expected an int >= 1"):
        running_summaries([x], steps, window=0)
    with pytest.raises(ValueError, match=r"budget=True; expected an int >= 1"):
        running_summaries([x], steps, budget=True)
    with pytest.raises(ValueError, match=r"signals \[\(2, 4, 3\), \(2, 5, 3\)\] and step_count \(2, 4\)"):
        running_summaries([x, torch.zeros(2, 5, 3)], steps)
    with pytest.raises(ValueError, match="expected per-step signals, 'step_count'"):
        SummaryInputsSpec(name="x", display="x", family="learned", group="g", in_key="s",
                          source_keys=("action", "step_count"), predictor="linear", loss="tdqc", estimator="td0",
                          loss_function="l2")


def test_a_summary_method_derives_its_input_from_recorded_keys_and_names_a_missing_one():
    spec = METHODS["Linear-TDQC-summary-disagreement"]
    assert spec.signal_keys == ("token_disagreement", "token_entropy", "chosen_token_probs", "action", "step_count")
    assert not spec.input_recorded and spec.predictor == "linear" and spec.budget == STEP_BUDGET
    gen = torch.Generator().manual_seed(1)
    td = TensorDict({k: torch.rand(2, 6, 4, generator=gen) for k in spec.source_keys[:-1]}, [2, 6])
    td.set("step_count", torch.arange(6).expand(2, 6))
    derived = spec.derive(td)[SUMMARY_INPUT_KEY]
    assert derived.shape == (2, 6, 2 * (4 + 4 + 4 + 2) + 2)
    action = td.get("action")[0].double().numpy()
    change = np.vstack([np.zeros((1, 4)), np.abs(np.diff(action, axis=0))])
    per_step = np.concatenate([td.get(k)[0].double().numpy() for k in spec.source_keys[:3]]
                              + [np.abs(action).mean(1, keepdims=True), change.mean(1, keepdims=True)], 1)
    np.testing.assert_allclose(derived[0].numpy(), _loop_summaries(per_step, spec.window, STEP_BUDGET), atol=2e-6)
    with pytest.raises(KeyError, match=r"lack \['token_disagreement'\]"):
        spec.derive(td.exclude("token_disagreement"))


def test_the_summary_method_runs_through_the_protocol_and_its_network_is_linear(tmp_path):
    """On the synthetic task with recorded token signals the summary method trains a logistic model on
    standardised summaries: its scores move with the episode, and it beats the constant's Brier."""
    td = HiddenProgressTask(num_tasks=4).sample(160, seed=0)
    path = save_dataset(td, tmp_path / "d", {"tasks": ["a", "b", "c", "d"]})
    result = run_protocol([METHODS["constant"], METHODS["Linear-TDQC-summary"]], str(path), tuning_seeds=[],
                          eval_seeds=[1], split=SPLIT, train={**TRAIN, "epochs": 10, "patience": 10},
                          evaluation=EVALUATION)
    by_method = {r.method: r for r in result.eval_results}
    learned, constant = by_method["Linear-TDQC-summary"], by_method["constant"]
    assert learned.splits["val_seen"]["brier_stop"] < constant.splits["val_seen"]["brier_stop"]
    net = build_predictor(METHODS["Linear-TDQC-summary"], [22], {})
    assert [type(m).__name__ for m in net.modules() if isinstance(m, torch.nn.Linear)] == ["Linear"]
    assert sum(p.numel() for p in net.parameters()) == 22 + 1


@pytest.mark.parametrize("name, sizes", [("Linear-TDQC-summary-disagreement", (4, 4, 4)), ("Linear-TDQC-summary", (4, 4))])
def test_running_summaries_online_in_a_metaworld_rollout_equal_the_offline_derivation(name, sizes):
    """RunningSummaries as the monitor's ``signals`` after a K=2 ensemble policy: step by step in a TorchRL
    rollout (its state carried by the monitor's primer, reset at the second episode's start) it writes the
    summaries the method derives from the recorded episodes, and the predictor's failure scores agree."""
    from tensordict.nn import TensorDictSequential

    from envs.factory import make_env
    from envs.policy import TokenPolicy
    from torchrl_tdqc.conformal import EarlyStoppingMonitor
    from torchrl_tdqc.modules import MLPSuccessPredictor

    torch.manual_seed(0)
    policy = TokenPolicy(num_tasks=10, hidden_sizes=[16], ensemble_size=2)
    spec = METHODS[name]
    online = spec.online_inputs(sizes, action_size=4)
    net = MLPSuccessPredictor(spec.in_key, online.num_features * 2 + 2, num_layers=0).eval()
    monitor = EarlyStoppingMonitor(predictor=net, band=torch.full((30,), 0.5), signals=online)
    env = make_env("reach-v3", 3, max_steps=12).append_transform(monitor.make_tensordict_primer())
    with torch.no_grad():
        data = env.rollout(20, TensorDictSequential(policy, monitor), break_when_any_done=False)
    starts = torch.nonzero(data["is_init"].reshape(-1)).reshape(-1).tolist()
    assert starts == [0, 12]  # the step limit restarts the episode: the summaries must restart with it
    for begin, end in ((0, 12), (12, 20)):
        episode = data[begin:end].unsqueeze(0)
        recorded = episode.select(*spec.source_keys[:-1]).clone()
        recorded.set("step_count", episode.get("step_count").reshape(1, -1))
        offline = spec.derive(recorded)[spec.in_key][0]
        torch.testing.assert_close(data[spec.in_key][begin:end], offline, atol=1e-6, rtol=0)
        with torch.no_grad():
            score = 1 - net(TensorDict({spec.in_key: offline}, [end - begin]))["state_value"]
        torch.testing.assert_close(data["failure_score"][begin:end], score, atol=1e-6, rtol=0)
    with pytest.raises(KeyError, match=r"lacks \[\('running_summaries', 'sum'\), \('running_summaries', 'recent'\)"):
        online(TensorDict({**{k: torch.zeros(4) for k in online.signal_keys}, "action": torch.zeros(4),
                           "step_count": torch.tensor([3]), "is_init": torch.tensor([False])}, []))
