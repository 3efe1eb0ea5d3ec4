"""The trajectory contract: build, validate, store, load and split labelled rollouts.

A calibration dataset is a flat :class:`~tensordict.TensorDict` of steps ``[N_steps]``
in TorchRL's TED layout, episodes contiguous (the whole contract, with the padding rules and
the files beside the tensors, is in the docs: :ref:`data-format`):

==============================  =========================  =============================================
key                             dtype, shape per step      meaning
==============================  =========================  =============================================
``"episode"``                   int64 ``[]``               rollout id, unique in the dataset
``"task_id"``                   int64 ``[]``               index into ``metadata["tasks"]``
``"step_count"``                int64 ``[]``               t within the rollout, from 0
``"is_init"``                   bool ``[1]``               True at t = 0
``"success"``                   float32 ``[1]``            the episode's label, repeated on every step
``("next", "reward")``          float32 ``[1]``            0 except on the last step, where it is the label
``("next", "done")``            bool ``[1]``               True on the last step only
``("next", "terminated")``      bool ``[1]``               True on the last step only
``("next", "truncated")``       bool ``[1]``               always False: the label makes the end final
==============================  =========================  =============================================

Signals (``"token_probs"`` ``[D, K]``, ``"token_entropy"`` ``[D]``, ``"features"`` ``[F]``,
``"action"`` ``[A]``) and any other per-step entry ride along unchanged.
"""
from __future__ import annotations

import json
import os
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers.samplers import RandomSampler

from torchrl_tdqc._segments import id_changes, segment_bounds
from torchrl_tdqc.data import storage
from torchrl_tdqc.metrics.validation import check_seed
from torchrl_tdqc.data.storage import (
    StorageError,
    atomic_dir,
    is_written_by_us,
    read_json,
    read_memmap,
    recover,
    verify_manifest,
    warn_unverified,
    write_manifest,
)

__all__ = [
    "FORMAT_VERSION",
    "REQUIRED_KEYS",
    "EpisodeIndex",
    "TaskSplit",
    "build_dataset",
    "episodes_from_rollout",
    "validate_trajectories",
    "check_signal_ranges",
    "SIGNAL_RANGES",
    "episode_index",
    "select_episodes",
    "save_dataset",
    "load_dataset",
    "to_padded_episodes",
    "split_by_task",
    "keep_failed_fraction",
    "episode_replay_buffer",
]

FORMAT_VERSION = 1
_DATA_DIR = "data"
_METADATA_FILE = "metadata.json"

#: Keys every dataset carries, with their per-step shape and dtype.
REQUIRED_KEYS: dict[NestedKey, tuple[tuple[int, ...], torch.dtype]] = {
    "episode": ((), torch.int64),
    "task_id": ((), torch.int64),
    "step_count": ((), torch.int64),
    "is_init": ((1,), torch.bool),
    "success": ((1,), torch.float32),
    ("next", "reward"): ((1,), torch.float32),
    ("next", "done"): ((1,), torch.bool),
    ("next", "terminated"): ((1,), torch.bool),
    ("next", "truncated"): ((1,), torch.bool),
}
_NEXT_KEYS = ("reward", "done", "terminated", "truncated")

#: The token signals with a range, ``key -> (low, high, what it is)``: probabilities lie in
#: [0, 1], entropies (nats) are at least 0. A value outside is damaged or mislabelled data
#: (logits stored as probabilities, a sign flipped), which every static score would read as is.
SIGNAL_RANGES: dict[str, tuple[float, float, str]] = {
    "token_probs": (0.0, 1.0, "a probability in [0, 1]"),
    "chosen_token_probs": (0.0, 1.0, "a probability in [0, 1]"),
    "token_entropy": (0.0, float("inf"), "an entropy (nats) >= 0"),
}


def _key_name(key: NestedKey) -> str:
    return repr(key) if isinstance(key, tuple) else f"'{key}'"


# ----------------------------------------------------------------------------------------
# Building
# ----------------------------------------------------------------------------------------
def _episode_label(episode: TensorDictBase, index: int) -> float:
    for key in (("next", "success"), "success"):
        if key in episode.keys(include_nested=True):
            return float(episode.get(key)[-1].reshape(-1)[0])
    raise ValueError(
        f"build_dataset: episode {index} has no label: expected a 'success' or "
        "('next', 'success') entry, or pass labels=[...]"
    )


