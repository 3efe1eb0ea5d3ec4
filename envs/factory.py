"""TorchRL environments over MetaWorld v3 tasks, one seeded task variation per episode.

The gymnasium side is :class:`MetaWorldSchedule`: at every reset it moves to the next
``(task, variation_seed, episode)`` of its schedule and plays it on a MetaWorld env of the
task (:func:`task_env`: ``gymnasium.make("Meta-World/MT1", env_name=task)`` without the
benchmark's unused training goals) borrowed from a :class:`TaskEnvPool`. Its
observation is a dict: ``"observation"`` (39-d), ``"task_onehot"`` (one-hot over the
suite's tasks), ``"task_id"`` and ``"episode_index"`` (the schedule entry being played),
so every step written by a collector says which task and episode it belongs to.

:func:`make_env` wraps it with :class:`~torchrl.envs.GymWrapper` and the two fixes of
MetaWorld's wrapping (observation space taken from the env after a reset, the info
float ``success`` read as float32 into ``"success"``), then ``DoubleToFloat``,
TorchRL's ``SuccessReward`` (the reward is the sparse success flag, not MetaWorld's
dense shaping reward), ``StepCounter`` and ``InitTracker``.
"""
from __future__ import annotations

import contextlib
import fcntl
import hashlib
import os
import pickle
import tempfile
from dataclasses import dataclass
from functools import partial
from typing import Any, Sequence

import gymnasium as gym
import metaworld  # also registers the "Meta-World/..." gymnasium ids
import numpy as np
import torch
from torchrl.data import Unbounded
from torchrl.envs import (
    DoubleToFloat,
    GymWrapper,
    InitTracker,
    StepCounter,
    TransformedEnv,
    UnsqueezeTransform,
    default_info_dict_reader,
)
from torchrl.envs.transforms import SuccessReward

from envs.suites import SUITES, suite_tasks

__all__ = [
    "MAX_STEPS",
    "EpisodeSpec",
    "MetaWorldSchedule",
    "ScheduleCursor",
    "TaskEnvPool",
    "make_env",
    "make_schedule_env",
    "sample_variation",
    "variation_seed",
    "suite_of",
    "task_env",
]

#: MetaWorld's own episode cap (``max_path_length``); a longer episode raises inside MetaWorld.
MAX_STEPS = 500


@dataclass(frozen=True)
class EpisodeSpec:
    """One scheduled episode: the task, the seed of its variation and its index in the dataset."""

    task: str
    variation_seed: int
    episode: int


def variation_seed(seed: int, task: str, episode: int) -> int:
    """The variation seed of episode ``episode`` of ``task`` in a collection seeded ``seed``.

    A hash, so that seeds of different tasks, episodes and collections never line up;
    the demonstrations use MetaWorld's own ``MT1(task, seed=0).train_tasks`` instead.

    Examples:
        >>> variation_seed(0, "reach-v3", 0) == variation_seed(0, "reach-v3", 0)
        True
        >>> variation_seed(0, "reach-v3", 0) == variation_seed(0, "reach-v3", 1)
        False
    """
    digest = hashlib.sha256(f"tdqc/{int(seed)}/{task}/{int(episode)}".encode()).digest()
    return int.from_bytes(digest[:4], "little") & 0x7FFFFFFF


def suite_of(task: str) -> str:
    """The first suite that holds ``task``."""
    for suite, tasks in SUITES.items():
        if task in tasks:
            return suite
    known = sorted({t for tasks in SUITES.values() for t in tasks})
    raise ValueError(f"unknown task {task!r}; expected one of {known}")


def sample_variation(raw_env: Any, seed: int) -> Any:
    """A MetaWorld ``Task`` (goal and object placement) drawn with ``seed``.

    The draw is MetaWorld's own reset-time sampling (with its rejection of goals too
    close to the object), run once with a private generator: the env's random state and
    its current task are left as they were, except that the returned task is not set.

    Args:
        raw_env: the unwrapped ``SawyerXYZEnv``.
        seed: the variation seed.
    """
    from metaworld.types import Task

    saved = (raw_env._freeze_rand_vec, raw_env.seeded_rand_vec, raw_env.np_random, raw_env._last_rand_vec)
    saved_called = raw_env._set_task_called
    try:
        raw_env._set_task_called = True
        raw_env._freeze_rand_vec = False
        raw_env.seeded_rand_vec = True
        raw_env.np_random = np.random.default_rng(int(seed))
        raw_env.reset()
        rand_vec = np.array(raw_env._last_rand_vec, dtype=np.float64)
    finally:
        raw_env._freeze_rand_vec, raw_env.seeded_rand_vec, raw_env.np_random, raw_env._last_rand_vec = saved
        raw_env._set_task_called = saved_called
    data = dict(rand_vec=rand_vec, env_cls=type(raw_env), partially_observable=False)
    return Task(env_name=raw_env.__class__.__name__, data=pickle.dumps(data))


