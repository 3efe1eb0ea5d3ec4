"""Steps per second of MetaWorld rollouts, three ways, printed as ratios to the raw env.

    python benchmarks/bench_collection.py [--steps 4000] [--task reach-v3]

(a) the raw gymnasium MetaWorld env, actions from the scripted expert (clipped);
(b) the TorchRL env (envs.factory.make_env) driven by TokenPolicy, one process;
(c) a MultiSyncCollector over two worker processes running (b)'s env and policy;
    timed from its first batch (worker start-up is reported separately), as envs.rollouts
    builds it (``device="cpu"``: policy and env share the device, so no step casts its data),
    and (c0) the same without a device (the collector then moves every step's data to the
    env's device and back: two TensorDict copies per step).
All three use terminate_on_success=False and 500-step episodes, auto-reset, the same task.
(d) the start-up a collection worker pays for its env: building the mt10 schedule env (ten
MetaWorld tasks) with ``envs.factory.task_env``, against the same env built through
``gymnasium.make("Meta-World/MT1")``, whose MT1 benchmark first draws 50 unused training goals
per task.
(e) a whole collection as envs.rollouts.collect_episodes runs it (2 workers, a shared
schedule, mt10, sensor noise 0.01), its worker start-up included, with each worker stepping one
env against ``envs_per_worker`` envs as one batch (the default, 8): the same episodes bit for bit,
TorchRL's per-step work shared by the batch.
Numbers from one run on this machine (2 shared cores): compare ratios, not absolutes.

    python benchmarks/bench_collection.py --launcher ray [--tasks reach-v3 push-v3] [--episodes-per-task 4]
        [--max-steps 200] [--num-cpus 2] [--shard-size 2]

(f) only: a whole envs.rollouts.collect_dataset, the default (the 2-worker collector) against
the same collection on a launcher (``ray``: a local Ray instance of ``--num-cpus`` CPUs;
``local``: a local pool of as many processes), shard_size-episode chunks as jobs; each timed
from the call to the saved dataset (worker start-up included, the launcher's own start reported
apart), steps/s and their ratio, the load average, and a check that both datasets are equal.
A job steps its chunk's envs as one batch (at most ``envs_per_worker``), so small shards give
it small batches and more env builds per episode: on mt10 (2 shared cores, load 4.5-7) 2 x 10
500-step episodes ran 1.04x and 1.13x the default's steps/s at --shard-size 10 (two runs), 0.87x
at 2; 2 x 4 200-step episodes at 2 ran 1.09x and 0.90x: parity within this machine's noise.
"""
from __future__ import annotations

import argparse
import contextlib
import time
from functools import partial

import gymnasium as gym
import metaworld  # noqa: F401
import numpy as np
import torch


def raw_env_steps_per_s(task: str, steps: int) -> float:
    from metaworld.policies import ENV_POLICY_MAP

    env = gym.make("Meta-World/MT1", env_name=task, seed=0, terminate_on_success=False, disable_env_checker=True)
    expert = ENV_POLICY_MAP[task]()
    obs, _ = env.reset()
    start = time.perf_counter()
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(np.clip(expert.get_action(obs), -1, 1))
        if terminated or truncated:
            obs, _ = env.reset()
    return steps / (time.perf_counter() - start)


def torchrl_env_steps_per_s(task: str, steps: int, policy) -> float:
    from envs.factory import make_env

    env = make_env(task, 0, terminate_on_success=False)
    env.rollout(10, policy)
    start = time.perf_counter()
    with torch.no_grad():
        env.rollout(steps, policy, break_when_any_done=False)
    return steps / (time.perf_counter() - start)


def collector_steps_per_s(task: str, steps: int, policy, workers: int = 2, device: str | None = "cpu") -> tuple[float, float]:
    from torchrl.collectors import MultiSyncCollector
    from torchrl.envs.utils import ExplorationType

    from envs.factory import make_env

    frames_per_batch = 500
    start = time.perf_counter()
    collector = MultiSyncCollector(
        [partial(make_env, task, w, terminate_on_success=False) for w in range(workers)],
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=steps + frames_per_batch,
        num_threads=1,
        exploration_type=ExplorationType.DETERMINISTIC,  # greedy, as envs.rollouts collects
        device=device,
    )
    iterator = iter(collector)
    next(iterator)
    startup = time.perf_counter() - start
    start = time.perf_counter()
    frames = sum(batch.numel() for batch in iterator)
    rate = frames / (time.perf_counter() - start)
    collector.shutdown()
    return rate, startup


