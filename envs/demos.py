"""Expert demonstrations from MetaWorld's scripted policies, for behaviour cloning.

Each task's demonstrations play MetaWorld's own training variations
(``MT1(task, seed=0).train_tasks``, in order) with the scripted expert of
``metaworld.policies.ENV_POLICY_MAP``. Rollouts (:mod:`envs.rollouts`) use hashed
variation seeds instead, so no rollout replays a demonstration's variation.

Demos are recorded with ``terminate_on_success=False`` and stopped ``extra_steps`` after
the first success (so the policy also sees a few "hold it there" steps); only successful
demos are kept. The expert's actions leave ``[-1, 1]``: they are clipped, and the clipped
action is both executed and stored.
"""
from __future__ import annotations

import json
from typing import Mapping, Sequence

import gymnasium as gym
import metaworld  # noqa: F401  (registers the "Meta-World/..." gymnasium ids)
import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from torchrl_tdqc.data import atomic_file, load_tensors, save_tensors
from envs.cache import announce, cache_path
from envs.factory import MAX_STEPS
from envs.suites import suite_tasks

__all__ = ["record_demos", "load_demos", "demo_counts_suffix"]

_DEMO_VARIATIONS = 50  # MetaWorld's MT1 holds 50 training variations per task


def _record_task(
    task: str, task_id: int, num_demos: int, *, action_noise: float, extra_steps: int, rng: np.random.Generator
) -> list[TensorDict]:
    from metaworld.policies import ENV_POLICY_MAP

    env = gym.make("Meta-World/MT1", env_name=task, seed=0, terminate_on_success=False, disable_env_checker=True)
    env.get_wrapper_attr("toggle_sample_tasks_on_reset")(False)
    variations = env.get_wrapper_attr("tasks")
    expert = ENV_POLICY_MAP[task]()
    demos = []
    for variation in variations:
        if len(demos) == num_demos:
            break
        env.unwrapped.set_task(variation)
        obs, _ = env.reset()
        observations, actions, first_success = [], [], None
        for t in range(MAX_STEPS):
            action = np.clip(expert.get_action(obs), -1.0, 1.0)
            executed = action
            if action_noise > 0:
                executed = np.clip(action + rng.normal(0.0, action_noise, size=action.shape), -1.0, 1.0)
            observations.append(obs)
            actions.append(action)
            obs, _, _, truncated, info = env.step(executed)
            if first_success is None and info["success"] > 0:
                first_success = t
            if (first_success is not None and t >= first_success + extra_steps) or truncated:
                break
        if first_success is None:
            continue
        length = len(actions)
        demos.append(
            TensorDict(
                {
                    "observation": torch.as_tensor(np.stack(observations), dtype=torch.float32),
                    "action": torch.as_tensor(np.stack(actions), dtype=torch.float32),
                    "task_id": torch.full((length,), task_id, dtype=torch.int64),
                },
                [length],
            )
        )
    env.close()
    if len(demos) < num_demos:
        raise RuntimeError(
            f"record_demos: the {task} expert succeeded in only {len(demos)} of {len(variations)} "
            f"variations; {num_demos} demos were asked for"
        )
    return demos


def demo_counts_suffix(task_num_demos: Mapping[str, int] | None, num_demos: int) -> str:
    """The cache-name suffix of per-task demonstration counts: the tasks whose count is not ``num_demos``.

    Examples:
        >>> demo_counts_suffix({"reach-v3": 20, "push-v3": 5}, 5)
        '-reach20'
    """
    return "".join(f"-{t.removesuffix('-v3')}{n}" for t, n in sorted((task_num_demos or {}).items()) if n != num_demos)


