"""Latency of the online monitor: one env step of a recurrent predictor plus the band check.

A robot loop at 50 Hz has 20 ms per step for everything; the monitor should be noise in
it. This times, on one thread, batch 1, one step at a time (the recurrent state carried
as in ``env.rollout``):

- monitor: :class:`~torchrl_tdqc.conformal.EarlyStoppingMonitor` over
  ``RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=H)``: its lean step
  (the GRU predictor on plain tensors, :meth:`RecurrentSuccessPredictor.step`);
- monitor + VLATokenSignals: the same, fed by
  :class:`~torchrl_tdqc.modules.VLATokenSignals` from a token head's ``[1, 4, 256]``
  logits (what ``VLATokenSignals.from_vla(vla)`` monitors);
- monitor (TensorDict path): the same predictor run as a TensorDict module (the path
  every other predictor takes, and the only one before the lean step existed);
- monitor, fused / monitor + signals, fused: the first two with ``fused=True`` (the monitor's
  and ``VLATokenSignals``'): the predictor's step, the signals and the band check as compiled
  numba calls (:mod:`torchrl_tdqc.modules.fused`); compiled before the clock starts;
- predictor.step: :meth:`RecurrentSuccessPredictor.step` alone on plain tensors (the
  network's own cost, without the monitor or the TensorDict);
- GRU cell: the bare ``torch.gru_cell`` step of the predictor's weights (the floor).

Rounds alternate the variants so that a shared machine's load hits all of them alike;
the medians over rounds are printed in microseconds per step, with the ratios to the GRU
cell. Before timing, the failure scores of every monitor variant are checked against the
whole-episode pass of the predictor (``set_recurrent_mode(True)`` over the ``[1, T]``
episodes, resets where ``"is_init"``) to 1e-6.

``--clock cpu`` times the thread's CPU time (``time.thread_time``) instead of the wall clock:
on a shared machine it leaves out the time the process waits for a core, which the wall clock
counts and which varies from round to round.

Run: ``python benchmarks/bench_monitor.py [--hidden 64] [--steps 500] [--rounds 15] [--clock wall|cpu]``
"""
from __future__ import annotations

import argparse
import statistics
import time
from typing import Callable

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential

from torchrl.modules import set_recurrent_mode

from torchrl_tdqc.conformal import EarlyStoppingMonitor
from torchrl_tdqc.modules import RecurrentSuccessPredictor, VLATokenSignals

VOCAB = 256  # a token head's bins per action dimension (TinyVLA's default)
CLOCKS: dict[str, Callable[[], float]] = {"wall": time.perf_counter, "cpu": time.thread_time}


def step_inputs(steps: int, seed: int) -> TensorDict:
    """``[steps]`` single-env steps (batch 1 each), episodes of 100 steps: a token head's logits
    ``[1, 1, 4, 256]`` and executed tokens, their top-10 probabilities of 4 dims, step counts,
    episode starts."""
    gen = torch.Generator().manual_seed(seed)
    logits = 3 * torch.randn(steps, 1, 1, 4, VOCAB, generator=gen)
    probs = torch.softmax(logits[:, :, 0], -1).topk(10, -1).values
    step_count = (torch.arange(steps) % 100).reshape(steps, 1, 1)
    return TensorDict(
        {
            ("vla_action", "logits"): logits,
            ("vla_action", "tokens"): logits.argmax(-1),
            "token_probs": probs,
            "step_count": step_count,
            "is_init": step_count == 0,
        },
        [steps, 1],
    )


def episode_pass(predictor: RecurrentSuccessPredictor, inputs: TensorDict) -> torch.Tensor:
    """``[steps, 1, 1]`` failure scores of the predictor's whole-episode pass over the steps."""
    episodes = inputs.select("token_probs", "is_init").transpose(0, 1)  # [1, steps]: one env's run
    with torch.no_grad(), set_recurrent_mode(True):
        return 1 - predictor(episodes)["state_value"].transpose(0, 1)


def run_monitor(
    monitor: EarlyStoppingMonitor, inputs: TensorDict, hidden: int, keys: list, clock: Callable[[], float]
) -> tuple[float, torch.Tensor]:
    """Seconds per monitor step and the ``[steps]`` failure scores, carrying the state like ``step_mdp``.

    The per-step TensorDicts (with the entries ``keys`` only) are built before the clock
    starts: only the monitor's call and the state hand-over are timed.
    """
    steps = [inputs[t].select(*keys).clone() for t in range(inputs.batch_size[0])]
    state = torch.zeros(1, 1, hidden)
    with torch.no_grad():
        start = clock()
        for td in steps:
            td.set("recurrent_state", state)
            state = monitor(td).get(("next", "recurrent_state"))
        elapsed = clock() - start
    return elapsed / len(steps), torch.stack([td.get("failure_score") for td in steps])