def build_dataset(
    episodes: Sequence[TensorDictBase] | TensorDictBase,
    *,
    labels: Sequence[float] | None = None,
    task_ids: Sequence[int] | None = None,
    first_episode_id: int = 0,
    trajectory_key: NestedKey = ("collector", "traj_ids"),
) -> TensorDict:
    """Builds a flat dataset in the trajectory contract from whole episodes.

    Args:
        episodes: a list of per-episode tensordicts of shape ``[T_i]`` (their top-level
            per-step entries are kept; of ``"next"`` only the contract's keys are written),
            or a collector's flat output, which is cut into episodes with
            :func:`episodes_from_rollout` (only complete episodes are kept).

    Keyword Args:
        labels (sequence of float, optional): each episode's success label in {0, 1}.
            Defaults to the last step's ``("next", "success")`` (or ``"success"``).
        task_ids (sequence of int, optional): each episode's task index. Defaults to the
            episode's own ``"task_id"`` entry.
        first_episode_id (int): id of the first episode; ids are consecutive.
        trajectory_key (NestedKey): trajectory ids of a collector's output.

    Returns:
        a ``[N_steps]`` :class:`~tensordict.TensorDict` that passes :func:`validate_trajectories`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> eps = [TensorDict({"features": torch.randn(t, 3), "task_id": torch.zeros(t, dtype=torch.long)}, [t])
        ...        for t in (4, 2)]
        >>> td = build_dataset(eps, labels=[1.0, 0.0])
        >>> td.batch_size, td["next", "reward"].squeeze(-1).tolist()
        (torch.Size([6]), [0.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    """
    if isinstance(episodes, TensorDictBase):
        episodes = episodes_from_rollout(episodes, trajectory_key=trajectory_key)
    episodes = list(episodes)
    if not episodes:
        raise ValueError("build_dataset: got no episodes")
    for name, values in (("labels", labels), ("task_ids", task_ids)):
        if values is not None and len(values) != len(episodes):
            raise ValueError(
                f"build_dataset: {name} has {len(values)} entries for {len(episodes)} episodes"
            )
    out = []
    for i, episode in enumerate(episodes):
        if episode.batch_dims != 1:
            raise ValueError(
                f"build_dataset: episode {i} has batch_size {tuple(episode.batch_size)}; expected [T]"
            )
        length = episode.batch_size[0]
        if length == 0:
            raise ValueError(f"build_dataset: episode {i} is empty")
        label = float(labels[i]) if labels is not None else _episode_label(episode, i)
        if label not in (0.0, 1.0):
            raise ValueError(f"build_dataset: episode {i} has label {label}; expected 0 or 1")
        if task_ids is not None:
            value = task_ids[i]
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) and not (
                isinstance(value, torch.Tensor) and value.numel() == 1 and not value.is_floating_point()
            ):
                raise TypeError(f"build_dataset: task_ids[{i}]={value!r}; expected an int (an index into the tasks)")
            task = torch.full((length,), int(value), dtype=torch.int64)
        elif "task_id" in episode.keys():
            task = episode.get("task_id").reshape(length, -1)[:, 0].to(torch.int64)
        else:
            raise ValueError(f"build_dataset: episode {i} has no 'task_id'; pass task_ids=[...]")
        if bool((task < 0).any()):
            raise ValueError(f"build_dataset: episode {first_episode_id + i} has task id {int(task.min())}; "
                             "expected an id >= 0 (an index into metadata['tasks'])")
        step = episode.exclude("next", "collector").clone()
        last = torch.zeros(length, 1, dtype=torch.bool)
        last[-1] = True
        reward = torch.zeros(length, 1)
        reward[-1] = label
        step.update(
            {
                "episode": torch.full((length,), first_episode_id + i, dtype=torch.int64),
                "task_id": task,
                "step_count": torch.arange(length, dtype=torch.int64),
                "is_init": torch.arange(length).unsqueeze(-1) == 0,
                "success": torch.full((length, 1), label),
                ("next", "reward"): reward,
                ("next", "done"): last.clone(),
                ("next", "terminated"): last.clone(),
                ("next", "truncated"): torch.zeros(length, 1, dtype=torch.bool),
            }
        )
        out.append(step)
    return torch.cat(out, 0)


