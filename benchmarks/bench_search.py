"""Cost of one value-guided searched step against (M + 1) raw MetaWorld steps.

A searched step runs the policy and the predictor on the current step, M lookahead
steps (save, step, restore), one batched policy forward and one batched predictor
forward over the M next observations, then the executed env step through TorchRL: at
best it costs about M + 1 raw simulator steps. This prints, from one run on one core:

- raw: ``gymnasium`` MetaWorld ``env.step`` alone (the simulator's floor);
- greedy: one TorchRL step with the token policy (``SamplingTokenPolicy``, greedy);
- searched: one TorchRL step with ``ValueGuidedPolicy`` (M candidates, always searching);

and the ratios searched / ((M + 1) x raw) and searched / greedy. With ``--depth H > 1``
each candidate is followed by ``H - 1`` greedy steps (the M candidates in lockstep, one batched
policy forward per depth step, the guide over the H steps as one recurrent-mode sequence), so the
floor is ``M x H + 1`` raw steps and the ratio printed is searched / ((M x H + 1) x raw).

Run: ``python benchmarks/bench_search.py [--task push-v3] [--steps 150] [--candidates 10] [--depth 1]``
"""
from __future__ import annotations

import argparse
import time

import gymnasium as gym
import metaworld  # noqa: F401  (registers the Meta-World gymnasium ids)
import numpy as np
import torch

from envs.factory import make_env
from envs.policy import TokenPolicy
from envs.search import value_guided_policy
from torchrl_tdqc.modules import RecurrentSuccessPredictor
from torchrl_tdqc.search import SamplingTokenPolicy


def time_torchrl(env, actor, steps: int) -> float:
    """Seconds per step of ``actor`` + ``env.step`` over ``steps`` steps (no episode end)."""
    td = env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        td = actor(td)
        _, td = env.step_and_maybe_reset(td)
    return (time.perf_counter() - start) / steps


def time_raw(task: str, steps: int, seed: int) -> float:
    """Seconds per raw MetaWorld step (uniform random actions)."""
    env = gym.make("Meta-World/MT1", env_name=task, seed=seed, disable_env_checker=True)
    env.reset()
    raw = env.unwrapped
    actions = np.random.default_rng(seed).uniform(-1, 1, (steps, 4))
    start = time.perf_counter()
    for i, action in enumerate(actions):
        if raw.curr_path_length >= raw.max_path_length - 1:
            raw.reset()
        raw.step(action)
    return (time.perf_counter() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--task", default="push-v3")
    parser.add_argument("--steps", type=int, default=150, help="timed steps per measurement (< 500)")
    parser.add_argument("--candidates", type=int, default=10, help="M")
    parser.add_argument("--hidden", type=int, default=64, help="predictor GRU hidden size")
    parser.add_argument("--depth", type=int, default=1, help="lookahead depth H (the default search uses 40)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)

    # Speed does not depend on the weights: an untrained policy and predictor suffice.
    policy = TokenPolicy(num_tasks=10)
    predictor = RecurrentSuccessPredictor("token_probs", (4, 10), hidden_size=args.hidden)
    # No termination on success, so every timed step is a real step of one episode.
    env = make_env(args.task, args.seed, terminate_on_success=False)
    env.append_transform(predictor.make_tensordict_primer())
    search = value_guided_policy(env, policy, predictor, num_candidates=args.candidates, temperature=1.5,
                                 depth=args.depth)
    greedy = SamplingTokenPolicy(policy=policy)

    time_torchrl(env, greedy, 20)  # warm-up
    raw = time_raw(args.task, args.steps * (args.candidates + 1), args.seed)
    greedy_step = time_torchrl(env, greedy, args.steps)
    searched_step = time_torchrl(env, search, args.steps)
    looked = args.candidates * args.depth
    budget = (looked + 1) * raw
    print(f"task {args.task}, M = {args.candidates}, H = {args.depth}, {args.steps} steps each, 1 thread, seed {args.seed}")
    print(f"raw MetaWorld step      {raw * 1e3:8.3f} ms")
    print(f"greedy TorchRL step     {greedy_step * 1e3:8.3f} ms  ({greedy_step / raw:5.2f} x raw)")
    print(f"searched TorchRL step   {searched_step * 1e3:8.3f} ms  ({searched_step / greedy_step:5.2f} x greedy)")
    print(f"(M x H + 1) raw steps   {budget * 1e3:8.3f} ms")
    print(f"ratio searched / ((M x H + 1) x raw) = {searched_step / budget:.2f}")


if __name__ == "__main__":
    main()