def record_demos(
    suite: str = "mt10",
    *,
    num_demos: int = 5,
    task_num_demos: Mapping[str, int] | None = None,
    action_noise: float = 0.0,
    extra_steps: int = 5,
    seed: int = 0,
    tasks: Sequence[str] | None = None,
) -> TensorDict:
    """Records ``num_demos`` successful expert demonstrations per task of ``suite``.

    A task's demonstrations are its first successful training variations, so without action
    noise they do not depend on the other tasks or on how many are recorded: the first ``n``
    of a longer recording are the ``n`` of a shorter one. With action noise one generator
    runs through the tasks in order, so a task's noise depends on the tasks before it.

    Keyword Args:
        num_demos (int): successful demos per task.
        task_num_demos (mapping, optional): ``{task: n}``: ``n`` demos for these tasks instead.
        action_noise (float): std of Gaussian noise added to the executed action (the
            stored label stays the clean expert action); 0 for none.
        extra_steps (int): steps kept after the first success.
        seed (int): seed of the action noise.
        tasks (sequence of str, optional): a subset of the suite's tasks (their
            ``"task_id"`` is still their index in the suite).

    Returns:
        a flat ``[N_steps]`` TensorDict with ``"observation"`` ``[39]``, ``"action"`` ``[4]``
        (clipped to ``[-1, 1]``), ``"task_id"`` ``[]`` and ``"demo"`` ``[]`` (demo id).
    """
    all_tasks = suite_tasks(suite)
    tasks = list(all_tasks if tasks is None else tasks)
    for task in tasks:
        if task not in all_tasks:
            raise ValueError(f"record_demos: unknown task {task!r} for suite {suite!r}; expected one of {list(all_tasks)}")
    counts = {task: (task_num_demos or {}).get(task, num_demos) for task in tasks}
    unknown = sorted(set(task_num_demos or {}) - set(all_tasks))
    if unknown:
        raise ValueError(f"record_demos: task_num_demos names unknown tasks {unknown} for suite {suite!r}")
    for task, count in {"num_demos": num_demos, **counts}.items():
        if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= _DEMO_VARIATIONS:
            where = "num_demos" if task == "num_demos" else f"task_num_demos[{task!r}]"
            raise ValueError(f"record_demos: {where}={count!r}; expected an int in [1, {_DEMO_VARIATIONS}]")
    if action_noise < 0:
        raise ValueError(f"record_demos: action_noise={action_noise}; expected >= 0")
    rng = np.random.default_rng(seed)
    demos = []
    for task in tqdm(tasks, desc="expert demos", leave=False):
        demos += _record_task(
            task, all_tasks.index(task), counts[task], action_noise=action_noise, extra_steps=extra_steps, rng=rng
        )
    for i, demo in enumerate(demos):
        demo.set("demo", torch.full(demo.batch_size, i, dtype=torch.int64))
    return torch.cat(demos, 0)


def load_demos(
    suite: str = "mt10",
    *,
    num_demos: int = 5,
    task_num_demos: Mapping[str, int] | None = None,
    action_noise: float = 0.0,
    extra_steps: int = 5,
    seed: int = 0,
) -> TensorDict:
    """The cached demonstrations of ``suite`` (recorded with :func:`record_demos` on first use).

    ``task_num_demos`` counts that differ from ``num_demos`` extend the cache name
    (``-reach20``), as they do :class:`envs.bc.BCConfig`'s.

    Examples:
        >>> demos = load_demos("mt10", num_demos=1)  # doctest: +SKIP
        >>> demos["action"].abs().max() <= 1
        tensor(True)
    """
    name = f"{suite}-n{num_demos}{demo_counts_suffix(task_num_demos, num_demos)}-noise{action_noise:g}" \
           f"-extra{extra_steps}-seed{seed}"
    path = cache_path("demos", name)
    if not (path / "done.json").is_file():
        announce(f"building expert demonstrations {name} at {path}")
        demos = record_demos(suite, num_demos=num_demos, task_num_demos=task_num_demos, action_noise=action_noise,
                             extra_steps=extra_steps, seed=seed)
        save_tensors(demos, path / "data")
        with atomic_file(path / "done.json") as tmp:
            tmp.write_text(json.dumps({"suite": suite, "num_demos": num_demos, "steps": len(demos)}))
    return load_tensors(path / "data")