def episodes_from_rollout(
    rollout: TensorDictBase,
    *,
    trajectory_key: NestedKey = ("collector", "traj_ids"),
    done_key: NestedKey = ("next", "done"),
) -> list[TensorDictBase]:
    """Cuts a collector's flat output into its complete episodes.

    An episode is complete when its last step is done; trailing, unfinished pieces are
    dropped (a collector's batch may end mid-episode).
    """
    rollout = rollout.reshape(-1)
    if trajectory_key not in rollout.keys(include_nested=True):
        raise ValueError(
            f"episodes_from_rollout: key {_key_name(trajectory_key)} not found in the rollout"
        )
    ids = rollout.get(trajectory_key).reshape(-1)
    done = rollout.get(done_key).reshape(len(ids), -1).any(-1)
    first, length = segment_bounds(id_changes(ids))
    run_ids = ids[first].tolist()
    # an id in two runs is an episode the batch interleaved with another: not complete here
    split = {traj for traj, runs in Counter(run_ids).items() if runs > 1}
    return [
        rollout[a : a + n]
        for a, n, traj in zip(first.tolist(), length.tolist(), run_ids)
        if traj not in split and done[a + n - 1]
    ]


# ----------------------------------------------------------------------------------------
# Validation
# ----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EpisodeIndex:
    """Where each episode of a flat dataset lives. All fields are ``[num_episodes]``."""

    episode: torch.Tensor
    start: torch.Tensor
    length: torch.Tensor
    task_id: torch.Tensor
    success: torch.Tensor

    def __len__(self) -> int:
        return len(self.episode)


def episode_index(td: TensorDictBase) -> EpisodeIndex:
    """Episode ids, first rows, lengths, task ids and labels of a contiguous dataset."""
    ids = td.get("episode").reshape(-1)
    start, length = segment_bounds(id_changes(ids))
    return EpisodeIndex(
        episode=ids[start],
        start=start,
        length=length,
        task_id=td.get("task_id").reshape(-1)[start],
        success=td.get("success").reshape(-1)[start],
    )


def _fail(what: str, key: NestedKey, episode_id: int | None = None, detail: str = "") -> None:
    where = f" in episode {episode_id}" if episode_id is not None else ""
    raise ValueError(f"validate_trajectories: key {_key_name(key)}: {what}{where}{detail}")


def _first_episode(bad_rows: torch.Tensor, ids: torch.Tensor) -> int:
    return int(ids[bad_rows.nonzero()[0, 0]])


def check_signal_ranges(td: TensorDictBase, episode: torch.Tensor | int) -> None:
    """Refuses a token probability outside [0, 1] or an entropy below 0 (:data:`SIGNAL_RANGES`).

    NaN is left to the NaN check, which says so.

    Args:
        td: ``[N_steps]`` entries; the keys of :data:`SIGNAL_RANGES` it has are checked.
        episode: ``[N_steps]`` episode ids, or one id for every step, named in the error.

    Raises:
        ValueError: naming the key, the episode and the first value out of range.
    """
    n = td.batch_size[0]
    for key, (low, high, what) in SIGNAL_RANGES.items():
        if key not in td.keys():
            continue
        value = td.get(key).reshape(n, -1)
        out = ((value < low) | (value > high)).any(-1)  # NaN compares False: not flagged here
        if out.any():
            row = int(out.nonzero()[0, 0])
            found = value[row][(value[row] < low) | (value[row] > high)][0]
            episode_id = int(episode) if isinstance(episode, int) else int(episode[row])
            _fail(f"value {float(found):g} out of range", key, episode_id, f"; expected {what}")


