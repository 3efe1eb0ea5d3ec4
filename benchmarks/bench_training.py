"""Training and evaluation speed of RecurrentSuccessPredictor; packed evaluation against a step loop.

    python benchmarks/bench_training.py                      # 500 episodes of up to 500 steps
    python benchmarks/bench_training.py --hidden 256 --threads 2

Data: ``HiddenProgressTask(horizons=(500,) * 4, abandon_lost=False)``: successes end early,
failures run the full 500 steps, as MetaWorld rollouts do. Measured in one run:

- training: TD(0) ``TDQCLoss`` gradient steps (forward over the online net, whole-sequence
  target-net pass, backward, AdamW, HardUpdate) on shuffled ``[batch, T]`` batches of whole
  episodes trimmed to their longest episode; reported as gradient steps/s and real
  (unpadded) steps/s;
- the same TD(0) training with the predictor's GRU as ``torch.nn.GRU`` (autograd through every
  time step) against :class:`~torchrl_tdqc.modules.BPTTGRU` (the library's, a hand-written
  backward through time), from the same initial weights: gradient steps/s, the ratio, and
  whether the trained weights are equal bit for bit;
- the same again with BPTTGRU's two time loops run by Python instead of TorchScript (the
  library's fallback where TorchScript is missing): the ratio, and the same bit-for-bit check
  (TorchScript compiles the loops on their first calls, before anything is timed);
- training of the BCE baselines' loss (Monte-Carlo target, TD(lambda = 1), no target network):
  the target as ``TDQCLoss`` computes it (no next-value pass, a reverse cumulative sum) against
  the same target through a next-value pass and TorchRL's step-by-step recursion, and the ratio;
- evaluation, packed: one recurrent-mode pass over all ``[B, T]`` episodes per chunk
  (``predict_padded``);
- evaluation, step by step, the authors' pattern: each episode alone, the GRU advanced one
  time step at a time with its hidden state carried (on the first ``--loop-episodes``
  episodes, steps/s extrapolates);
- evaluation, step by step batched over all episodes (every episode's step t at once);
- the speed ratios of packed to both loops, and the largest difference between outputs.
"""
from __future__ import annotations

import argparse
import contextlib
import time

import torch
from torchrl.objectives import HardUpdate

from torchrl_tdqc.data import episode_index, to_padded_episodes
from torchrl_tdqc.data.synthetic import HiddenProgressTask
from torchrl_tdqc.modules import BPTTGRU, RecurrentSuccessPredictor
from torchrl_tdqc.modules import gru as gru_module
from torchrl_tdqc.objectives import TDQCLoss
from torchrl_tdqc.training import predict_padded


def step_by_step(net: RecurrentSuccessPredictor, padded, in_key: str) -> torch.Tensor:
    """Scores ``[B, T]`` episodes one time step at a time, carrying the recurrent state."""
    batch, time_steps = padded.batch_size
    state_keys = net.recurrent_state_keys
    state = None
    out = torch.zeros(batch, time_steps)
    with torch.no_grad():
        for t in range(time_steps):
            step = padded[:, t].select(in_key, "is_init")
            if state is not None:
                step.update(state)
            result = net(step)
            out[:, t] = result["state_value"].squeeze(-1)
            state = {key: result.get(("next", key)) for key in state_keys}
    return out


def _train(loss, optimizer, padded, args, *, updater=None) -> tuple[float, int]:
    """``args.train_steps`` gradient steps on random ``[batch, T]`` batches trimmed to their longest
    episode, after one warm-up forward; returns (seconds, real steps trained on)."""
    generator = torch.Generator().manual_seed(args.seed)
    lengths = padded["mask"].sum(-1)
    real_steps = 0
    loss(padded[: args.batch])  # warm-up
    start = time.perf_counter()
    for _ in range(args.train_steps):
        rows = torch.randint(args.episodes, (args.batch,), generator=generator)
        out = loss(padded[rows][:, : int(lengths[rows].max())])
        optimizer.zero_grad()
        out["loss_value"].backward()
        optimizer.step()
        if updater is not None:
            updater.step()
        real_steps += int(lengths[rows].sum())
    return time.perf_counter() - start, real_steps


