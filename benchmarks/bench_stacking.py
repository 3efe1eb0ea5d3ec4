"""Training S same-shaped predictors at once (S evaluation seeds of one method) against one after another.

    python benchmarks/bench_stacking.py                  # S = 5 and 19, the protocol's default shapes
    python benchmarks/bench_stacking.py --seeds 5 --reps 5

The protocol trains every (seed, method) job alone. The evaluation seeds of one method share
their network's shape, so their gradient steps could run as one stacked model. This measures,
per gradient step (forward + backward, one thread, as a protocol job runs), on the protocol's
shapes: a batch of 16 whole episodes of T = 500 steps per seed (each seed its own episodes),

- SAFE-MLP's predictor (``MLPSuccessPredictor``, features [64], hidden 64, 2 layers):
  S separate forward+backward passes against one ``torch.func.stack_module_state`` +
  ``functional_call`` + ``vmap`` pass over the S seeds' stacked weights;
- the black-box GRU predictor (``RecurrentSuccessPredictor``, token_probs [4, 10], its
  2-layer ``(Linear, LayerNorm, ReLU)`` projection to 32, GRU 32, head 32): S separate passes
  of the library's modules (``torch.gru``, the fused C++ loop over time) against

  - the same ``vmap`` (``torch.gru`` has no batching rule: what happens is printed), and
  - a grouped cell: the S seeds' weights stacked, the projection and head as one ``baddbmm``
    each over all seeds and steps, and the recurrence one ``baddbmm`` plus the gate
    arithmetic per time step over all S x 16 episodes (a Python loop over T, autograd
    through it).

The loss is a masked per-step BCE against each episode's label (the same for both sides: it
stands for the loss's reduction; a TD loss adds a no-grad target pass, the same forward again).
For each comparison it prints CPU seconds per gradient step (median of ``--reps``, the two
sides interleaved), the ratio, and the largest absolute difference
of the per-seed outputs and parameter gradients against the separate modules.

Measured (2026-12-15 22:41 UTC, 2 cores shared with the lead's run, one thread, CPU seconds,
torch 2.13 CPU; ``python benchmarks/bench_stacking.py --epochs-from <the seeds19 run's
results.json>``, data seed 0, predictor seeds 0..S-1)::

    vmap over torch.gru: RuntimeError: Batching rule not implemented for aten::gru.input.
        We could not generate a fallback.                                  (S = 5 and 19)
    | predictor        | S  | stacked as   | S separate (s/step) | stacked (s/step) | speed-up | out diff | grad diff |
    | SAFE-MLP         | 5  | vmap         | 0.0356              | 0.0550           | 0.65x    | 6.0e-08  | 9.3e-08   |
    | GRU predictor    | 5  | grouped cell | 0.3756              | 0.1835           | 2.05x    | 6.0e-08  | 2.0e-07   |
    | GRU, no-grad fwd | 5  | grouped cell | 0.0601              | 0.0511           | 1.18x    |          |           |
    | SAFE-MLP         | 19 | vmap         | 0.1306              | 0.2710           | 0.48x    | 6.0e-08  | 2.3e-07   |
    | GRU predictor    | 19 | grouped cell | 1.5439              | 0.5680           | 2.72x    | 6.0e-08  | 1.1e-07   |
    | GRU, no-grad fwd | 19 | grouped cell | 0.2332              | 0.1784           | 1.31x    |          |           |
    implied forward+backward speed-up (the stack runs until its last seed stops; seeds19 epochs):
      RNN-BCE 1.32x (epochs mean 9.7, max 20), RNN-TDQC 2.34x (17.2 / 20), lambda0.5 2.15x,
      lambda0.8 2.34x, categorical 1.80x

(An earlier run at 22:00 UTC, wall-clock, gave 1.86x / 2.80x for the grouped cell and 0.76x /
0.58x for the MLP.)

So: vmap cannot stack the GRU at all; stacking the MLP makes it slower (its per-seed work,
8000 rows x 64 per layer, is not overhead bound; in a side check a hand-written ``baddbmm``
over the seeds was as slow as vmap, its no-grad forward 2.3x slower than S ``nn.Linear``
calls); the grouped GRU cell pays on the backward pass (the fused ``torch.gru`` backward is
per-time-step overhead bound at batch 16), much less on no-grad passes (target network,
validation: 1.2-1.3x), where the fused forward is already cheap.

What it implies for ``experiment=seeds19`` (main at c521266: 2029 job-seconds, 17 min 19 s on
2 cores; its two GRU methods' evaluation jobs are 817 of them): if forward+backward is ~60% of
a GRU job's time and the no-grad passes ~20% (a cProfile of an RNN-TDQC job), a stacked epoch
of 19 seeds costs about 0.6 / 2.7 + 0.2 / 1.3 + 0.2 = 0.57 of 19 separate ones. Stopped seeds
dropped from the stack: 1.6-1.7x on those jobs (the ratio falls as the stack shrinks: 2.0x at
S = 5), ~300-340 job-seconds saved, 17.3 -> ~14.5 min. Stopped seeds kept (frozen) until the
last one stops: 0.57 x max / mean epochs, i.e. 1.5x for RNN-TDQC, 0.84x (slower) for RNN-BCE
(mean 9.7 of 20 epochs), ~105 job-seconds (5%) saved. (With the three TD ablations, which use
the same GRU, the earlier 3544-job-second run had 2333 GRU job-seconds: ~1000 saved, 30 -> ~22
min.) SAFE-RNN's LSTM (420 job-seconds) would need a grouped LSTM cell, not measured here.

Not integrated into the library: it would need a stacked ``fit_predictor`` (per-seed batches padded to one T, per-seed
gradient clipping, early stopping and best states, stopped seeds dropped from the stack), a
stacked TD loss (TorchRL's value estimators over a leading seed dimension), the LSTM's grouped
cell, a test that stacked and single training give the same numbers per seed, and a protocol
that schedules one job per (method, seed group).
"""
from __future__ import annotations