def validate_trajectories(
    td: TensorDictBase, *, required_keys: Iterable[NestedKey] | None = None
) -> EpisodeIndex:
    """Checks a flat dataset against the trajectory contract.

    Raises a :class:`ValueError` naming the key and the episode at the first violation of:
    a missing key, a wrong dtype or per-step shape, NaN or inf in any floating entry, a token
    probability outside [0, 1] or an entropy below 0 (:func:`check_signal_ranges`), a
    label not in {0, 1} or changing within an episode, a task id changing within an
    episode, episodes that are not contiguous, ``step_count``/``is_init`` not counting from
    0, a negative task id, ``done``/``terminated`` not exactly on the last step, a reward other than the label
    on the last step and 0 elsewhere, a truncated step, an empty dataset.

    Args:
        td: a ``[N_steps]`` tensordict.

    Keyword Args:
        required_keys: extra keys that must be present (e.g. ``["token_probs"]``).

    Returns:
        the dataset's :class:`EpisodeIndex`.
    """
    if not isinstance(td, TensorDictBase):
        raise TypeError(f"validate_trajectories: expected a TensorDict, got {type(td).__name__}")
    if td.batch_dims != 1:
        raise ValueError(
            f"validate_trajectories: batch_size {tuple(td.batch_size)}; expected a flat [N_steps] dataset"
        )
    if td.batch_size[0] == 0:
        raise ValueError("validate_trajectories: the dataset is empty (no steps, no episodes)")
    keys = set(td.keys(include_nested=True, leaves_only=True))
    for key in list(REQUIRED_KEYS) + list(required_keys or ()):
        if key not in keys:
            _fail("missing", key, detail=f"; found keys {sorted(map(str, keys))}")
    n = td.batch_size[0]
    for key, (shape, dtype) in REQUIRED_KEYS.items():
        value = td.get(key)
        if value.shape != torch.Size((n, *shape)):
            _fail(f"shape {tuple(value.shape)}", key, detail=f"; expected {(n, *shape)}")
        if value.dtype != dtype:
            _fail(f"dtype {value.dtype}", key, detail=f"; expected {dtype}")
    ids = td.get("episode")
    for key in sorted(keys, key=str):
        value = td.get(key)
        if value.is_floating_point():
            bad = ~torch.isfinite(value.reshape(n, -1)).all(-1)
            if bad.any():
                _fail("NaN or inf", key, _first_episode(bad, ids))
    check_signal_ranges(td, ids)

    index = episode_index(td)
    check_task_ids(index, "validate_trajectories")
    if len(torch.unique(index.episode)) != len(index):
        counts = torch.bincount(index.episode - index.episode.min())
        repeated = int((counts > 1).nonzero()[0, 0] + index.episode.min())
        _fail("episodes are not contiguous (an id appears in two separate blocks)", "episode", repeated)
    episode_of_row = torch.repeat_interleave(torch.arange(len(index)), index.length)
    first_row = index.start[episode_of_row]
    last_row = (index.start + index.length - 1)[episode_of_row]
    rows = torch.arange(n)
    is_last = (rows == last_row).unsqueeze(-1)

    def check(ok: torch.Tensor, what: str, key: NestedKey) -> None:
        ok = ok.reshape(n, -1).all(-1)
        if not ok.all():
            _fail(what, key, _first_episode(~ok, ids))

    success = td.get("success")
    check((success == 0) | (success == 1), "label not in {0, 1}", "success")
    check(success == success[first_row], "label changes within the episode", "success")
    task = td.get("task_id")
    check(task == task[first_row], "task id changes within the episode", "task_id")
    check(td.get("step_count") == rows - first_row, "step_count does not count 0, 1, ... ", "step_count")
    check(td.get("is_init") == (rows == first_row).unsqueeze(-1), "is_init not exactly on step 0", "is_init")
    check(td.get(("next", "done")) == is_last, "done not exactly on the last step", ("next", "done"))
    check(
        td.get(("next", "terminated")) == is_last,
        "terminated not exactly on the last step",
        ("next", "terminated"),
    )
    check(~td.get(("next", "truncated")), "truncated step (the label makes every end final)", ("next", "truncated"))
    check(
        td.get(("next", "reward")) == torch.where(is_last, success, torch.zeros_like(success)),
        "reward is not the label on the last step and 0 elsewhere",
        ("next", "reward"),
    )
    return index


# ----------------------------------------------------------------------------------------
# Selecting, splitting
# ----------------------------------------------------------------------------------------
def check_task_ids(index: EpisodeIndex, where: str, num_tasks: int | None = None) -> None:
    """Task ids index a task list: each is ``>= 0`` (and ``< num_tasks`` when the list is known).

    The one check of task ids, for datasets held (``validate_trajectories``), saved, loaded and
    streamed (:class:`~torchrl_tdqc.data.StreamingDatasetWriter`).

    Raises:
        ValueError: naming the first bad id and its episode.
    """
    bad = index.task_id < 0
    if num_tasks is not None:
        bad |= index.task_id >= num_tasks
    if bool(bad.any()):
        first = int(bad.nonzero()[0, 0])
        found = f"{where}: key 'task_id' is {int(index.task_id[first])} in episode {int(index.episode[first])}"
        if num_tasks is None:
            raise ValueError(f"{found}; expected an id >= 0 (an index into metadata['tasks'])")
        raise ValueError(f"{found}, outside metadata['tasks'] ({num_tasks} tasks: ids 0..{num_tasks - 1})")