def run_step(predictor: RecurrentSuccessPredictor, inputs: TensorDict, hidden: int, clock: Callable[[], float]) -> float:
    """Seconds per :meth:`RecurrentSuccessPredictor.step` on plain tensors, the state carried."""
    probs = inputs["token_probs"].unbind(0)
    is_init = inputs["is_init"].unbind(0)
    state = torch.zeros(1, 1, hidden)
    with torch.no_grad():
        start = clock()
        for x, init in zip(probs, is_init):
            state = predictor.step(x, state, init)[2]
        return (clock() - start) / len(probs)


def run_cell(gru: torch.nn.GRU, steps: int, hidden: int, clock: Callable[[], float]) -> float:
    """Seconds per bare GRU-cell step at the predictor's sizes."""
    x, h = torch.randn(1, gru.input_size), torch.zeros(1, hidden)
    weights = (gru.weight_ih_l0, gru.weight_hh_l0, gru.bias_ih_l0, gru.bias_hh_l0)
    with torch.no_grad():
        start = clock()
        for _ in range(steps):
            h = torch.gru_cell(x, h, *weights)
        return (clock() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--hidden", type=int, default=64)
    parser.add_argument("--steps", type=int, default=500, help="steps per round and variant")
    parser.add_argument("--rounds", type=int, default=15)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall", help="wall time or the thread's CPU time")
    args = parser.parse_args()
    clock = CLOCKS[args.clock]
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    predictor = RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=args.hidden).eval()
    band = torch.linspace(0.4, 0.7, 100)
    lean = EarlyStoppingMonitor(predictor=predictor, band=band)
    with_signals = EarlyStoppingMonitor(predictor=predictor, band=band, signals=VLATokenSignals(top_k=10))
    fused = EarlyStoppingMonitor(predictor=predictor, band=band, fused=True)
    fused_signals = EarlyStoppingMonitor(
        predictor=predictor, band=band, signals=VLATokenSignals(top_k=10, fused=True), fused=True
    )
    # The same predictor behind a plain TensorDictSequential: the monitor's TensorDict path.
    plain = EarlyStoppingMonitor(predictor=TensorDictSequential(predictor), band=band)
    inputs = step_inputs(args.steps, args.seed)
    probs_keys = ["token_probs", "step_count", "is_init"]
    logits_keys = [("vla_action", "logits"), ("vla_action", "tokens"), "step_count", "is_init"]
    variants = {
        "monitor": lambda: run_monitor(lean, inputs, args.hidden, probs_keys, clock),
        "monitor + VLATokenSignals": lambda: run_monitor(with_signals, inputs, args.hidden, logits_keys, clock),
        "monitor (TensorDict path)": lambda: run_monitor(plain, inputs, args.hidden, probs_keys, clock),
        "monitor, fused": lambda: run_monitor(fused, inputs, args.hidden, probs_keys, clock),
        "monitor + signals, fused": lambda: run_monitor(fused_signals, inputs, args.hidden, logits_keys, clock),
    }

    expected = episode_pass(predictor, inputs)
    for name, run in variants.items():
        torch.testing.assert_close(run()[1], expected, atol=1e-6, rtol=0, msg=lambda m: f"{name}: {m}")

    times = {name: [] for name in [*variants, "predictor.step", "GRU cell"]}
    gru = predictor.rnn_module.gru
    for _ in range(args.rounds):
        for name, run in variants.items():
            times[name].append(run()[0])
        times["predictor.step"].append(run_step(predictor, inputs, args.hidden, clock))
        times["GRU cell"].append(run_cell(gru, args.steps, args.hidden, clock))
    median = {name: statistics.median(values) * 1e6 for name, values in times.items()}
    print(
        f"one step, batch 1, 1 thread, hidden {args.hidden}, median of {args.rounds} rounds x {args.steps} steps "
        f"({args.clock} clock, seed {args.seed}); every monitor's failure scores equal the whole-episode pass to 1e-6"
    )
    cell = median["GRU cell"]
    for name, us in median.items():
        print(f"  {name:<28} {us:8.1f} us/step  {us / cell:6.2f}x GRU cell")
    print(f"  50 Hz budget used by monitor  {median['monitor'] / 20_000:8.2%}")
    for name in ("monitor, fused", "monitor + signals, fused"):
        base = name.replace(", fused", "").replace("signals", "VLATokenSignals")
        print(f"  {name} against {base}: {median[base] / median[name]:.2f}x faster")


if __name__ == "__main__":
    main()
