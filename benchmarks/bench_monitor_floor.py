"""Where the online monitor's step goes: its parts against a bare GRU cell, and the network's floor.

Run: ``python benchmarks/bench_monitor_floor.py [--rounds 9]`` (needs a C++ compiler: it builds a small
``torch.utils.cpp_extension.load_inline`` extension at first run, about 1.5 min on 2 cores, cached in
``--build-dir``). One process, batch 1, one thread, ``--clock cpu`` timing, rounds alternated, 500
steps each, the predictor of ``bench_monitor.py`` (hidden 64):

- the monitor's step, and the same with the network stubbed (fixed outputs): the monitor's own work;
- the benchmark's state hand-over alone (``td.set`` and ``get``, counted in the first two rows);
- ``RecurrentSuccessPredictor.step`` from Python;
- the same ATen ops called from C++ (no Python or interpreter between them): the floor of any step
  built from ATen ops;
- the network hand-written as C++ loops (``-O3 -march=native``): what a fused kernel would cost;
- the bare ``torch.gru_cell``.

docs/results.rst ("The online monitor's step") reads these numbers. The C++ versions assume the
predictor's default layout (two projection layers, one GRU layer, a sigmoid head) and are checked
against ``predictor.step`` (to 1e-6) before timing.
"""
from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
import bench_monitor as B  # noqa: E402

from torchrl_tdqc.conformal import EarlyStoppingMonitor  # noqa: E402
from torchrl_tdqc.modules import RecurrentSuccessPredictor  # noqa: E402

HIDDEN = 64
SOURCE = r'''
#include <torch/extension.h>
#include <cmath>
std::vector<at::Tensor> aten_step(at::Tensor x, at::Tensor h, std::vector<at::Tensor> p) {
  // p: w1 b1 l1w l1b w2 b2 l2w l2b w3 b3 w4 b4 wih whh bih bhh
  auto y = x.flatten(1);
  y = at::linear(y, p[0], p[1]); y = at::layer_norm(y, {64}, p[2], p[3], 1e-5).relu_();
  y = at::linear(y, p[4], p[5]); y = at::layer_norm(y, {64}, p[6], p[7], 1e-5).relu_();
  auto h1 = at::gru_cell(y, h.select(1, 0), p[12], p[13], p[14], p[15]);
  auto z = at::linear(h1, p[8], p[9]).relu_();
  auto logit = at::linear(z, p[10], p[11]);
  return {logit, at::sigmoid(logit), h1.unsqueeze(1)};
}
static void matvec(const float* W, const float* b, const float* x, float* y, int out, int in) {
  for (int o = 0; o < out; ++o) {
    float s = 0.f;
    const float* w = W + (long)o * in;
    for (int i = 0; i < in; ++i) s += w[i] * x[i];
    y[o] = s + b[o];
  }
}
static void ln_relu(float* y, const float* g, const float* b, int n) {
  float m = 0.f; for (int i = 0; i < n; ++i) m += y[i]; m /= n;
  float v = 0.f; for (int i = 0; i < n; ++i) { float d = y[i] - m; v += d * d; } v /= n;
  float r = 1.f / std::sqrt(v + 1e-5f);
  for (int i = 0; i < n; ++i) { float t = (y[i] - m) * r * g[i] + b[i]; y[i] = t > 0.f ? t : 0.f; }
}
std::vector<at::Tensor> raw_step(at::Tensor x, at::Tensor h, std::vector<at::Tensor> p) {
  float a[64], c[64], gi[192], gh[192], z[64];
  auto P = [&](int k) { return p[k].data_ptr<float>(); };
  matvec(P(0), P(1), x.data_ptr<float>(), a, 64, 40); ln_relu(a, P(2), P(3), 64);
  matvec(P(4), P(5), a, c, 64, 64); ln_relu(c, P(6), P(7), 64);
  const float* hp = h.data_ptr<float>();
  matvec(P(12), P(14), c, gi, 192, 64); matvec(P(13), P(15), hp, gh, 192, 64);
  auto out_h = at::empty({1, 1, 64}, h.options()); float* hn = out_h.data_ptr<float>();
  for (int i = 0; i < 64; ++i) {
    float r = 1.f / (1.f + std::exp(-(gi[i] + gh[i]))), u = 1.f / (1.f + std::exp(-(gi[64 + i] + gh[64 + i])));
    float n = std::tanh(gi[128 + i] + r * gh[128 + i]); hn[i] = n + u * (hp[i] - n);
  }
  matvec(P(8), P(9), hn, z, 64, 64); for (int i = 0; i < 64; ++i) z[i] = z[i] > 0.f ? z[i] : 0.f;
  auto logit = at::empty({1, 1}, h.options());
  matvec(P(10), P(11), z, logit.data_ptr<float>(), 1, 64);
  auto value = at::empty({1, 1}, h.options());
  value.data_ptr<float>()[0] = 1.f / (1.f + std::exp(-logit.data_ptr<float>()[0]));
  return {logit, value, out_h};
}
'''