def select_episodes(td: TensorDictBase, episode_ids: torch.Tensor | Sequence[int]) -> TensorDictBase:
    """The steps of the given episodes, in the dataset's order (a copy).

    Raises:
        ValueError: an id is not in the dataset (an empty selection would hide the mistake).
    """
    episode_ids = torch.as_tensor(episode_ids, dtype=torch.int64).reshape(-1)
    present = td.get("episode").reshape(-1)
    missing = episode_ids[~torch.isin(episode_ids, present)]
    if len(missing):
        raise ValueError(
            f"select_episodes: episode id(s) {missing[:5].tolist()} not in the dataset "
            f"({len(torch.unique(present))} episodes, ids {int(present.min())}..{int(present.max())})"
        )
    return td[torch.isin(present, episode_ids)]


@dataclass
class TaskSplit:
    """A seen/unseen task split and a train/val-seen split of the seen tasks' episodes."""

    train: TensorDictBase
    val_seen: TensorDictBase
    unseen: TensorDictBase
    seen_tasks: list[int]
    unseen_tasks: list[int]
    seed: int


def split_by_task(
    td: TensorDictBase,
    seed: int,
    unseen_fraction: float = 0.3,
    train_fraction: float = 0.6,
    *,
    unseen_tasks: Sequence[int] | None = None,
    num_seen_tasks: int | None = None,
) -> TaskSplit:
    """Splits tasks into seen and unseen, and each seen task's episodes into train and val-seen.

    ``round(unseen_fraction * num_tasks)`` tasks (at least one) are held out; each seen
    task's episodes are shuffled and ``round(train_fraction * n)`` of them go to train (at
    least one, leaving at least one for val-seen). The same ``seed`` always gives the
    same split (a private :class:`torch.Generator`; global RNG state is untouched).

    ``unseen_tasks`` holds out those task ids instead of drawing them (e.g. MetaWorld's ML45
    test tasks; ``unseen_fraction`` is then unused). ``num_seen_tasks`` keeps only the first
    ``n`` seen tasks of the seed's task order; the others are left out of every part. For a
    seed the held-out tasks and each kept task's train/val-seen episodes do not depend on
    ``n``, so the seen sets of growing ``n`` are nested and the unseen set stays the same: a
    transfer curve over ``n`` measures what more training tasks buy.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> eps = [TensorDict({"x": torch.ones(2, 1)}, [2]) for _ in range(12)]
        >>> td = build_dataset(eps, labels=[1, 0] * 6, task_ids=[0, 1, 2, 3] * 3)
        >>> split = split_by_task(td, seed=0)
        >>> len(split.seen_tasks), len(split.unseen_tasks)
        (3, 1)
    """
    seed = check_seed(seed, "split_by_task")
    if not 0 < unseen_fraction < 1:
        raise ValueError(f"split_by_task: unseen_fraction={unseen_fraction}; expected in (0, 1)")
    if not 0 < train_fraction < 1:
        raise ValueError(f"split_by_task: train_fraction={train_fraction}; expected in (0, 1)")
    index = episode_index(td)
    tasks = torch.unique(index.task_id)
    if len(tasks) < 2:
        raise ValueError(
            f"split_by_task: the dataset has {len(tasks)} task(s); a seen/unseen split needs at least 2"
        )
    generator = torch.Generator().manual_seed(int(seed))
    order = tasks[torch.randperm(len(tasks), generator=generator)]
    if unseen_tasks is None:
        num_unseen = min(max(1, round(unseen_fraction * len(tasks))), len(tasks) - 1)
        seen_order = order[num_unseen:].tolist()
        unseen_tasks = sorted(order[:num_unseen].tolist())
    else:
        unseen_tasks = _checked_unseen_tasks(unseen_tasks, tasks.tolist())
        seen_order = [t for t in order.tolist() if t not in unseen_tasks]
    seen_tasks = sorted(seen_order)
    if num_seen_tasks is not None:
        if isinstance(num_seen_tasks, bool) or not isinstance(num_seen_tasks, int) or \
                not 1 <= num_seen_tasks <= len(seen_order):
            raise ValueError(f"split_by_task: num_seen_tasks={num_seen_tasks!r}; expected an int in "
                             f"[1, {len(seen_order)}] (the seed's seen tasks)")
        kept = set(seen_order[:num_seen_tasks])
    else:
        kept = set(seen_tasks)
    train_ids, val_ids = [], []
    # every seen task's episodes are shuffled, kept or not, so a kept task's episodes are the same for every n
    for task in seen_tasks:
        episodes = index.episode[index.task_id == task]
        if len(episodes) < 2:
            raise ValueError(
                f"split_by_task: seen task {task} has {len(episodes)} episode(s); "
                "a train/val-seen split needs at least 2"
            )
        episodes = episodes[torch.randperm(len(episodes), generator=generator)]
        num_train = min(max(1, round(train_fraction * len(episodes))), len(episodes) - 1)
        if task in kept:
            train_ids.append(episodes[:num_train])
            val_ids.append(episodes[num_train:])
    unseen_ids = index.episode[torch.isin(index.task_id, torch.tensor(unseen_tasks))]
    return TaskSplit(
        train=select_episodes(td, torch.cat(train_ids)),
        val_seen=select_episodes(td, torch.cat(val_ids)),
        unseen=select_episodes(td, unseen_ids),
        seen_tasks=sorted(kept),
        unseen_tasks=unseen_tasks,
        seed=int(seed),
    )


