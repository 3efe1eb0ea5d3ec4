"""Latency of the online monitor: one env step of a recurrent predictor plus the band check.

A robot loop at 50 Hz has 20 ms per step for everything; the monitor should be noise in
it. This times, on one thread, batch 1, one step at a time (the recurrent state carried
as in ``env.rollout``):

- monitor: :class:`~torchrl_tdqc.conformal.EarlyStoppingMonitor` over
  ``RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=H)``: its lean step
  (the GRU predictor on plain tensors, :meth:`RecurrentSuccessPredictor.step`);
- monitor (TensorDict path): the same predictor run as a TensorDict module (the path
  every other predictor takes, and the only one before the lean step existed);
- GRU cell: the bare ``torch.gru_cell`` step of the predictor's weights (the floor).

Rounds alternate the variants so that a shared machine's load hits all of them alike;
the medians over rounds are printed in microseconds per step, with the ratios. The two
monitor paths are checked to give the same values (to 1e-6) first.

Run: ``python benchmarks/bench_monitor.py [--hidden 64] [--steps 500] [--rounds 15]``
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from torchrl_tdqc.conformal import EarlyStoppingMonitor
from torchrl_tdqc.modules import RecurrentSuccessPredictor


def step_inputs(steps: int, seed: int) -> TensorDict:
    """``[steps]`` single-env steps (batch 1 each): top-10 probs of 4 dims, step counts, episode starts."""
    gen = torch.Generator().manual_seed(seed)
    probs = torch.rand(steps, 1, 4, 10, generator=gen).sort(-1, descending=True).values
    step_count = (torch.arange(steps) % 100).reshape(steps, 1, 1)
    return TensorDict(
        {"token_probs": probs, "step_count": step_count, "is_init": step_count == 0}, [steps, 1]
    )


def run_monitor(monitor: EarlyStoppingMonitor, inputs: TensorDict, hidden: int) -> tuple[float, torch.Tensor]:
    """Seconds per monitor step and the ``[steps]`` failure scores, carrying the state like ``step_mdp``.

    The per-step TensorDicts are built before the clock starts: only the monitor's call
    and the state hand-over are timed.
    """
    steps = [inputs[t].clone() for t in range(inputs.batch_size[0])]
    state = torch.zeros(1, 1, hidden)
    with torch.no_grad():
        start = time.perf_counter()
        for td in steps:
            td.set("recurrent_state", state)
            state = monitor(td).get(("next", "recurrent_state"))
        elapsed = time.perf_counter() - start
    return elapsed / len(steps), torch.cat([td.get("failure_score") for td in steps])


def run_cell(gru: torch.nn.GRU, steps: int, hidden: int) -> float:
    """Seconds per bare GRU-cell step at the predictor's sizes."""
    x, h = torch.randn(1, gru.input_size), torch.zeros(1, hidden)
    weights = (gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0)
    with torch.no_grad():
        start = time.perf_counter()
        for _ in range(steps):
            h = torch.gru_cell(x, h, *weights)
        return (time.perf_counter() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--hidden", type=int, default=64)
    parser.add_argument("--steps", type=int, default=500, help="steps per round and variant")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    predictor = RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=args.hidden).eval()
    band = torch.linspace(0.4, 0.7, 100)
    lean = EarlyStoppingMonitor(predictor=predictor, band=band)
    # The same predictor behind a plain TensorDictSequential: the monitor's TensorDict path.
    plain = EarlyStoppingMonitor(predictor=TensorDictSequential(predictor), band=band)
    inputs = step_inputs(args.steps, args.seed)

    _, lean_scores = run_monitor(lean, inputs, args.hidden)
    _, plain_scores = run_monitor(plain, inputs, args.hidden)
    torch.testing.assert_close(lean_scores, plain_scores, atol=1e-6, rtol=0)

    times = {"monitor": [], "monitor (TensorDict path)": [], "GRU cell": []}
    gru = predictor.rnn_module.gru
    for _ in range(args.rounds):
        times["monitor"].append(run_monitor(lean, inputs, args.hidden)[0])
        times["monitor (TensorDict path)"].append(run_monitor(plain, inputs, args.hidden)[0])
        times["GRU cell"].append(run_cell(gru, args.steps, args.hidden))
    median = {name: statistics.median(values) * 1e6 for name, values in times.items()}
    print(
        f"one step, batch 1, 1 thread, hidden {args.hidden}, median of {args.rounds} rounds x {args.steps} steps "
        f"(seed {args.seed}); failure scores of both paths agree to 1e-6"
    )
    for name, us in median.items():
        print(f"  {name:<28} {us:8.1f} us/step")
    cell = median["GRU cell"]
    print(f"  monitor / GRU cell            {median['monitor'] / cell:8.2f}x")
    print(f"  TensorDict path / monitor     {median['monitor (TensorDict path)'] / median['monitor']:8.2f}x")
    print(f"  50 Hz budget used by monitor  {median['monitor'] / 20_000:8.2%}")


if __name__ == "__main__":
    main()
