"""Labelled rollouts of a policy on a task suite, collected by a TorchRL collector.

Every episode is one seeded task variation: episode ``i`` of task ``k`` plays
``variation_seed(seed, task, i)``, a hash that never coincides with the demonstrations'
variations. Episodes are played by a :class:`~torchrl.collectors.MultiSyncCollector`
over worker processes, each stepping a batch of :class:`~envs.factory.MetaWorldSchedule`
envs (``make_schedule_env(num_envs=...)``) that hold the whole plan and take the next
unplayed episode at every reset (one shared :class:`~envs.factory.ScheduleCursor`);
every step carries its ``"episode_index"``, so the episodes are put back in plan order
whatever the interleaving. The policy acts on each env of a batch as if alone
(``TokenPolicy.batch_invariant``), so with a greedy policy the dataset is a function of
the seed alone, whatever the numbers of workers and envs.

:func:`collect_dataset` writes finished episodes in atomic shards beside the output;
an interrupted collection resumes by skipping the shards' episodes, and the final
dataset (``torchrl_tdqc.data.save_dataset``) is the same as an uninterrupted run's.
With a ``launcher`` (:mod:`torchrl_tdqc.experiment.launchers`: a local pool or a Ray cluster) the
plan is cut into shard-sized chunks, each a job that plays its chunk in its worker
(``collect_episodes(num_workers=0)``); the driver writes each chunk's shard as it arrives,
and the same resume and plan-order build make the same dataset bit for bit.
"""
from __future__ import annotations

import contextlib
import copy
import json
import shutil
import sys
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data.vla import validate_vla_tensordict
from torchrl.envs.utils import ExplorationType
from tqdm.auto import tqdm

from torchrl_tdqc.data import atomic_file, build_dataset, load_tensors, save_dataset, save_tensors, segment_bounds
from torchrl_tdqc.data.storage import check_name_fits, read_json
from envs.factory import MAX_STEPS, EpisodeSpec, ScheduleCursor, make_schedule_env, variation_seed
from envs.policy import TokenPolicy
from envs.suites import suite_tasks

if TYPE_CHECKING:
    from torchrl_tdqc.experiment.launchers import Launcher

__all__ = ["ENVS_PER_WORKER", "episode_plan", "collect_episodes", "collect_dataset", "success_table", "check_vla_schema"]

# Entries of a collector's output that the dataset does not keep: the state-level done
# flags (always False at an observation), the collector's bookkeeping and the VLA's full
# logits (num_bins floats per action dimension and step; the top-k probabilities,
# entropies and chosen-token probabilities summarise them for the predictors).
_DROP = ("done", "terminated", "truncated", "collector", ("vla_action", "logits"))

#: Envs a collection worker steps as one batch (:func:`collect_episodes`). Measured by
#: ``benchmarks/bench_collection.py`` on mt10: 16 gained nothing over 8 (more start-up, a longer tail).
ENVS_PER_WORKER = 8


def check_vla_schema(episode: TensorDictBase, where: str) -> None:
    """Checks a collected episode against TorchRL's VLA schema, as far as it applies.

    MetaWorld gives a flat state (``"observation"`` ``[39]``) and no camera image, and
    names its task by a one-hot (``"task_onehot"``) rather than a language instruction:
    the schema's perception check reads the state at ``"observation"`` and no
    instruction is required. The action must be present and finite.
    """
    issues = validate_vla_tensordict(
        episode, state_key="observation", require_instruction=False, raise_on_error=False
    )
    if issues:
        raise ValueError(f"{where}: the collected episode does not follow the VLA schema: {'; '.join(issues)}")