def mt1_env(task: str, *, terminate_on_success: bool = True, max_steps: int = MAX_STEPS) -> gym.Env:
    """The env ``gymnasium.make("Meta-World/MT1")`` builds, MT1's 50 training goals included (see :func:`task_env`)."""
    return gym.make("Meta-World/MT1", env_name=task, seed=0, terminate_on_success=terminate_on_success,
                    max_episode_steps=max_steps, disable_env_checker=True)


def task_env(task: str, *, terminate_on_success: bool = True, max_steps: int = MAX_STEPS) -> gym.Env:
    """``gymnasium.make("Meta-World/MT1", env_name=task, seed=0, ...)`` without MT1's 50 training goals.

    MetaWorld's ``MT1`` benchmark, which ``gymnasium.make`` builds first, draws its 50 training
    variations by resetting a second copy of the env 52 times, a cost every collection worker
    would pay for every task it holds. A :class:`MetaWorldSchedule` never plays
    them (it sets its own variation before every episode), so this builds the env with the
    same MetaWorld builder, seed and wrappers as ``gymnasium.make`` (an outer ``TimeLimit`` of
    ``max_steps`` over ``OrderEnforcing`` over MetaWorld's stack), with an empty task list:
    the same episodes for the same variations and actions (``tests/test_envs.py`` checks both).
    Where this MetaWorld has no such builder, it is ``gymnasium.make`` itself.

    Examples:
        >>> env = task_env("reach-v3", max_steps=20)
        >>> type(env).__name__, env.get_wrapper_attr("tasks")
        ('TimeLimit', [])
    """
    build = getattr(metaworld, "_init_each_env", None)
    env_cls = getattr(metaworld, "ALL_V3_ENVIRONMENTS", {}).get(task)
    if build is None or env_cls is None:
        return mt1_env(task, terminate_on_success=terminate_on_success, max_steps=max_steps)
    env = build(env_cls=env_cls, tasks=[], seed=0, terminate_on_success=terminate_on_success, num_tasks=1)
    return gym.wrappers.TimeLimit(gym.wrappers.OrderEnforcing(env), max_steps)


class ScheduleCursor:
    """Which schedule entry a :class:`MetaWorldSchedule` plays at its next reset.

    Private to one env by default: the env plays its schedule in order. With ``shared=True``
    the count lives in a small locked file, and the envs of several worker processes, each
    given the whole schedule and this cursor, split it at run time: every reset takes the
    next entry nobody has taken, so a worker that drew short episodes takes more of them
    instead of idling while another plays a longer share. An episode is a function of its
    entry (task, variation seed) and the actions, not of the worker that plays it.

    A file rather than a ``multiprocessing.Value``: the cursor travels to the workers inside
    their env constructors, which a collector pickles with a pickler that cannot carry shared
    memory. Call :meth:`close` when the collection ends (it removes the file).

    Examples:
        >>> cursor = ScheduleCursor(shared=True)
        >>> [cursor.take() for _ in range(3)]
        [0, 1, 2]
        >>> cursor.close()
    """

    def __init__(self, *, shared: bool = False) -> None:
        self._next = 0
        self.path: str | None = None
        if shared:
            fd, self.path = tempfile.mkstemp(prefix="tdqc-schedule-cursor-")
            os.write(fd, b"0")
            os.close(fd)

    def take(self) -> int:
        """The index of the entry to play next; each index is handed out once."""
        if self.path is None:
            index, self._next = self._next, self._next + 1
            return index
        with open(self.path, "r+b") as file:
            fcntl.flock(file, fcntl.LOCK_EX)  # released when the file closes
            index = int(file.read())
            file.seek(0)
            file.write(str(index + 1).encode())
            file.truncate()
        return index

    def close(self) -> None:
        """Removes a shared cursor's file (its envs must not reset after this)."""
        if self.path is not None:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(self.path)