def _bce_steps_per_s(padded, args, *, through_estimator: bool) -> float:
    """Gradient steps/s of the BCE baselines' loss (Monte-Carlo target: TD(lambda = 1), no target net)."""
    from torchrl.objectives.utils import ValueEstimators

    from torchrl_tdqc.objectives import tdqc

    torch.manual_seed(args.seed)
    net = RecurrentSuccessPredictor(args.in_key, tuple(padded.get(args.in_key).shape[2:]), hidden_size=args.hidden)
    loss = TDQCLoss(net, loss_function="bce", class_weights=None, delay_value=False)
    loss.make_value_estimator(ValueEstimators.TDLambda, gamma=1.0, lmbda=1.0, vectorized=False)
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=0.01)
    detect = tdqc._is_monte_carlo
    if through_estimator:  # the path before: a next-value pass, then TorchRL's step-by-step recursion
        tdqc._is_monte_carlo = lambda estimator: False
    try:
        seconds, _ = _train(loss, optimizer, padded, args)
        return args.train_steps / seconds
    finally:
        tdqc._is_monte_carlo = detect


@contextlib.contextmanager
def _python_loops():
    """``BPTTGRU`` with its time loops run by the Python interpreter instead of TorchScript's."""
    compiled = dict(gru_module._LOOPS)
    gru_module._LOOPS.update(gru_module._PYTHON_LOOPS)
    try:
        yield
    finally:
        gru_module._LOOPS.clear()
        gru_module._LOOPS.update(compiled)


def _td0_train(
    padded, args, *, torch_gru: bool = False, python_loops: bool = False
) -> tuple[RecurrentSuccessPredictor, float, int]:
    """TD(0) training (online net, target net, HardUpdate, AdamW) of a predictor seeded with
    ``args.seed``; its GRU is the library's ``BPTTGRU`` (its loops under TorchScript, or in
    Python: ``python_loops``), or ``torch.nn.GRU`` with the same weights (``torch_gru``).
    Returns the trained predictor, seconds and real steps trained on."""
    if python_loops:
        with _python_loops():
            return _td0_train(padded, args, torch_gru=torch_gru)
    torch.manual_seed(args.seed)
    net = RecurrentSuccessPredictor(args.in_key, tuple(padded.get(args.in_key).shape[2:]), hidden_size=args.hidden)
    if torch_gru:
        gru = net.rnn_module.gru
        plain = torch.nn.GRU(gru.input_size, gru.hidden_size, num_layers=gru.num_layers, batch_first=True)
        plain.load_state_dict(gru.state_dict())
        net.rnn_module.gru = plain
    loss = TDQCLoss(net)
    updater = HardUpdate(loss, value_network_update_interval=9)
    optimizer = torch.optim.AdamW(net.parameters(), lr=1e-3, weight_decay=0.01)
    seconds, real_steps = _train(loss, optimizer, padded, args, updater=updater)
    return net, seconds, real_steps


def gru_bench(padded, args, net: RecurrentSuccessPredictor, seconds: float) -> None:
    """The TD(0) training measured in ``main`` (``net``, ``seconds``: BPTTGRU) against the same
    training with torch.nn.GRU, and with BPTTGRU's loops in Python, from the same initial weights, in one run."""
    ours_state = net.state_dict()

    def same_as_ours(other: RecurrentSuccessPredictor) -> str:
        state = other.state_dict()
        same = ours_state.keys() == state.keys() and all(torch.equal(ours_state[k], state[k]) for k in ours_state)
        return "equal bit for bit" if same else "DIFFERENT"

    plain_net, plain_seconds, _ = _td0_train(padded, args, torch_gru=True)
    python_net, python_seconds, _ = _td0_train(padded, args, python_loops=True)
    ours, plain, python = (args.train_steps / s for s in (seconds, plain_seconds, python_seconds))
    print(f"training, TD(0), the predictor's GRU: {ours:.2f} gradient steps/s with BPTTGRU, {plain:.2f} with "
          f"torch.nn.GRU: {ours / plain:.2f}x; trained weights {same_as_ours(plain_net)}")
    print(f"training, TD(0), BPTTGRU's time loops under TorchScript / in Python: {ours:.2f} / {python:.2f} "
          f"gradient steps/s, {ours / python:.2f}x; trained weights {same_as_ours(python_net)}")