def _checked_unseen_tasks(unseen_tasks: Sequence[int], tasks: list[int]) -> list[int]:
    if any(isinstance(t, bool) or not isinstance(t, int) for t in unseen_tasks) or \
            len(set(unseen_tasks)) != len(unseen_tasks):
        raise ValueError(f"split_by_task: unseen_tasks={list(unseen_tasks)}; expected distinct int task ids")
    chosen = list(unseen_tasks)
    missing = sorted(set(chosen) - set(tasks))
    if missing or not 1 <= len(chosen) < len(tasks):
        raise ValueError(f"split_by_task: unseen_tasks={sorted(chosen)} must be at least one and fewer than all of "
                         f"the dataset's task ids {tasks}" + (f"; {missing} are not among them" if missing else ""))
    return sorted(chosen)


def keep_failed_fraction(td: TensorDictBase, fraction: float, seed: int) -> TensorDictBase:
    """Keeps every successful episode and ``round(fraction * n_failed)`` failed ones.

    The failed episodes kept are drawn uniformly with ``seed``; for the paper's ablation
    over 100/60/30/10% of failed training rollouts.
    """
    seed = check_seed(seed, "keep_failed_fraction")
    if not 0 <= fraction <= 1:
        raise ValueError(f"keep_failed_fraction: fraction={fraction}; expected in [0, 1]")
    index = episode_index(td)
    failed = index.episode[index.success == 0]
    generator = torch.Generator().manual_seed(int(seed))
    kept_failed = failed[torch.randperm(len(failed), generator=generator)[: round(fraction * len(failed))]]
    return select_episodes(td, torch.cat([index.episode[index.success == 1], kept_failed]))


# ----------------------------------------------------------------------------------------
# Padded [B, T] episodes
# ----------------------------------------------------------------------------------------
def to_padded_episodes(td: TensorDictBase, *, mask_key: NestedKey = "mask") -> TensorDictBase:
    """Turns a flat dataset into ``[B, T]`` whole episodes with a boolean mask.

    The layout is that of ``torchrl.collectors.utils.split_trajectories(td,
    trajectory_key="episode")``: episodes in the dataset's order, zero padding after
    each episode's end (so padding has ``is_init=False`` and ``done=False``), and
    ``mask`` ``[B, T]`` True on real steps.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> td = build_dataset([TensorDict({"x": torch.ones(t, 1)}, [t]) for t in (3, 1)],
        ...                    labels=[1, 0], task_ids=[0, 0])
        >>> to_padded_episodes(td)["mask"].tolist()
        [[True, True, True], [True, False, False]]
    """
    if td.batch_dims != 1 or td.batch_size[0] == 0:
        raise ValueError(
            f"to_padded_episodes: expected a non-empty flat [N_steps] dataset, got batch_size {tuple(td.batch_size)}"
        )
    if "episode" not in td.keys():
        raise ValueError("to_padded_episodes: key 'episode' not found (see build_dataset)")
    # One scatter per entry into zero-filled [B, T] buffers: the values, order and padding of
    # split_trajectories (tests/test_data.py checks they are equal), without its per-episode pad
    # and stack, which dominated an evaluation job's small splits.
    first, length = segment_bounds(id_changes(td.get("episode")))
    num_episodes, longest = int(first.numel()), int(length.max())
    rows = torch.repeat_interleave(torch.arange(num_episodes), length)
    cols = torch.arange(td.batch_size[0]) - torch.repeat_interleave(first, length)

    def pad(value: torch.Tensor) -> torch.Tensor:
        out = value.new_zeros((num_episodes, longest, *value.shape[1:]))
        out[rows, cols] = value
        return out

    padded = td.apply(pad, batch_size=[num_episodes, longest])
    padded.set(mask_key, torch.arange(longest).expand(num_episodes, longest) < length.unsqueeze(-1))
    return padded