def episode_plan(suite: str, tasks: Sequence[str] | None, num_episodes: int, seed: int) -> list[EpisodeSpec]:
    """The episodes of a collection: ``num_episodes`` per task, ids ``k * num_episodes + i``.

    The plan interleaves tasks (episode 0 of every task, then episode 1, ...): the
    collection's workers take it in that order.

    Examples:
        >>> plan = episode_plan("mt10", ["reach-v3", "push-v3"], 2, seed=0)
        >>> [(p.task, p.episode) for p in plan]
        [('reach-v3', 0), ('push-v3', 2), ('reach-v3', 1), ('push-v3', 3)]
    """
    all_tasks = suite_tasks(suite)
    tasks = list(all_tasks if tasks is None else tasks)
    if not tasks:
        raise ValueError("episode_plan: no tasks")
    for task in tasks:
        if task not in all_tasks:
            raise ValueError(f"episode_plan: unknown task {task!r} for suite {suite!r}; expected one of {list(all_tasks)}")
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"episode_plan: repeated tasks in {tasks}")
    if isinstance(num_episodes, bool) or not isinstance(num_episodes, int) or num_episodes < 1:
        raise ValueError(f"episode_plan: num_episodes={num_episodes!r}; expected a positive int")
    return [
        EpisodeSpec(task, variation_seed(seed, task, i), k * num_episodes + i)
        for i in range(num_episodes)
        for k, task in enumerate(tasks)
    ]


def _episode_pieces(steps: TensorDictBase) -> list[TensorDictBase]:
    """Cuts one worker's consecutive steps at every ``is_init``."""
    first, length = segment_bounds(steps.get("is_init"))
    return [steps[a : a + n] for a, n in zip(first.tolist(), length.tolist())]