def monte_carlo_bench(padded, args) -> None:
    """The Monte-Carlo target computed directly (no next-value pass, a reverse cumulative sum)
    against TorchRL's estimator fed by a next-value pass: the same targets, measured in one run."""
    direct = _bce_steps_per_s(padded, args, through_estimator=False)
    estimator = _bce_steps_per_s(padded, args, through_estimator=True)
    print(f"training, BCE baselines' Monte-Carlo loss: {direct:.2f} gradient steps/s direct, {estimator:.2f} through "
          f"a next-value pass and TorchRL's recursion: {direct / estimator:.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=500)
    parser.add_argument("--max-steps", type=int, default=500)
    parser.add_argument("--hidden", type=int, default=64)
    parser.add_argument("--in-key", default="token_probs")
    parser.add_argument("--batch", type=int, default=64, help="episodes per gradient step")
    parser.add_argument("--train-steps", type=int, default=20)
    parser.add_argument("--loop-episodes", type=int, default=50, help="episodes scored one by one")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    task = HiddenProgressTask(horizons=(args.max_steps,) * 4, abandon_lost=False)
    start = time.perf_counter()
    flat = task.sample(args.episodes, seed=args.seed)
    padded = to_padded_episodes(flat)
    index = episode_index(flat)
    print(f"data: {args.episodes} episodes, {flat.batch_size[0]} steps (mean length {index.length.float().mean():.0f}, "
          f"max {int(index.length.max())}, success rate {index.success.mean():.2f}), built in "
          f"{time.perf_counter() - start:.1f} s; hidden {args.hidden}, in_key {args.in_key!r}, threads {args.threads}, "
          f"seed {args.seed}")

    # TorchScript compiles and profiles BPTTGRU's loops on their first calls: not timed
    warm = BPTTGRU(4, args.hidden, batch_first=True)
    for _ in range(3):
        warm(torch.randn(2, 3, 4, requires_grad=True))[0].sum().backward()
    net, train_time, real_steps = _td0_train(padded, args)
    lengths = padded["mask"].sum(-1)
    print(f"training: {args.train_steps / train_time:.2f} gradient steps/s ({args.batch} episodes each), "
          f"{real_steps / train_time:,.0f} real steps/s")
    gru_bench(padded, args, net, train_time)
    monte_carlo_bench(padded, args)

    total = int(lengths.sum())
    start = time.perf_counter()
    packed = predict_padded(net, padded, batch_size=args.episodes)
    packed_time = time.perf_counter() - start
    start = time.perf_counter()
    looped = step_by_step(net, padded, args.in_key)
    loop_time = time.perf_counter() - start
    mask = padded["mask"]
    diff = float((packed - looped).abs()[mask].max())
    few = min(args.loop_episodes, args.episodes)
    start = time.perf_counter()
    single = [step_by_step(net, padded[i : i + 1, : int(lengths[i])], args.in_key) for i in range(few)]
    single_time = time.perf_counter() - start
    single_steps = int(lengths[:few].sum())
    diff_single = max(float((s[0] - packed[i, : int(lengths[i])]).abs().max()) for i, s in enumerate(single))
    packed_rate, loop_rate, single_rate = total / packed_time, total / loop_time, single_steps / single_time
    print(f"evaluation, packed whole episodes:          {packed_rate:,.0f} steps/s ({packed_time:.2f} s)")
    print(f"evaluation, step loop, one episode at once: {single_rate:,.0f} steps/s "
          f"({few} episodes, {single_steps} steps, {single_time:.2f} s)")
    print(f"evaluation, step loop, all episodes at once: {loop_rate:,.0f} steps/s ({loop_time:.2f} s)")
    print(f"packed / step-by-step (one episode at once, the authors' pattern): {packed_rate / single_rate:.1f}x")
    print(f"packed / step-by-step (batched over episodes):                    {packed_rate / loop_rate:.1f}x")
    print(f"max |packed - step-by-step|: {max(diff, diff_single):.1e}")


if __name__ == "__main__":
    main()