def episode_replay_buffer(
    padded: TensorDictBase, *, batch_size: int, generator: torch.Generator | None = None
) -> TensorDictReplayBuffer:
    """A TorchRL replay buffer whose items are whole padded episodes ``[T]``.

    ``buffer.sample()`` returns a ``[batch_size, T]`` batch of episodes drawn uniformly
    with replacement, as Algorithm 1 of the paper samples rollouts.
    """
    if padded.batch_dims != 2:
        raise ValueError(
            f"episode_replay_buffer: expected [B, T] episodes, got batch_size {tuple(padded.batch_size)}"
        )
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        # batch_size=0 built a buffer whose every sample was an empty [0, T] batch
        raise ValueError(
            f"episode_replay_buffer: batch_size={batch_size!r}; expected an int >= 1 (episodes per sample)"
        )
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(padded.batch_size[0]),
        sampler=RandomSampler(),
        batch_size=batch_size,
        generator=generator,
    )
    buffer.extend(padded)
    return buffer


# ----------------------------------------------------------------------------------------
# Storage
# ----------------------------------------------------------------------------------------
def _is_dataset(path: Path) -> bool:
    """Whether ``path`` is a dataset folder this library wrote (with or without a manifest)."""
    if is_written_by_us(path, "dataset"):
        return True
    # written before manifests: metadata.json with a format version, data/, nothing else
    names = {p.name for p in path.iterdir()} if path.is_dir() else set()
    if not names <= {_DATA_DIR, _METADATA_FILE} or not (path / _DATA_DIR).is_dir():
        return False
    try:
        return "format_version" in read_json(path / _METADATA_FILE)
    except (FileNotFoundError, StorageError, OSError):
        return False


def _check_metadata_tasks(metadata: dict[str, Any], index: EpisodeIndex, where: str) -> None:
    tasks = metadata.get("tasks")
    if tasks is None:
        check_task_ids(index, where)
        return
    if not isinstance(tasks, list):
        raise ValueError(f"{where}: metadata['tasks'] is a {type(tasks).__name__}; expected a list of task names")
    check_task_ids(index, where, len(tasks))


def save_dataset(td: TensorDictBase, path: str | os.PathLike, metadata: dict[str, Any] | None = None) -> Path:
    """Validates, then writes a dataset memory-mapped with a JSON metadata file and a manifest.

    The dataset is written under a temporary name beside ``path`` and swapped into place in
    one atomic step (see :func:`~torchrl_tdqc.data.atomic_dir`), so an interrupted
    save leaves the previous dataset at ``path`` intact and no temporary folder behind. The
    manifest (``manifest.json``) records every file's byte count and SHA-256 for
    :func:`load_dataset` to check.

    Args:
        td: a ``[N_steps]`` dataset in the trajectory contract.
        path: the dataset folder; it must be absent, empty, or a dataset written by this
            function (anything else raises :class:`FileExistsError` and is left untouched).
        metadata: JSON-serialisable extra metadata. Its ``"tasks"`` list, if given, must
            cover every ``"task_id"``.

    Returns:
        the dataset folder.

    Examples:
        >>> import tempfile, pathlib, torch
        >>> from tensordict import TensorDict
        >>> td = build_dataset([TensorDict({"x": torch.ones(t, 1)}, [t]) for t in (3, 1)],
        ...                    labels=[1, 0], task_ids=[0, 0])
        >>> path = save_dataset(td, pathlib.Path(tempfile.mkdtemp()) / "ds", {"tasks": ["reach"]})
        >>> sorted(p.name for p in path.iterdir())
        ['data', 'manifest.json', 'metadata.json']
    """
    index = validate_trajectories(td)
    path = Path(path)
    if metadata is not None and not isinstance(metadata, dict):
        raise TypeError(f"save_dataset: metadata is a {type(metadata).__name__}; expected a dict")
    metadata = dict(metadata or {})
    try:
        json.dumps(metadata)
    except (TypeError, ValueError) as err:
        raise TypeError(
            f"save_dataset: metadata is not JSON-serialisable: {err} (convert OmegaConf containers with "
            "OmegaConf.to_container)"
        ) from None
    _check_metadata_tasks(metadata, index, "save_dataset")
    metadata.update(
        format_version=FORMAT_VERSION,
        num_steps=int(td.batch_size[0]),
        num_episodes=len(index),
        success_rate=float(index.success.mean()),
    )
    text = storage.check_json(metadata, "save_dataset")
    with atomic_dir(path, may_replace=_is_dataset, what="dataset") as tmp:
        storage.memmap_allocated(td, tmp / _DATA_DIR)
        storage._step("data written")
        (tmp / _METADATA_FILE).write_text(text)
        storage._step("metadata written")
        write_manifest(tmp, "dataset")
    return path