def schedule_env_build_seconds(via_gym_make: bool) -> float:
    """Seconds to build the mt10 schedule env of a collection (``envs.rollouts.episode_plan``, 50 per task)."""
    from unittest import mock

    import envs.factory as factory
    from envs.rollouts import episode_plan

    plan = episode_plan("mt10", None, 50, seed=0)
    with mock.patch.object(factory, "task_env", factory.mt1_env) if via_gym_make else contextlib.nullcontext():
        start = time.perf_counter()
        env = factory.make_schedule_env("mt10", plan)
        seconds = time.perf_counter() - start
    env.close()
    return seconds


def collection_seconds(policy, episodes_per_task: int, envs_per_worker: int) -> tuple[float, int]:
    """Wall seconds and steps of collect_episodes over the mt10 plan's first episodes."""
    from envs.rollouts import collect_episodes, episode_plan

    plan = episode_plan("mt10", None, episodes_per_task, seed=0)
    start = time.perf_counter()
    steps = sum(e.shape[0] for e in collect_episodes(policy, plan, suite="mt10", obs_noise=0.01,
                                                      envs_per_worker=envs_per_worker, frames_per_batch=1000))
    return time.perf_counter() - start, steps


def _same_dataset(a, b) -> bool:
    from torchrl_tdqc.data import load_dataset

    (td_a, meta_a), (td_b, meta_b) = load_dataset(a), load_dataset(b)
    keys = set(td_a.keys(True, True))
    same = keys == set(td_b.keys(True, True)) and all(torch.equal(td_a[k], td_b[k]) for k in keys)
    return same and {k: v for k, v in meta_a.items() if k != "command"} == {
        k: v for k, v in meta_b.items() if k != "command"}