def collect_episodes(
    policy: TokenPolicy,
    plan: Sequence[EpisodeSpec],
    *,
    suite: str,
    max_steps: int = MAX_STEPS,
    terminate_on_success: bool = True,
    num_workers: int = 2,
    envs_per_worker: int | None = None,
    frames_per_batch: int = 500,
    exploration_type: ExplorationType = ExplorationType.DETERMINISTIC,
    obs_noise: float = 0.0,
    action_noise: float = 0.0,
) -> Iterator[TensorDict]:
    """Plays ``plan`` with ``policy`` and yields each finished episode ``[T]`` as it ends.

    Episodes come in completion order; each carries ``"episode_index"`` (its plan id),
    ``"task_id"``, the policy's outputs and ``("next", "success")``.

    Keyword Args:
        suite (str): the suite indexing ``"task_onehot"``.
        max_steps (int): episode cap.
        terminate_on_success (bool): end episodes at their first success.
        num_workers (int): collector worker processes; 0 plays in this process (one TorchRL
            :class:`~torchrl.collectors.Collector`, no process of its own: what a launcher's job
            does, inside a pool worker that may not start processes). The episodes are the same.
        envs_per_worker (int, optional): envs each worker steps as one batch
            (``make_schedule_env``'s ``num_envs``): TorchRL's per-step work is shared by the
            batch (``benchmarks/bench_collection.py`` measures it). The episodes do not
            depend on it: the policy acts ``batch_invariant`` (each row as if alone) and every
            episode is a function of its plan entry. It needs a policy with a
            ``batch_invariant`` attribute (:class:`~envs.policy.TokenPolicy`); others act
            one env at a time. Defaults to ``ENVS_PER_WORKER`` (8) for such a policy, else 1.
        frames_per_batch (int): frames per collector batch, all workers together (rounded
            up to a multiple of ``num_workers * envs_per_worker``).
        exploration_type (ExplorationType): the policy's readout in the collector.
            Defaults to ``DETERMINISTIC`` (greedy token VLAs; a collector's own default is
            ``RANDOM``, which samples).
        obs_noise, action_noise (float): deployment noise (see :class:`envs.factory.MetaWorldSchedule`).
    """
    plan = list(plan)
    batchable = hasattr(policy, "batch_invariant")
    if envs_per_worker is None:
        envs_per_worker = ENVS_PER_WORKER if batchable else 1
    if isinstance(envs_per_worker, bool) or not isinstance(envs_per_worker, int) or envs_per_worker < 1:
        raise ValueError(f"collect_episodes: envs_per_worker={envs_per_worker!r}; expected a positive int")
    if envs_per_worker > 1 and not batchable:
        raise ValueError(
            f"collect_episodes: envs_per_worker={envs_per_worker} needs a policy that acts on each row of a batch "
            f"as if alone (a batch_invariant attribute, as envs.policy.TokenPolicy has); {type(policy).__name__} "
            "has none: use envs_per_worker=1"
        )
    if isinstance(num_workers, bool) or not isinstance(num_workers, int) or num_workers < 0:
        raise ValueError(f"collect_episodes: num_workers={num_workers!r}; expected an int >= 0 (0: in this process)")
    if not plan:
        return
    in_process = num_workers == 0
    num_workers = max(1, min(num_workers, len(plan)))
    envs_per_worker = max(1, min(envs_per_worker, -(-len(plan) // num_workers)))
    streams = num_workers * envs_per_worker  # the (worker, env) rows, each a run of whole episodes
    if envs_per_worker > 1 and not policy.batch_invariant:
        # the caller's policy is left as it is: a shallow copy (same parameters) acts row by row
        policy = copy.copy(policy)
        policy.batch_invariant = True
    # Every worker holds the whole plan and takes its next episode from one shared cursor when
    # it resets, so the workers finish together: with fixed shares (every num_workers-th
    # episode) one worker can draw far more steps than the other and then run alone.
    cursor = ScheduleCursor(shared=not in_process)
    env_fn = partial(
        make_schedule_env, suite, plan, max_steps=max_steps, terminate_on_success=terminate_on_success, repeat=False,
        obs_noise=obs_noise, action_noise=action_noise, cursor=cursor, num_envs=envs_per_worker,
    )
    env_fns = [env_fn] * num_workers
    wanted = {spec.episode for spec in plan}
    past_plan = [False] * streams  # the row has played a surplus episode: the plan is all taken
    pending: list[list[TensorDictBase]] = [[] for _ in range(streams)]
    collector = None
    try:
        common = dict(
            frames_per_batch=-(-max(frames_per_batch, streams) // streams) * streams,
            total_frames=-1,
            split_trajs=False,
            exploration_type=exploration_type,
            # env and policy both run on the CPU: naming the device stops the collector from casting
            # every step's data to the env's device and back (two TensorDict copies a step), with the
            # same data
            device="cpu",
        )
        if in_process:
            # the same env and policy as one worker's, stepped here: the same episodes
            collector = Collector(env_fn(), policy, **common)
        else:
            collector = MultiSyncCollector(env_fns, policy, cat_results="stack", num_threads=1, **common)
        for batch in _batches(collector):
            batch = batch.reshape(streams, -1)
            for w in range(streams):
                for piece in _episode_pieces(batch[w]):
                    if bool(piece.get("is_init")[0]) and pending[w]:
                        pending[w] = []  # an unfinished episode (impossible with reset_when_done): dropped
                    pending[w].append(piece)
                    if not bool(piece.get(("next", "done"))[-1]):
                        continue
                    episode = torch.cat(pending[w], 0) if len(pending[w]) > 1 else pending[w][0]
                    pending[w] = []
                    index = int(episode.get("episode_index")[0])
                    if index < 0:
                        # a row plays surplus episodes only once every entry is taken and its
                        # own are done: all rows there with episodes missing means a reset
                        # took an entry that was never played
                        past_plan[w] = True
                        if all(past_plan) and wanted:
                            raise RuntimeError(
                                f"collect_episodes: every env ran past the plan with episodes {sorted(wanted)} "
                                "unplayed (an unexpected env reset skipped them)"
                            )
                    if index in wanted:
                        wanted.discard(index)
                        episode = episode.exclude(*_DROP).clone()
                        check_vla_schema(episode, "collect_episodes")
                        yield episode
            if not wanted:
                break
    finally:
        if collector is not None:
            _shutdown(collector)
        cursor.close()


def _batches(collector: MultiSyncCollector) -> Iterator[TensorDictBase]:
    """The collector's batches; a failed worker ends them with torchrl's "At least one process failed".

    On a failed worker torchrl terminates the others and closes them 0.1 s later; a worker that
    has not exited by then (a busy machine) makes ``Process.close`` raise "Cannot close a process
    while it is still running", which hides which worker failed and why. That error is turned back
    into the failure it interrupted; :func:`_shutdown` then stops the straggler.
    """
    iterator = iter(collector)
    while True:
        try:
            batch = next(iterator)
        except StopIteration:
            return
        except ValueError as err:
            if "Cannot close a process while it is still running" not in str(err):
                raise
            failed = [f"worker {i} (exit code {proc.exitcode})" for i, proc in enumerate(collector.procs)
                      if not proc._closed and proc.exitcode not in (None, 0)]
            raise RuntimeError(f"At least one process failed: {', '.join(failed) or 'a worker'}. "
                               "Check for more infos in the log.") from err
        yield batch


def _shutdown(collector: MultiSyncCollector) -> None:
    """Stops the workers (bounded) and the collector's weight-sync queues now.

    After Ctrl-C the traceback keeps the collector alive until interpreter exit, where its
    weight-sync schemes' ``__del__`` starts a queue feeder thread and hangs (>60 s); shutting
    them down here, while the interpreter runs, makes Ctrl-C stop within seconds.
    """
    threads = torch.get_num_threads()
    collector.shutdown(timeout=2.0, raise_on_error=False)
    # torchrl's shutdown raises the thread count by the workers'; a process that builds its
    # dataset before training would then train (and round) differently from one that loads it
    torch.set_num_threads(threads)
    for scheme in (getattr(collector, "_weight_sync_schemes", None) or {}).values():
        with contextlib.suppress(Exception):
            scheme.shutdown()


def _stamp(suite, tasks, num_episodes, seed, max_steps, terminate_on_success, policy_hash, deployment) -> dict[str, Any]:
    return dict(
        suite=suite,
        tasks=list(tasks),
        num_episodes=num_episodes,
        seed=seed,
        max_steps=max_steps,
        terminate_on_success=terminate_on_success,
        policy_hash=policy_hash,
        deployment=dict(deployment),
    )


def _read_shards(partial_dir: Path) -> list[TensorDict]:
    """The episodes of every shard, each shard verified against its manifest first."""
    episodes = []
    for shard in sorted(partial_dir.glob("shard-*")):
        try:
            td = load_tensors(shard, writable=True)
        except ValueError as err:
            raise ValueError(
                f"collect_dataset: shard {shard} is damaged ({err}); delete that shard folder and rerun to "
                "collect its episodes again"
            ) from None
        if "episode_index" not in td.keys() or td.batch_dims != 1:
            raise ValueError(f"collect_dataset: shard {shard} has no flat 'episode_index'; delete it and rerun")
        ids = td.get("episode_index").reshape(-1)
        for episode in torch.unique_consecutive(ids).tolist():
            episodes.append(td[ids == episode])
    return episodes


@dataclass(frozen=True)
class _Chunk:
    """One launcher job of :func:`collect_dataset`: play ``plan`` (a shard's worth of episodes) with ``policy``."""

    policy: Any
    plan: tuple[EpisodeSpec, ...]
    suite: str
    max_steps: int
    terminate_on_success: bool
    envs_per_worker: int | None
    frames_per_batch: int
    obs_noise: float
    action_noise: float

    @property
    def label(self) -> str:  # the launchers' bar names a job by its label
        return f"episodes {self.plan[0].episode}..{self.plan[-1].episode}"


def _play_chunk(chunk: _Chunk) -> list[TensorDict]:
    """A chunk's episodes in plan order, played in this process on one thread (as a collector worker runs)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        episodes = list(collect_episodes(
            chunk.policy, chunk.plan, suite=chunk.suite, max_steps=chunk.max_steps,
            terminate_on_success=chunk.terminate_on_success, num_workers=0, envs_per_worker=chunk.envs_per_worker,
            frames_per_batch=chunk.frames_per_batch, obs_noise=chunk.obs_noise, action_noise=chunk.action_noise,
        ))
    finally:
        torch.set_num_threads(threads)
    return sorted(episodes, key=lambda ep: int(ep.get("episode_index")[0]))


def _launched_episodes(
    launcher: Launcher, policy: Any, todo: Sequence[EpisodeSpec], *, shard_size: int, max_new_episodes: int | None,
    **play: Any,
) -> tuple[Iterator[list[TensorDict]], bool]:
    """The launcher's chunks of ``todo`` (each a list of episodes) as they finish, and whether some were held back.

    Only the chunks ``max_new_episodes`` needs are sent: a pool runs what it is given to the
    end, so a stop after the first shards would leave the others running.
    """
    chunks = [tuple(todo[i : i + shard_size]) for i in range(0, len(todo), shard_size)]
    held_back = False
    if max_new_episodes is not None:
        wanted = max(1, -(-max_new_episodes // shard_size))
        held_back = wanted < len(chunks)
        chunks = chunks[:wanted]
    jobs = [_Chunk(policy, chunk, **play) for chunk in chunks]
    return (episodes for _, episodes in launcher.imap_unordered(_play_chunk, jobs)), held_back


def collect_dataset(
    policy: TokenPolicy,
    path: str | Path,
    *,
    suite: str = "mt10",
    tasks: Sequence[str] | None = None,
    num_episodes: int = 50,
    seed: int = 0,
    max_steps: int = MAX_STEPS,
    terminate_on_success: bool = True,
    num_workers: int = 2,
    envs_per_worker: int | None = None,
    frames_per_batch: int = 500,
    shard_size: int = 10,
    policy_hash: str = "",
    metadata: dict[str, Any] | None = None,
    max_new_episodes: int | None = None,
    progress: bool = True,
    obs_noise: float = 0.0,
    action_noise: float = 0.0,
    launcher: Launcher | None = None,
) -> Path | None:
    """Collects ``num_episodes`` labelled episodes per task and saves them as a dataset.

    Finished episodes go to atomic shards in ``<path>.partial/``; a second call with the
    same arguments skips the episodes already there. When all are in, the dataset is
    built in plan order (episode ids ``k * num_episodes + i``), saved with
    :func:`torchrl_tdqc.data.save_dataset` and the shards are removed.

    Args:
        policy: the acting policy (greedy for a seed-determined dataset).
        path: the dataset folder.

    Keyword Args:
        suite, tasks, num_episodes, seed: the plan (see :func:`episode_plan`).
        max_steps, terminate_on_success: the env (see :func:`envs.factory.make_env`).
        num_workers, envs_per_worker, frames_per_batch: the collector (see :func:`collect_episodes`;
            the dataset does not depend on them).
        shard_size (int): episodes per shard (the most an interruption can lose).
        policy_hash (str): the policy checkpoint's hash, checked on resume and stored.
        metadata (dict, optional): extra metadata stored with the dataset.
        max_new_episodes (int, optional): stop after saving about this many new episodes
            (rounded up to whole shards), leaving the collection resumable; ``None`` runs to the end.
        progress (bool): show a tqdm bar with episodes and success rate.
        obs_noise, action_noise (float): deployment noise (see :class:`envs.factory.MetaWorldSchedule`),
            recorded in the metadata under ``"deployment"``.
        launcher (Launcher, optional): where the episodes are played. ``None`` (the default): a
            ``num_workers``-process TorchRL collector here. A :mod:`torchrl_tdqc.experiment.launchers` launcher
            (``RayLauncher`` for a Ray cluster, ``LocalLauncher`` for a local pool): each chunk of
            ``shard_size`` episodes is a job that plays it in its worker (one thread,
            ``envs_per_worker`` envs; ``num_workers`` is unused), and each chunk's shard is written
            as it arrives. The dataset is the same either way; only ``"command"`` in the metadata differs.
            The policy travels with every job (pickled), and the caller starts and closes the launcher.

    Returns:
        the dataset folder, or ``None`` if the collection stopped at ``max_new_episodes``.

    Examples:
        >>> from envs.policy import TokenPolicy
        >>> from torchrl_tdqc.data import load_dataset
        >>> policy = TokenPolicy(num_tasks=10)
        >>> path = collect_dataset(policy, "/tmp/tdqc-demo", tasks=["reach-v3"], num_episodes=2,
        ...                        max_steps=20, progress=False)  # doctest: +SKIP
        >>> td, meta = load_dataset(path)  # doctest: +SKIP
        >>> meta["num_episodes"], td["token_probs"].shape[1:]  # doctest: +SKIP
        (2, torch.Size([4, 10]))
        >>> from torchrl_tdqc.experiment.launchers import RayLauncher
        >>> ray_launcher = RayLauncher(num_cpus=2)  # doctest: +SKIP
        >>> collect_dataset(policy, "/tmp/tdqc-demo-ray", tasks=["reach-v3"], num_episodes=2, max_steps=20,
        ...                 shard_size=1, launcher=ray_launcher)  # doctest: +SKIP
        >>> ray_launcher.close()  # doctest: +SKIP
    """
    tasks = list(suite_tasks(suite) if tasks is None else tasks)
    plan = episode_plan(suite, tasks, num_episodes, seed)
    if shard_size < 1:
        raise ValueError(f"collect_dataset: shard_size={shard_size}; expected >= 1")
    if launcher is not None and not callable(getattr(launcher, "imap_unordered", None)):
        # refused before the partial folder is made: nothing to clean up after a wrong argument
        raise TypeError(
            f"collect_dataset: launcher={launcher!r} has no imap_unordered(fn, jobs); pass a "
            "torchrl_tdqc.experiment.launchers launcher (LocalLauncher, RayLauncher, make_launcher) or None"
        )
    path = Path(path)
    check_name_fits(path, suffixes=(".partial",), what="collect_dataset: dataset")
    partial_dir = path.parent / f"{path.name}.partial"
    deployment = dict(obs_noise=float(obs_noise), action_noise=float(action_noise))
    stamp = _stamp(suite, tasks, num_episodes, seed, max_steps, terminate_on_success, policy_hash, deployment)
    partial_dir.mkdir(parents=True, exist_ok=True)
    stamp_file = partial_dir / "collection.json"
    if stamp_file.is_file():
        previous = read_json(stamp_file)
        previous.setdefault("deployment", dict(obs_noise=0.0, action_noise=0.0))  # stamps from before the knob
        if previous != stamp:
            diff = {k: (previous.get(k), v) for k, v in stamp.items() if previous.get(k) != v}
            raise ValueError(
                f"collect_dataset: {partial_dir} holds a different collection (stored vs asked: {diff}); "
                "delete it or choose another path"
            )
    else:
        with atomic_file(stamp_file) as tmp:
            tmp.write_text(json.dumps(stamp, indent=2))

    done = _read_shards(partial_dir)
    done_ids = {int(ep.get("episode_index")[0]) for ep in done}
    todo = [spec for spec in plan if spec.episode not in done_ids]
    successes = sum(float(ep.get(("next", "success"))[-1]) for ep in done)
    bar = tqdm(total=len(plan), initial=len(done), desc=f"collect {suite}", unit="ep", disable=not progress)
    bar.set_postfix(success=f"{successes / max(len(done), 1):.2f}")
    buffer: list[TensorDict] = []
    shard_id = len(list(partial_dir.glob("shard-*")))
    new = 0

    def flush() -> None:
        nonlocal shard_id, buffer
        if buffer:
            save_tensors(torch.cat(buffer, 0), partial_dir / f"shard-{shard_id:05d}")
            shard_id += 1
            done.extend(buffer)
            buffer = []

    stopped = False
    if todo and launcher is not None:
        chunks, stopped = _launched_episodes(
            launcher, policy, todo, shard_size=shard_size, max_new_episodes=max_new_episodes, suite=suite,
            max_steps=max_steps, terminate_on_success=terminate_on_success, envs_per_worker=envs_per_worker,
            frames_per_batch=frames_per_batch, **deployment,
        )
        bar.set_description(f"collect {suite} on {getattr(launcher, 'name', type(launcher).__name__)}")
        # one shard per chunk, written as it arrives: an interruption loses only the chunks in flight
        for chunk in chunks:
            buffer = chunk
            successes += sum(float(ep.get(("next", "success"))[-1]) for ep in chunk)
            flush()
            bar.update(len(chunk))
            bar.set_postfix(success=f"{successes / max(len(done), 1):.2f}")
    elif todo:
        episodes = collect_episodes(
            policy,
            todo,
            suite=suite,
            max_steps=max_steps,
            terminate_on_success=terminate_on_success,
            num_workers=num_workers,
            envs_per_worker=envs_per_worker,
            frames_per_batch=frames_per_batch,
            **deployment,
        )
        # closed on every way out, an error included: the generator's finally stops the workers
        # now. Left to the traceback that holds it, the collector lived until interpreter exit,
        # where its shutdown hung (a full disk in flush() printed its error and never exited).
        with contextlib.closing(episodes):
            for episode in episodes:
                buffer.append(episode)
                new += 1
                successes += float(episode.get(("next", "success"))[-1])
                bar.update(1)
                bar.set_postfix(success=f"{successes / (len(done) + len(buffer)):.2f}")
                if len(buffer) >= shard_size:
                    flush()
                    if max_new_episodes is not None and new >= max_new_episodes:
                        stopped = True
                        break
        flush()
    bar.close()
    if stopped:
        return None

    done.sort(key=lambda ep: int(ep.get("episode_index")[0]))
    ids = [int(ep.get("episode_index")[0]) for ep in done]
    if ids != [spec.episode for spec in sorted(plan, key=lambda s: s.episode)]:
        raise RuntimeError(f"collect_dataset: episodes {sorted(set(range(len(plan))) - set(ids))} are missing")
    labels = [float(ep.get(("next", "success"))[-1]) for ep in done]
    dataset = build_dataset(done, labels=labels)
    if terminate_on_success:
        # The env's SuccessReward pays the success flag at every step; ending at the first
        # success makes that the contract's terminal reward exactly (without it, a later
        # success would be paid again, so the contract's reward is written by build_dataset).
        env_reward = torch.cat([ep.get(("next", "reward")) for ep in done], 0)
        if not torch.equal(env_reward.to(torch.float32), dataset.get(("next", "reward"))):
            raise RuntimeError(
                f"collect_dataset: the env's SuccessReward differs from the label-at-the-end reward in {partial_dir} "
                "(shards from an older collection?); delete the folder and collect again"
            )
    by_id = {spec.episode: spec for spec in plan}
    meta = dict(stamp)
    # The contract: "task_id" indexes metadata["tasks"]. Ids are suite indices (the policy's
    # task one-hot), so "tasks" is the whole suite and "collected_tasks" the ones played.
    meta.update(tasks=list(suite_tasks(suite)), collected_tasks=list(tasks))
    meta.update(
        episodes=[
            dict(episode=i, task=by_id[i].task, variation_seed=by_id[i].variation_seed, index_in_task=i % num_episodes)
            for i in ids
        ],
        policy=dict(policy.config),
        command=" ".join(sys.argv),
        **(metadata or {}),
    )
    save_dataset(dataset, path, meta)
    shutil.rmtree(partial_dir, ignore_errors=True)
    return path


def success_table(
    policy: TokenPolicy,
    *,
    suite: str = "mt10",
    tasks: Sequence[str] | None = None,
    num_episodes: int = 20,
    seed: int = 1000,
    max_steps: int = MAX_STEPS,
    num_workers: int = 2,
    progress: bool = True,
    obs_noise: float = 0.0,
    action_noise: float = 0.0,
) -> dict[str, float]:
    """Success rate per task over ``num_episodes`` seeded variations (nothing is saved).

    ``obs_noise`` and ``action_noise`` are the deployment noise of :func:`collect_dataset`.

    Returns:
        ``{task: success rate}`` in the suite's order, plus ``"overall"``.
    """
    tasks = list(suite_tasks(suite) if tasks is None else tasks)
    plan = episode_plan(suite, tasks, num_episodes, seed)
    wins = {task: 0.0 for task in tasks}
    by_id = {spec.episode: spec.task for spec in plan}
    bar = tqdm(total=len(plan), desc=f"evaluate {suite}", unit="ep", disable=not progress)
    for episode in collect_episodes(policy, plan, suite=suite, max_steps=max_steps, num_workers=num_workers,
                                    obs_noise=obs_noise, action_noise=action_noise):
        wins[by_id[int(episode.get("episode_index")[0])]] += float(episode.get(("next", "success"))[-1])
        bar.update(1)
    bar.close()
    table = {task: wins[task] / num_episodes for task in tasks}
    table["overall"] = sum(wins.values()) / len(plan)
    return table