def load_dataset(
    path: str | os.PathLike, *, validate: bool = True, writable: bool = False
) -> tuple[TensorDict, dict[str, Any]]:
    """Loads a dataset written by :func:`save_dataset`, checked and read-only.

    Nothing is unpickled and nothing is written: ``metadata.json`` and tensordict's
    ``meta.json`` files are parsed as JSON, a non-tensor entry is refused, every file is
    checked against the byte count and SHA-256 recorded at save time and against the size
    its declared shape and dtype imply, and the tensors map the files copy-on-write.
    A dataset written before checksums were recorded loads with the size checks and a
    one-time warning. A save that a killed process interrupted is rolled back first.
    A load while another thread or process saves ``path`` again returns one whole version
    (the old or the new); a symbolic link inside the dataset folder is refused.

    Keyword Args:
        validate (bool): also check the trajectory contract (:func:`validate_trajectories`).
        writable (bool): return an in-memory copy that can be changed; by default writes
            into the returned tensors stay in memory and never reach the files.

    Returns:
        ``(td, metadata)``: the ``[N_steps]`` tensordict and its metadata.

    Raises:
        FileNotFoundError: no dataset at ``path``.
        ValueError: (:class:`~torchrl_tdqc.data.StorageError`) naming the damaged,
            missing or foreign file, or metadata that disagrees with the data.
    """
    path = Path(path)
    return storage.read_whole_version(path, lambda: _load_dataset(path, validate=validate, writable=writable))


def _load_dataset(path: Path, *, validate: bool, writable: bool) -> tuple[TensorDict, dict[str, Any]]:
    """One read of :func:`load_dataset` (repeated if a save replaces ``path`` during it)."""
    recover(path)
    if not (path / _METADATA_FILE).is_file() or not (path / _DATA_DIR).is_dir():
        raise FileNotFoundError(f"load_dataset: no dataset at {path} (expected {_DATA_DIR}/ and {_METADATA_FILE})")
    storage.refuse_links(path, "dataset")
    checked = verify_manifest(path, "dataset")
    metadata = read_json(path / _METADATA_FILE)
    version = metadata.get("format_version")
    if isinstance(version, bool) or not isinstance(version, int):
        # a string "1" once read as "format_version 1; this library reads version 1"
        raise ValueError(
            f"load_dataset: {path / _METADATA_FILE} has format_version {version!r} (a {type(version).__name__}); "
            f"expected the int {FORMAT_VERSION}"
        )
    if version != FORMAT_VERSION:
        raise ValueError(
            f"load_dataset: {path / _METADATA_FILE} has format_version {version}; "
            f"this library reads version {FORMAT_VERSION}"
        )
    if not checked:
        extra = sorted(p.name for p in path.iterdir() if p.name not in (_DATA_DIR, _METADATA_FILE))
        if extra:
            raise StorageError(f"load_dataset: {path / extra[0]} is not part of a dataset (not loaded)")
        warn_unverified(
            path, "dataset",
            "To record them: td, meta = load_dataset(path, writable=True); save_dataset(td, path, meta).",
            stacklevel=6,  # the caller of load_dataset, above this, its lambda and read_whole_version
        )
    td = read_memmap(path / _DATA_DIR)
    if td.batch_dims != 1 or "episode" not in td.keys() or "task_id" not in td.keys():
        raise StorageError(f"load_dataset: {path / _DATA_DIR} is not a flat dataset with 'episode' and 'task_id'")
    index = validate_trajectories(td) if validate else episode_index(td)
    for key, found in (("num_steps", int(td.batch_size[0])), ("num_episodes", len(index))):
        if key in metadata and metadata[key] != found:
            raise StorageError(
                f"load_dataset: {path / _METADATA_FILE} says {key}={metadata[key]} but {path / _DATA_DIR} holds "
                f"{found}; the files do not belong together"
            )
    _check_metadata_tasks(metadata, index, f"load_dataset: {path}")
    return (td.clone() if writable else td), metadata