def _set_variation(env: gym.Env, spec: EpisodeSpec) -> None:
    """Sets ``spec``'s seeded variation on a MetaWorld env of ``spec.task``; the caller resets it."""
    env.unwrapped.set_task(sample_variation(env.unwrapped, spec.variation_seed))


class TaskEnvPool:
    """MetaWorld envs by task (:func:`task_env`), lent to the :class:`MetaWorldSchedule` envs of a process.

    A schedule env borrows an env of its episode's task at every reset and gives it back at
    its next one. The pool starts with one env per task and builds another only when more
    episodes of a task are played at once than it holds, so ``n`` schedule envs in one
    vectorized env (:func:`make_schedule_env` with ``num_envs=n``) need about one env per task,
    not ``n`` (building one takes about 0.2 s). Which env plays an episode does not matter:
    every episode starts with ``set_task`` and a reset, which set MetaWorld's whole state.

    Args:
        tasks (sequence of str): the tasks to hold an env of from the start.

    Keyword Args:
        terminate_on_success (bool), max_steps (int): :func:`task_env`'s.

    Examples:
        >>> pool = TaskEnvPool(["reach-v3"], max_steps=20)
        >>> first = pool.borrow("reach-v3")
        >>> second = pool.borrow("reach-v3")   # the first is out: a second is built
        >>> pool.give_back("reach-v3", first)
        >>> pool.borrow("reach-v3") is first, pool.size("reach-v3")
        (True, 2)
        >>> pool.close()
    """

    def __init__(self, tasks: Sequence[str], *, terminate_on_success: bool = True, max_steps: int = MAX_STEPS) -> None:
        self.terminate_on_success = bool(terminate_on_success)
        self.max_steps = int(max_steps)
        self._free: dict[str, list[gym.Env]] = {}
        self._built: dict[str, list[gym.Env]] = {}
        self._bounds: dict[tuple[str, int], tuple[np.ndarray, np.ndarray]] = {}
        for task in dict.fromkeys(tasks):
            self.give_back(task, self._build(task))

    def _build(self, task: str) -> gym.Env:
        env = task_env(task, terminate_on_success=self.terminate_on_success, max_steps=self.max_steps)
        env.get_wrapper_attr("toggle_sample_tasks_on_reset")(False)
        self._built.setdefault(task, []).append(env)
        return env

    def borrow(self, task: str) -> gym.Env:
        """A free env of ``task`` (built if none is free); the caller sets its variation and resets it."""
        free = self._free.get(task)
        return free.pop() if free else self._build(task)

    def give_back(self, task: str, env: gym.Env) -> None:
        """Returns a borrowed env of ``task``."""
        self._free.setdefault(task, []).append(env)

    def observation_bounds(self, spec: EpisodeSpec) -> tuple[np.ndarray, np.ndarray]:
        """``(low, high)`` of the observation space of ``spec.task``'s env once ``spec``'s variation
        is set and the env reset (MetaWorld's space before that has stale goal bounds); computed
        once per entry, so the schedule envs sharing the pool reset for it once, not each."""
        key = (spec.task, spec.variation_seed)
        if key not in self._bounds:
            env = self.borrow(spec.task)
            _set_variation(env, spec)
            env.reset()
            space = env.unwrapped.sawyer_observation_space
            self._bounds[key] = (space.low.copy(), space.high.copy())
            self.give_back(spec.task, env)
        return self._bounds[key]

    def size(self, task: str) -> int:
        """How many envs of ``task`` the pool has built."""
        return len(self._built.get(task, []))

    def close(self) -> None:
        """Closes every env the pool built (a second call does nothing)."""
        for envs in self._built.values():
            for env in envs:
                env.close()
        self._built, self._free = {}, {}