def parameters(predictor: RecurrentSuccessPredictor) -> list[torch.Tensor]:
    """The weights in the order the C++ steps read them."""
    named = dict(predictor.named_parameters())
    embed, head, gru = "module.0.module.1.", "module.2.module.", "module.1.gru."
    names = [embed + f"{k}.{n}" for k in (0, 1, 3, 4) for n in ("weight", "bias")]
    names += [head + n for n in ("0.weight", "0.bias", "2.weight", "2.bias")]
    names += [gru + n for n in ("weight_ih_l0", "weight_hh_l0", "bias_ih_l0", "bias_hh_l0")]
    return [named[n].detach() for n in names]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=9)
    parser.add_argument("--build-dir", default="/tmp/bench_monitor_floor")
    args = parser.parse_args()
    from torch.utils.cpp_extension import load_inline

    Path(args.build_dir).mkdir(parents=True, exist_ok=True)
    ext = load_inline("bench_monitor_floor", cpp_sources=[SOURCE], functions=["aten_step", "raw_step"],
                      extra_cflags=["-O3", "-march=native"], build_directory=args.build_dir)
    torch.set_num_threads(1)
    torch.manual_seed(0)
    clock = B.CLOCKS["cpu"]
    predictor = RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=HIDDEN).eval()
    monitor = EarlyStoppingMonitor(predictor=predictor, band=torch.linspace(0.4, 0.7, 100))
    inputs = B.step_inputs(500, 0)
    keys = ["token_probs", "step_count", "is_init"]
    weights = parameters(predictor)
    flat = [x.flatten(1) for x in inputs["token_probs"].unbind(0)]

    with torch.no_grad():  # the C++ steps are the predictor's numbers
        x, h, init = inputs["token_probs"][0], torch.rand(1, 1, HIDDEN), torch.zeros(1, 1, dtype=torch.bool)
        expected = predictor.step(x, h, init)
        for step in (ext.aten_step, ext.raw_step):
            for out, ref in zip(step(x.flatten(1), h, weights), expected):
                torch.testing.assert_close(out.reshape(ref.shape), ref, atol=1e-6, rtol=0)

    def carried(step) -> float:
        state = torch.zeros(1, 1, HIDDEN)
        start = clock()
        for x in flat:
            state = step(x, state, weights)[2]
        return (clock() - start) / len(flat)

    fixed = predictor.step(inputs["token_probs"][0], None, inputs["is_init"][0])

    def stubbed() -> float:
        predictor.step = lambda *_: fixed  # an instance attribute: the monitor calls it instead
        try:
            return B.run_monitor(monitor, inputs, HIDDEN, keys, clock)[0]
        finally:
            del predictor.step

    def hand_over() -> float:
        steps = [inputs[t].select(*keys).clone() for t in range(inputs.batch_size[0])]
        state = torch.zeros(1, 1, HIDDEN)
        out = steps[0].clone().set(("next", "recurrent_state"), state)
        start = clock()
        for td in steps:
            td.set("recurrent_state", state)
            state = out.get(("next", "recurrent_state"))
        return (clock() - start) / len(steps)

    variants = {
        "monitor": lambda: B.run_monitor(monitor, inputs, HIDDEN, keys, clock)[0],
        "monitor, network stubbed": stubbed,
        "state hand-over alone": hand_over,
        "predictor.step (Python)": lambda: B.run_step(predictor, inputs, HIDDEN, clock),
        "same ATen ops from C++": lambda: carried(ext.aten_step),
        "hand-written C++ loops": lambda: carried(ext.raw_step),
        "GRU cell": lambda: B.run_cell(predictor.rnn_module.gru, 500, HIDDEN, clock),
    }
    times = {name: [] for name in variants}
    with torch.no_grad():
        for run in variants.values():
            run()  # warm-up
        for _ in range(args.rounds):
            for name, run in variants.items():
                times[name].append(run())
    median = {name: statistics.median(values) * 1e6 for name, values in times.items()}
    print(f"one step, batch 1, 1 thread, hidden {HIDDEN}, median of {args.rounds} rounds x 500 steps (cpu clock)")
    for name, us in median.items():
        print(f"  {name:<26} {us:8.1f} us/step  {us / median['GRU cell']:6.2f}x GRU cell")


if __name__ == "__main__":
    main()