def launcher_comparison(args: argparse.Namespace) -> None:
    """(f): collect_dataset's default collector against a launcher, on one plan, one process."""
    import os
    import tempfile
    from pathlib import Path

    from envs.policy import TokenPolicy
    from envs.rollouts import collect_dataset
    from torchrl_tdqc.data import load_dataset
    from torchrl_tdqc.experiment.launchers import make_launcher

    torch.manual_seed(0)
    policy = TokenPolicy.from_checkpoint(args.policy) if args.policy else TokenPolicy(num_tasks=10)
    plan = dict(suite="mt10", tasks=args.tasks, num_episodes=args.episodes_per_task, max_steps=args.max_steps,
                shard_size=args.shard_size, progress=False)
    loads = [os.getloadavg()[0]]
    with tempfile.TemporaryDirectory(prefix="tdqc-bench-launcher-") as tmp:
        start = time.perf_counter()
        default = collect_dataset(policy, Path(tmp) / "default", num_workers=2, **plan)
        default_s = time.perf_counter() - start
        loads.append(os.getloadavg()[0])
        start = time.perf_counter()
        cfg = {"name": "ray", "num_cpus": args.num_cpus} if args.launcher == "ray" else {
            "name": "local", "num_workers": args.num_cpus}
        launcher = make_launcher(cfg, progress=False)
        launcher.start()
        launcher_start_s = time.perf_counter() - start
        try:
            start = time.perf_counter()
            launched = collect_dataset(policy, Path(tmp) / "launched", launcher=launcher, **plan)
            launched_s = time.perf_counter() - start
        finally:
            launcher.close()
        loads.append(os.getloadavg()[0])
        steps = int(load_dataset(default)[1]["num_steps"])
        same = _same_dataset(default, launched)
    episodes = len(args.tasks) * args.episodes_per_task
    print(f"(f) collect_dataset of {episodes} mt10 episodes ({len(args.tasks)} tasks x {args.episodes_per_task}, "
          f"max_steps {args.max_steps}, {steps} steps), shard_size {args.shard_size}, torch threads 1")
    print(f"{'setting':<52}{'seconds':>9}{'steps/s':>10}")
    print(f"{'default: MultiSyncCollector, 2 workers':<52}{default_s:>9.1f}{steps / default_s:>10.0f}")
    name = f"launcher={args.launcher} ({args.num_cpus} CPUs, {-(-episodes // args.shard_size)} jobs)"
    print(f"{name:<52}{launched_s:>9.1f}{steps / launched_s:>10.0f}")
    print(f"launcher / default steps/s: {default_s / launched_s:.2f}x; the launcher's own start "
          f"(not in its time): {launcher_start_s:.1f} s")
    print(f"same dataset (every tensor, metadata but the command): {same}")
    print(f"load average (1 min) before / after default / after launcher: {' / '.join(f'{x:.2f}' for x in loads)} "
          f"on {os.cpu_count()} CPUs")
    if not same:
        raise SystemExit("the launcher's dataset differs from the default's")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--task", default="reach-v3")
    parser.add_argument("--episodes-per-task", type=int, default=4, help="(e)'s plan: this many episodes of each mt10 task")
    parser.add_argument("--policy", default=None, help="(e)'s policy checkpoint (default: an untrained TokenPolicy, "
                        "whose episodes all run 500 steps)")
    parser.add_argument("--launcher", choices=("ray", "local"), default=None,
                        help="run (f) only: collect_dataset's default collector against this launcher")
    parser.add_argument("--tasks", nargs="+", default=["reach-v3", "push-v3"], help="(f)'s mt10 tasks")
    parser.add_argument("--max-steps", type=int, default=200, help="(f)'s episode cap")
    parser.add_argument("--num-cpus", type=int, default=2, help="(f)'s launcher CPUs (Ray) or processes (local)")
    parser.add_argument("--shard-size", type=int, default=2, help="(f)'s episodes per shard: per launcher job")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.launcher is not None:
        launcher_comparison(args)
        return
    torch.manual_seed(0)
    from envs.policy import TokenPolicy

    policy = TokenPolicy(num_tasks=10)
    raw = raw_env_steps_per_s(args.task, args.steps)
    single = torchrl_env_steps_per_s(args.task, args.steps, policy)
    multi, startup = collector_steps_per_s(args.task, args.steps, policy)
    multi_cast, _ = collector_steps_per_s(args.task, args.steps, policy, device=None)
    print(f"task {args.task}, {args.steps} steps each, torch threads 1")
    print(f"{'setting':<44}{'steps/s':>10}{'ratio to (a)':>14}")
    for name, rate in (
        ("(a) raw MetaWorld env + scripted expert", raw),
        ("(b) TorchRL env + TokenPolicy, 1 process", single),
        ("(c) MultiSyncCollector, 2 workers", multi),
        ("(c0) as (c), no collector device", multi_cast),
    ):
        print(f"{name:<44}{rate:>10.0f}{rate / raw:>14.2f}")
    print(f"(c) worker start-up before the first batch: {startup:.1f} s")
    print(f"(c) / (c0), the device setting alone: {multi / multi_cast:.2f}x")
    fast, made = schedule_env_build_seconds(False), schedule_env_build_seconds(True)
    print(f"(d) mt10 schedule env build: task_env {fast:.1f} s, through gymnasium.make {made:.1f} s "
          f"({made / fast:.1f}x)")
    from envs.rollouts import ENVS_PER_WORKER

    actor = TokenPolicy.from_checkpoint(args.policy) if args.policy else policy
    one, steps = collection_seconds(actor, args.episodes_per_task, 1)
    batched, steps_batched = collection_seconds(actor, args.episodes_per_task, ENVS_PER_WORKER)
    assert steps_batched == steps
    print(f"(e) collection of {10 * args.episodes_per_task} mt10 episodes ({steps} steps): 1 env per worker {one:.1f} s, "
          f"{ENVS_PER_WORKER} envs per worker {batched:.1f} s ({one / batched:.2f}x)")


if __name__ == "__main__":
    main()
