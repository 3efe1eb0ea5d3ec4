"""Labelled trajectory datasets in TorchRL's TED layout, and their safe storage."""
from torchrl_tdqc._segments import segment_bounds
from torchrl_tdqc.data.storage import StorageError, atomic_dir, atomic_file, load_tensors, save_tensors
from torchrl_tdqc.data.trajectories import (
    FORMAT_VERSION,
    REQUIRED_KEYS,
    EpisodeIndex,
    TaskSplit,
    build_dataset,
    episode_index,
    episode_replay_buffer,
    episodes_from_rollout,
    keep_failed_fraction,
    load_dataset,
    save_dataset,
    select_episodes,
    split_by_task,
    to_padded_episodes,
    validate_trajectories,
)

__all__ = [
    "StorageError",
    "atomic_dir",
    "atomic_file",
    "load_tensors",
    "save_tensors",
    "segment_bounds",
    "FORMAT_VERSION",
    "REQUIRED_KEYS",
    "EpisodeIndex",
    "TaskSplit",
    "build_dataset",
    "episode_index",
    "episode_replay_buffer",
    "episodes_from_rollout",
    "keep_failed_fraction",
    "load_dataset",
    "save_dataset",
    "select_episodes",
    "split_by_task",
    "to_padded_episodes",
    "validate_trajectories",
]