class MetaWorldSchedule(gym.Env):
    """A gymnasium env that plays a schedule of seeded MetaWorld task variations.

    Args:
        suite (str): the suite whose tasks index ``"task_onehot"`` and ``"task_id"``.
        schedule (sequence of EpisodeSpec): the episodes, in order, one per reset.

    Keyword Args:
        terminate_on_success (bool): end an episode at its first success.
        max_steps (int): episode cap, at most MetaWorld's 500.
        repeat (bool): once the schedule is played, ``True`` plays its last entry again
            with the same index (a fixed-variation env), ``False`` plays it again with
            ``"episode_index"`` = -1 (surplus episodes a collector can drop).
        obs_noise (float): deployment sensor noise: std of Gaussian noise added to every
            observation the env returns (what the policy sees and the dataset stores). 0: none.
        action_noise (float): deployment actuation noise: std of Gaussian noise added to the
            action before MetaWorld executes it (clipped to ``[-1, 1]``). 0: none.
        cursor (ScheduleCursor, optional): which entry each reset plays; a shared one splits
            the schedule between the envs of several processes (see :class:`ScheduleCursor`).
            Defaults to a private cursor: the schedule in order.
        pool (TaskEnvPool, optional): where the MetaWorld envs come from; one pool serves the
            schedule envs of a vectorized env, and is closed with them. Defaults to a pool of its own.

    The noise of an episode is drawn from a generator seeded by its variation seed, so the same
    schedule and actions give the same episodes, noise included.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        suite: str,
        schedule: Sequence[EpisodeSpec],
        *,
        terminate_on_success: bool = True,
        max_steps: int = MAX_STEPS,
        repeat: bool = True,
        obs_noise: float = 0.0,
        action_noise: float = 0.0,
        cursor: ScheduleCursor | None = None,
        pool: TaskEnvPool | None = None,
    ) -> None:
        for name, value in (("obs_noise", obs_noise), ("action_noise", action_noise)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 <= float(value) < np.inf:
                raise ValueError(f"MetaWorldSchedule: {name}={value!r}; expected a finite float >= 0")
        self.obs_noise, self.action_noise = float(obs_noise), float(action_noise)
        self._noise_rng = np.random.default_rng(0)
        self.suite_tasks = suite_tasks(suite)
        self.suite = suite
        self.schedule = list(schedule)
        if not self.schedule:
            raise ValueError("MetaWorldSchedule: the schedule is empty")
        for spec in self.schedule:
            if spec.task not in self.suite_tasks:
                raise ValueError(
                    f"MetaWorldSchedule: unknown task {spec.task!r} for suite {suite!r}; "
                    f"expected one of {list(self.suite_tasks)}"
                )
        self.repeat = repeat
        self.max_steps = int(max_steps)
        tasks = list(dict.fromkeys(spec.task for spec in self.schedule))
        own_pool = pool is None
        self.pool = TaskEnvPool(tasks, terminate_on_success=terminate_on_success, max_steps=self.max_steps) if own_pool else pool
        self.cursor = ScheduleCursor() if cursor is None else cursor
        self._spec = self.schedule[0]  # the entry whose variation is set on the current env
        self.current_task = self.schedule[0].task
        self.current_index = self.schedule[0].episode
        # Fix 1: the observation space the env reports at construction has stale goal
        # bounds; the one after set_task/reset is right. Union over this schedule's tasks.
        bounds = [self.pool.observation_bounds(next(spec for spec in self.schedule if spec.task == task)) for task in tasks]
        lows, highs = [low for low, _ in bounds], [high for _, high in bounds]
        # Held from the first reset on; with a pool of its own, from now (as make_env's users expect)
        self._current: gym.Env | None = self.pool.borrow(self.current_task) if own_pool else None
        n = len(self.suite_tasks)
        self.observation_space = gym.spaces.Dict(
            {
                "observation": gym.spaces.Box(np.min(lows, 0), np.max(highs, 0), dtype=np.float64),
                "task_onehot": gym.spaces.Box(0.0, 1.0, (n,), dtype=np.float32),
                "task_id": gym.spaces.Box(0, n - 1, (), dtype=np.int64),
                "episode_index": gym.spaces.Box(-1, np.iinfo(np.int64).max, (), dtype=np.int64),
            }
        )
        self.action_space = gym.spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)

    @property
    def current(self) -> gym.Env:
        """The gymnasium MetaWorld env of the episode being played."""
        if self._current is None:
            raise RuntimeError("MetaWorldSchedule.current: no episode yet (call reset first)")
        return self._current

    def _observe(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        obs = np.asarray(obs, dtype=np.float64)
        if self.obs_noise > 0:
            obs = obs + self._noise_rng.normal(0.0, self.obs_noise, size=obs.shape)
        return self.observation_dict(obs)

    def observation_dict(self, obs: np.ndarray) -> dict[str, np.ndarray]:
        """The dict observation for a raw 39-d MetaWorld observation of the current episode."""
        task_id = self.suite_tasks.index(self.current_task)
        onehot = np.zeros(len(self.suite_tasks), dtype=np.float32)
        onehot[task_id] = 1.0
        return {
            "observation": np.asarray(obs, dtype=np.float64),
            "task_onehot": onehot,
            "task_id": np.array(task_id, dtype=np.int64),
            "episode_index": np.array(self.current_index, dtype=np.int64),
        }

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        # ``seed`` is ignored on purpose: the variation is the schedule's, not the caller's.
        index = self.cursor.take()
        if index < len(self.schedule):
            self._spec = spec = self.schedule[index]
            if self._current is not None:
                self.pool.give_back(self.current_task, self._current)
            self.current_task, self.current_index = spec.task, spec.episode
            self._current = self.pool.borrow(spec.task)
            _set_variation(self._current, spec)
        else:  # the last variation stays set (MetaWorld freezes it): play it again
            if self._current is None:  # an env that never played an entry: its schedule's first variation
                self._current = self.pool.borrow(self.current_task)
                _set_variation(self._current, self._spec)
            self.current_index = self._spec.episode if self.repeat else -1
        # the noise stream is the episode's own (seeded by its variation): a replay replays its noise
        self._noise_rng = np.random.default_rng([int(self._spec.variation_seed), 0x6E6F697365])
        obs, _ = self.current.reset()
        return self._observe(obs), {"success": np.zeros(1, dtype=np.float32)}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if self.action_noise > 0:
            action = np.clip(action + self._noise_rng.normal(0.0, self.action_noise, size=action.shape), -1.0, 1.0)
        obs, reward, terminated, truncated, info = self.current.step(action)
        # Fix 2: MetaWorld's success is a Python float; TorchRL's info reader needs a typed array.
        info = {"success": np.array([info["success"]], dtype=np.float32)}
        return self._observe(obs), float(reward), bool(terminated), bool(truncated), info

    def close(self) -> None:
        self.pool.close()  # a shared pool's envs too: the envs sharing it close together


def make_schedule_env(
    suite: str,
    schedule: Sequence[EpisodeSpec],
    *,
    terminate_on_success: bool = True,
    max_steps: int = MAX_STEPS,
    repeat: bool = False,
    obs_noise: float = 0.0,
    action_noise: float = 0.0,
    cursor: ScheduleCursor | None = None,
    num_envs: int = 1,
) -> TransformedEnv:
    """A TorchRL env playing ``schedule`` (see :class:`MetaWorldSchedule`), one episode per reset.

    ``obs_noise`` and ``action_noise`` are the deployment noise of :class:`MetaWorldSchedule`;
    ``cursor`` (a shared :class:`ScheduleCursor`) splits the schedule between several envs.

    With ``num_envs > 1`` the env is batched, ``[num_envs]``: a gymnasium ``SyncVectorEnv`` of
    ``num_envs`` schedule envs in this process, which share the cursor (each reset takes the
    next entry, so together they play the schedule once) and one :class:`TaskEnvPool`, under
    one ``GymWrapper`` and one set of transforms. MetaWorld still steps each env in turn; what
    is shared is TorchRL's per-step work (the wrapper, the transforms, the collector, the
    policy call), which costs as much as MetaWorld's own step for a single env. The vector
    env's auto-reset is off, so TorchRL resets each finished env itself (``"_reset"``), as a
    collector does.

    Returns:
        a :class:`~torchrl.envs.TransformedEnv` with entries ``"observation"`` ``[39]`` float32,
        ``"task_onehot"`` ``[n_tasks]``, ``"task_id"`` ``[1]``, ``"episode_index"`` ``[1]``,
        ``"step_count"`` ``[1]``, ``"is_init"`` ``[1]``, ``("next", "success")`` ``[1]`` and
        ``("next", "reward")`` ``[1]`` = the success flag (``SuccessReward``), each with a
        leading ``[num_envs]`` when ``num_envs > 1``. With ``terminate_on_success`` the
        episode ends at its first success, so the reward is 0 on every step but the last,
        where it is the episode's label: the dataset contract's terminal reward.

    Examples:
        >>> env = make_schedule_env("mt10", [EpisodeSpec("reach-v3", 1, 0), EpisodeSpec("push-v3", 2, 1)],
        ...                         max_steps=5)
        >>> [int(env.rollout(5)["episode_index"][0]) for _ in range(3)]
        [0, 1, -1]
        >>> batched = make_schedule_env("mt10", [EpisodeSpec("reach-v3", 1, 0), EpisodeSpec("push-v3", 2, 1)],
        ...                             max_steps=5, num_envs=2)
        >>> batched.batch_size, batched.reset()["episode_index"].tolist()
        (torch.Size([2]), [[0], [1]])
    """
    if not isinstance(max_steps, int) or not 1 <= max_steps <= MAX_STEPS:
        raise ValueError(f"make_env: max_steps={max_steps!r}; expected an int in [1, {MAX_STEPS}]")
    if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
        raise ValueError(f"make_schedule_env: num_envs={num_envs!r}; expected a positive int")
    settings = dict(
        terminate_on_success=terminate_on_success, max_steps=max_steps, repeat=repeat, obs_noise=obs_noise,
        action_noise=action_noise,
    )
    if num_envs == 1:
        gym_env = MetaWorldSchedule(suite, schedule, cursor=cursor, **settings)
        success_shape: tuple[int, ...] = (1,)
    else:
        cursor = ScheduleCursor() if cursor is None else cursor
        tasks = [spec.task for spec in schedule]
        pool = TaskEnvPool(tasks, terminate_on_success=terminate_on_success, max_steps=max_steps)
        make_one = partial(MetaWorldSchedule, suite, schedule, cursor=cursor, pool=pool, **settings)
        gym_env = gym.vector.SyncVectorEnv(
            [make_one] * num_envs, autoreset_mode=gym.vector.AutoresetMode.DISABLED
        )
        success_shape = (num_envs, 1)
    base = GymWrapper(gym_env, device="cpu")
    base.set_info_dict_reader(
        default_info_dict_reader(["success"], spec={"success": Unbounded(shape=success_shape, dtype=torch.float32)})
    )
    env = TransformedEnv(base, DoubleToFloat(in_keys=["observation"]))
    if num_envs > 1:
        # GymWrapper gives a single env's scalar entries a [1] dim; the vector env's come as [num_envs]
        env.append_transform(UnsqueezeTransform(-1, in_keys=["task_id", "episode_index"]))
    # StepCounter before InitTracker: both write on reset, neither reads the other.
    return env.append_transform(SuccessReward(success_key="success", reward_key="reward")).append_transform(
        StepCounter(max_steps=max_steps)
    ).append_transform(InitTracker())


def make_env(
    task: str,
    variation_seed: int,
    *,
    suite: str | None = None,
    terminate_on_success: bool = True,
    max_steps: int = MAX_STEPS,
) -> TransformedEnv:
    """A TorchRL env of one MetaWorld task in one seeded variation.

    Every reset gives the same variation and the same initial state: the same
    ``(task, variation_seed)`` always gives the same episode under the same actions.

    Args:
        task (str): a MetaWorld v3 task name of ``suite``, e.g. ``"reach-v3"``.
        variation_seed (int): the seed of the task variation (goal and object placement).

    Keyword Args:
        suite (str, optional): the suite indexing ``"task_onehot"``; defaults to the first
            suite that holds ``task`` (``"mt10"`` for the MT10 tasks).
        terminate_on_success (bool): end an episode at its first success. Defaults to ``True``.
        max_steps (int): episode cap (truncation), at most 500. Defaults to 500.

    Examples:
        >>> from torchrl.envs.utils import check_env_specs
        >>> env = make_env("reach-v3", 3, max_steps=20)
        >>> check_env_specs(env)
        >>> td = env.rollout(5)
        >>> td["observation"].shape, td["task_onehot"].shape, td["next", "success"].dtype
        (torch.Size([5, 39]), torch.Size([5, 10]), torch.float32)
    """
    if not isinstance(task, str):
        raise TypeError(f"make_env: task must be a str, got {type(task).__name__}")
    if suite is None:
        suite = suite_of(task)
    elif task not in suite_tasks(suite):
        raise ValueError(f"make_env: unknown task {task!r} for suite {suite!r}; expected one of {list(suite_tasks(suite))}")
    if isinstance(variation_seed, bool) or not isinstance(variation_seed, (int, np.integer)) or variation_seed < 0:
        raise ValueError(f"make_env: variation_seed={variation_seed!r}; expected a non-negative int")
    return make_schedule_env(
        suite,
        [EpisodeSpec(task, int(variation_seed), 0)],
        terminate_on_success=terminate_on_success,
        max_steps=max_steps,
        repeat=True,
    )