import argparse
import copy
import statistics
import time
import warnings
from typing import Callable

import torch
from torch import nn
from torch.func import functional_call, stack_module_state

from torchrl_tdqc.experiment.methods import METHODS, build_predictor

MODEL = {"rnn_hidden": 32, "safe_hidden": 32, "mlp_hidden": 64, "head_hidden": 32}


class PlainCore(nn.Module):
    """A library predictor's layers on plain tensors: ``[B, T, *input_shape] -> [B, T, 1]`` logits.

    Whole episodes from a zero state, as ``GRUModule`` runs them in recurrent mode when
    ``is_init`` is set at step 0 only (checked against the TensorDict path in :func:`main`).
    """

    def __init__(self, predictor: nn.Module) -> None:
        super().__init__()
        modules = predictor.module
        self.embed = modules[0].module
        self.gru = modules[1].gru if len(modules) == 4 else None
        self.head = modules[-2].module if len(modules) == 4 else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.embed(x)
        if self.gru is not None:
            out = self.head(self.gru(out)[0])
        return out


def masked_bce(logits: torch.Tensor, labels: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean BCE over the real steps; ``logits`` ``[..., B, T, 1]``, ``labels``/``mask`` ``[..., B, T]``."""
    err = nn.functional.binary_cross_entropy_with_logits(logits.squeeze(-1), labels, reduction="none")
    return (err * mask).sum((-1, -2)) / mask.sum((-1, -2))


def episodes(num_seeds: int, in_shape: tuple[int, ...], *, batch: int, steps: int, seed: int):
    """Per seed, ``batch`` episodes: failures run all ``steps`` steps, successes end early (as MetaWorld's)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(num_seeds, batch, steps, *in_shape, generator=g)
    labels = (torch.rand(num_seeds, batch, 1, generator=g) < 0.67).float().expand(-1, -1, steps).contiguous()
    lengths = torch.where(labels[..., 0] > 0, torch.randint(steps // 8, steps, (num_seeds, batch), generator=g), steps)
    mask = (torch.arange(steps) < lengths.unsqueeze(-1)).float()
    return x, labels, mask


def separate_step(cores: list[nn.Module], x, labels, mask) -> list[torch.Tensor]:
    """One forward+backward per seed (the protocol today); returns each seed's logits."""
    outs = []
    for s, core in enumerate(cores):
        core.zero_grad(set_to_none=True)
        logits = core(x[s])
        masked_bce(logits, labels[s], mask[s]).backward()
        outs.append(logits.detach())
    return outs


def vmap_step(base: nn.Module, params: dict, buffers: dict, x, labels, mask) -> torch.Tensor:
    """One ``vmap`` forward over the stacked weights, one backward of the summed per-seed losses."""
    for p in params.values():
        p.grad = None

    def one(p, b, xs):
        return functional_call(base, (p, b), (xs,))

    logits = torch.vmap(one)(params, buffers, x)
    masked_bce(logits, labels, mask).sum().backward()
    return logits.detach()


class GroupedGRUPredictor(nn.Module):
    """S GRU predictors of one shape with stacked weights; every layer one batched matmul over the seeds.

    Same numbers as S separate :class:`PlainCore` s built from the same predictors (nn.GRU's
    gate order r, z, n). Input ``[S, B, T, *input_shape]``, output ``[S, B, T, 1]`` logits.
    """

    def __init__(self, predictors: list[nn.Module]) -> None:
        super().__init__()
        cores = [PlainCore(p) for p in predictors]

        def stacked(get: Callable[[PlainCore], torch.Tensor]) -> nn.Parameter:
            return nn.Parameter(torch.stack([get(c).detach().clone() for c in cores]))

        embed = cores[0].embed[1]  # FlattenLast, then MLP(Linear, LayerNorm, ReLU, Linear, LayerNorm, ReLU)
        self.proj = nn.ParameterList()
        for i in range(0, len(embed), 3):
            self.proj.extend([stacked(lambda c, i=i: c.embed[1][i].weight), stacked(lambda c, i=i: c.embed[1][i].bias),
                              stacked(lambda c, i=i: c.embed[1][i + 1].weight),
                              stacked(lambda c, i=i: c.embed[1][i + 1].bias)])
        self.w_ih, self.w_hh = stacked(lambda c: c.gru.weight_ih_l0), stacked(lambda c: c.gru.weight_hh_l0)
        self.b_ih, self.b_hh = stacked(lambda c: c.gru.bias_ih_l0), stacked(lambda c: c.gru.bias_hh_l0)
        self.head = nn.ParameterList([stacked(lambda c: c.head[0].weight), stacked(lambda c: c.head[0].bias),
                                      stacked(lambda c: c.head[2].weight), stacked(lambda c: c.head[2].bias)])
        self.hidden = cores[0].gru.hidden_size

    @staticmethod
    def _linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        # x [S, N, I], weight [S, O, I], bias [S, O] -> [S, N, O]
        return torch.baddbmm(bias.unsqueeze(1), x, weight.transpose(1, 2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        seeds, batch, steps = x.shape[:3]
        h = x.reshape(seeds, batch * steps, -1)
        for i in range(0, len(self.proj), 4):
            w, b, g, beta = self.proj[i : i + 4]
            h = self._linear(h, w, b)
            h = torch.relu(nn.functional.layer_norm(h, h.shape[-1:]) * g.unsqueeze(1) + beta.unsqueeze(1))
        gi = self._linear(h, self.w_ih, self.b_ih).reshape(seeds, batch, steps, 3 * self.hidden)
        state = x.new_zeros(seeds, batch, self.hidden)
        w_hh, b_hh, outs = self.w_hh.transpose(1, 2), self.b_hh.unsqueeze(1), []
        # unbind, not gi[:, :, t]: the backward of each index would write a full-size zero gradient of gi
        for gi_t in gi.unbind(2):
            gh = torch.baddbmm(b_hh, state, w_hh)
            rz = torch.sigmoid(gi_t[..., : 2 * self.hidden] + gh[..., : 2 * self.hidden])
            r, z = rz.chunk(2, -1)
            n = torch.tanh(gi_t[..., 2 * self.hidden :] + r * gh[..., 2 * self.hidden :])
            state = n + z * (state - n)
            outs.append(state)
        out = torch.stack(outs, 2).reshape(seeds, batch * steps, self.hidden)
        w1, b1, w2, b2 = self.head
        logits = self._linear(torch.relu(self._linear(out, w1, b1)), w2, b2)
        return logits.reshape(seeds, batch, steps, 1)

    def grads(self, core_index: int) -> list[torch.Tensor]:
        """Seed ``core_index``'s gradients, in :class:`PlainCore` ``.parameters()`` order."""
        p = [*self.proj, self.w_ih, self.w_hh, self.b_ih, self.b_hh, *self.head]
        return [t.grad[core_index] for t in p]


def no_grad_forward(fn: Callable[[], object]) -> None:
    with torch.no_grad():
        fn()


def grouped_step(model: GroupedGRUPredictor, x, labels, mask) -> torch.Tensor:
    model.zero_grad(set_to_none=True)
    logits = model(x)
    masked_bce(logits, labels, mask).sum().backward()
    return logits.detach()


def interleaved(fns: dict[str, Callable[[], object]], reps: int) -> dict[str, float]:
    """Median CPU seconds of each function (one thread: the machine's other load is not counted), interleaved."""
    times: dict[str, list[float]] = {name: [] for name in fns}
    for fn in fns.values():
        fn()
    for _ in range(reps):
        for name, fn in fns.items():
            start = time.process_time()
            fn()
            times[name].append(time.process_time() - start)
    return {name: statistics.median(t) for name, t in times.items()}


def max_diff(a: list[torch.Tensor], b: list[torch.Tensor]) -> float:
    return max(float((x - y).abs().max()) for x, y in zip(a, b))


def library_check(predictor: nn.Module, core: PlainCore, x: torch.Tensor) -> float:
    """Largest difference between the TensorDict path (recurrent mode, is_init at step 0) and PlainCore."""
    from tensordict import TensorDict
    from torchrl.modules import set_recurrent_mode

    is_init = torch.zeros(*x.shape[:2], 1, dtype=torch.bool)
    is_init[:, 0] = True
    td = TensorDict({predictor.in_keys[0]: x, "is_init": is_init}, x.shape[:2])
    with torch.no_grad(), set_recurrent_mode(True):
        lib = predictor(td)["state_value_logits"]
        return float((lib - core(x)).abs().max())


def bench_mlp(num_seeds: int, args) -> list[str]:
    predictors = []
    for s in range(num_seeds):
        torch.manual_seed(s)
        predictors.append(build_predictor(METHODS["SAFE-MLP"], [64], MODEL))
    cores = [PlainCore(p) for p in predictors]
    x, labels, mask = episodes(num_seeds, (64,), batch=args.batch, steps=args.steps, seed=0)
    base = copy.deepcopy(cores[0]).to("meta")
    params, buffers = stack_module_state(cores)
    # stack_module_state copies: the separate cores and the stacked weights start equal
    times = interleaved({"separate": lambda: separate_step(cores, x, labels, mask),
                         "vmap": lambda: vmap_step(base, params, buffers, x, labels, mask)}, args.reps)
    outs = separate_step(cores, x, labels, mask)
    stacked = vmap_step(base, params, buffers, x, labels, mask)
    names = [n for n, _ in cores[0].named_parameters()]
    d_out = max(float((outs[s] - stacked[s]).abs().max()) for s in range(num_seeds))
    d_grad = max(max_diff([p.grad for p in cores[s].parameters()], [params[n].grad[s] for n in names])
                 for s in range(num_seeds))
    return [f"| SAFE-MLP | {num_seeds} | vmap (stack_module_state + functional_call) | {times['separate']:.4f} | "
            f"{times['vmap']:.4f} | {times['separate'] / times['vmap']:.2f}x | {d_out:.1e} | {d_grad:.1e} |"]


def bench_gru(num_seeds: int, args) -> tuple[list[str], float]:
    """The table rows of the GRU predictor, and the grouped cell's forward+backward speed-up."""
    predictors = []
    for s in range(num_seeds):
        torch.manual_seed(s)
        predictors.append(build_predictor(METHODS["RNN-TDQC"], [4, 10], MODEL))
    cores = [PlainCore(p) for p in predictors]
    x, labels, mask = episodes(num_seeds, (4, 10), batch=args.batch, steps=args.steps, seed=0)
    rows = []
    print(f"GRU, S={num_seeds}: TensorDict path vs plain layers, max |logit diff| = "
          f"{library_check(predictors[0], cores[0], x[0]):.1e}", flush=True)

    grouped = GroupedGRUPredictor(predictors)
    fns = {"separate": lambda: separate_step(cores, x, labels, mask),
           "grouped": lambda: grouped_step(grouped, x, labels, mask),
           "separate no-grad": lambda: no_grad_forward(lambda: [core(x[s]) for s, core in enumerate(cores)]),
           "grouped no-grad": lambda: no_grad_forward(lambda: grouped(x))}
    # vmap over torch.gru: try one step first and report what happens
    base = copy.deepcopy(cores[0]).to("meta")
    params, buffers = stack_module_state(cores)
    vmap_note = ""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            start = time.perf_counter()
            vmap_step(base, params, buffers, x, labels, mask)
            vmap_note = f"ran ({time.perf_counter() - start:.3f} s for the first step)"
            fns["vmap"] = lambda: vmap_step(base, params, buffers, x, labels, mask)
        except Exception as error:  # the outcome is the measurement
            vmap_note = f"{type(error).__name__}: {str(error).splitlines()[0][:200]}"
    for w in caught:
        vmap_note += f"; warning: {str(w.message).splitlines()[0][:200]}"
    print(f"GRU, S={num_seeds}: vmap over torch.gru: {vmap_note}", flush=True)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        times = interleaved(fns, args.reps)
    outs = separate_step(cores, x, labels, mask)
    separate_grads = [[p.grad.clone() for p in c.parameters()] for c in cores]
    stacked = grouped_step(grouped, x, labels, mask)
    d_out = max(float((outs[s] - stacked[s]).abs().max()) for s in range(num_seeds))
    d_grad = max(max_diff(separate_grads[s], grouped.grads(s)) for s in range(num_seeds))
    rows.append(f"| GRU predictor | {num_seeds} | grouped cell (baddbmm per step) | {times['separate']:.4f} | "
                f"{times['grouped']:.4f} | {times['separate'] / times['grouped']:.2f}x | {d_out:.1e} | {d_grad:.1e} |")
    rows.append(f"| GRU predictor, no-grad forward (target pass, validation) | {num_seeds} | grouped cell | "
                f"{times['separate no-grad']:.4f} | {times['grouped no-grad']:.4f} | "
                f"{times['separate no-grad'] / times['grouped no-grad']:.2f}x | | |")
    if "vmap" in times:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            stacked = vmap_step(base, params, buffers, x, labels, mask)
        names = [n for n, _ in cores[0].named_parameters()]
        d_out = max(float((outs[s] - stacked[s]).abs().max()) for s in range(num_seeds))
        d_grad = max(max_diff(separate_grads[s], [params[n].grad[s] for n in names]) for s in range(num_seeds))
        rows.append(f"| GRU predictor | {num_seeds} | vmap (stack_module_state + functional_call) | "
                    f"{times['separate']:.4f} | {times['vmap']:.4f} | {times['separate'] / times['vmap']:.2f}x | "
                    f"{d_out:.1e} | {d_grad:.1e} |")
    return rows, times["separate"] / times["grouped"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="5,19", help="comma-separated numbers of stacked seeds S")
    parser.add_argument("--batch", type=int, default=16, help="episodes per seed per gradient step")
    parser.add_argument("--steps", type=int, default=500, help="time steps T")
    parser.add_argument("--reps", type=int, default=3, help="timed gradient steps per side")
    parser.add_argument("--epochs-from", default=None,
                        help="a results.json of offline_calibrate: the implied speed-up of its GRU methods' training")
    args = parser.parse_args()
    torch.set_num_threads(1)
    rows, ratios = [], {}
    for num_seeds in [int(s) for s in args.seeds.split(",")]:
        rows += bench_mlp(num_seeds, args)
        gru_rows, ratios[num_seeds] = bench_gru(num_seeds, args)
        rows += gru_rows
    print(f"\nbatch {args.batch} episodes x T = {args.steps} per seed, forward + backward, one thread, "
          f"median of {args.reps}")
    print("| predictor | S | stacked as | S separate (s/step) | stacked (s/step) | speed-up | max |out diff| | "
          "max |grad diff| |")
    print("|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    if args.epochs_from:
        implied_speedup(args.epochs_from, ratios)


def implied_speedup(path: str, ratios: dict[int, float]) -> None:
    """Per GRU method of a finished run: the stacked eval seeds' training speed-up.

    A stack trains until its last seed stops early (the stopped seeds' share is wasted), so
    its training time is ``max(epochs) * step(S)`` against ``sum(epochs) * step(1)``: the
    measured ratio times ``mean(epochs) / max(epochs)``.
    """
    import json

    jobs = json.loads(open(path).read())["jobs"]["eval"]
    print(f"\nimplied forward+backward speed-up of the grouped GRU cell on {path} (eval seeds, per method):")
    for method in dict.fromkeys(j["method"] for j in jobs):
        if METHODS[method].predictor != "gru":
            continue
        epochs = [j["training"]["epochs_run"] for j in jobs if j["method"] == method and j["variant"] is None]
        ratio = ratios.get(len(epochs))
        if ratio is None:
            continue
        share = sum(epochs) / (len(epochs) * max(epochs))
        print(f"  {method}: {len(epochs)} seeds, epochs run mean {sum(epochs) / len(epochs):.1f}, max {max(epochs)}: "
              f"{ratio:.2f}x * {share:.2f} = {ratio * share:.2f}x")


if __name__ == "__main__":
    main()
