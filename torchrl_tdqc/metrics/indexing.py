"""Time indexing of padded episodes: episode lengths, each task's minimum length, the step a
metric reads at a time quantile or at the stop time, and per-step reductions.

Time indices are 0-based; ``T_i`` is the length of episode ``i``:

* time quantile ``q``: ``t_i = min(floor(q * T_i), T_i - 1)``;
* "stop time": ``T_k`` = the shortest episode length of task ``k`` and
  ``t_i = min(T_k, T_i) - 1``, i.e. the last step that every episode of the task has
  (the clamp only matters when ``T_k`` comes from elsewhere, e.g. computed over all splits).

SAFE's evaluation code reads a quantile at ``t_i = round((T_i - 1) * q)`` instead: every
function that takes a quantile also takes ``time_index="safe"`` for it (the default,
``"project"``, is the rule above). Where ``T_k`` comes from is the caller's choice: pass
``task_min_length=task_min_lengths(mask_all, task_id_all)`` computed on all of a task's
rollouts (SAFE's convention) instead of the evaluated batch's own minimum (the default).
"""
from __future__ import annotations

from typing import Mapping

import numpy as np

from torchrl_tdqc.metrics.validation import ArrayLike, check_mask, check_task_ids, validate_episodes

__all__ = [
    "DEFAULT_QUANTILES",
    "TIME_INDEX_CONVENTIONS",
    "check_time_index",
    "episode_lengths",
    "task_min_lengths",
    "quantile_indices",
    "stop_indices",
    "time_indices",
    "gather_steps",
    "prefix_max",
    "pad_with_last",
    "scores_at",
    "running_max",
]

DEFAULT_QUANTILES = (0.0, 0.2, 0.4, 0.6, 0.8, 1.0)
#: How a time quantile ``q`` becomes a step of an episode of length ``T``:
#: ``"project"``: ``min(floor(q T), T - 1)``; ``"safe"``: ``round((T - 1) q)`` (half to even,
#: as Python's ``round``, which SAFE's evaluation code calls).
TIME_INDEX_CONVENTIONS = ("project", "safe")


def episode_lengths(mask: ArrayLike) -> np.ndarray:
    """Episode lengths ``[B]`` of a validated padding mask ``[B, T]``."""
    return check_mask(mask, where="episode_lengths: ")


def task_min_lengths(mask: ArrayLike, task_id: ArrayLike | None = None) -> dict[int, int]:
    """Each task's shortest episode length ``T_k`` (``{task_id: T_k}``).

    Examples:
        >>> import numpy as np
        >>> mask = np.array([[1, 1, 1], [1, 0, 0], [1, 1, 0]], dtype=bool)
        >>> task_min_lengths(mask, np.array([0, 0, 1]))
        {0: 1, 1: 2}
    """
    lengths = check_mask(mask, where="task_min_lengths: ")
    tasks = check_task_ids(task_id, lengths.shape[0], "task_min_lengths: ")
    return {int(k): int(lengths[tasks == k].min()) for k in np.unique(tasks)}


def check_time_index(time_index: str, where: str = "") -> str:
    """Validates a time-index convention name (one of :data:`TIME_INDEX_CONVENTIONS`)."""
    if time_index not in TIME_INDEX_CONVENTIONS:
        raise ValueError(f"{where}time_index: expected one of {TIME_INDEX_CONVENTIONS}, got {time_index!r}")
    return time_index


def quantile_indices(lengths: np.ndarray, q: float, *, time_index: str = "project") -> np.ndarray:
    """The step read at time quantile ``q`` of each episode ``[B]`` (0-based).

    ``time_index="project"``: ``t_i = min(floor(q * T_i), T_i - 1)``; ``"safe"``:
    ``t_i = round((T_i - 1) * q)``, rounding half to even (SAFE's evaluation code).

    Examples:
        >>> quantile_indices([10, 10, 4], 0.5).tolist(), quantile_indices([10, 10, 4], 0.5, time_index="safe").tolist()
        ([5, 5, 2], [4, 4, 2])
    """
    check_time_index(time_index, "quantile_indices: ")
    lengths = np.asarray(lengths, dtype=np.int64)
    if time_index == "safe":
        return np.rint((lengths - 1) * q).astype(np.int64)
    return np.minimum(np.floor(q * lengths).astype(np.int64), lengths - 1)


def stop_indices(
    lengths: np.ndarray, tasks: np.ndarray, task_min_length: Mapping[int, int] | None = None
) -> np.ndarray:
    """``t_i = min(T_k, T_i) - 1``, ``T_k`` = shortest length of episode ``i``'s task (0-based)."""
    lengths = np.asarray(lengths, dtype=np.int64)
    tasks = np.asarray(tasks, dtype=np.int64)
    if task_min_length is None:
        task_min_length = {int(k): int(lengths[tasks == k].min()) for k in np.unique(tasks)}
    missing = sorted(set(np.unique(tasks).tolist()) - set(int(k) for k in task_min_length))
    if missing:
        raise ValueError(f"task_min_length: no minimum length given for tasks {missing}")
    t_k = np.array([int(task_min_length[int(k)]) for k in tasks], dtype=np.int64)
    if (t_k < 1).any():
        raise ValueError("task_min_length: minimum lengths must be >= 1")
    return np.minimum(t_k, lengths) - 1


def gather_steps(score: np.ndarray, index: np.ndarray) -> np.ndarray:
    """``score[i, index[i]]`` for each row: ``[B, T]`` and ``[B]`` in, ``[B]`` out."""
    return score[np.arange(score.shape[0]), index]


def prefix_max(score: np.ndarray, mask: np.ndarray, upto: np.ndarray) -> np.ndarray:
    """``max_{t <= upto_i} score[i, t]`` ignoring padding."""
    steps = np.arange(score.shape[1])[None, :]
    keep = mask & (steps <= upto[:, None])
    return np.where(keep, score, -np.inf).max(axis=1)


def scores_at(
    score: ArrayLike,
    mask: ArrayLike,
    task_id: ArrayLike | None = None,
    *,
    at: float | str = "stop",
    task_min_length: Mapping[int, int] | None = None,
    time_index: str = "project",
) -> np.ndarray:
    """One score per episode ``[B]`` at a chosen time.

    Args:
        score: ``[B, T]`` per-step scores (either kind).
        mask: ``[B, T]`` padding mask.
        task_id: ``[B]`` task ids (``None``: one task).

    Keyword Args:
        at: a time quantile ``q`` in [0, 1] (``t_i = min(floor(q T_i), T_i - 1)``), or
            ``"stop"`` (``t_i = min(T_k, T_i) - 1``), or ``"end"`` (``t_i = T_i - 1``).
        task_min_length: ``{task: T_k}`` to use for ``"stop"`` instead of this batch's minimum.
        time_index: how a quantile ``at`` becomes a step: ``"project"`` (above) or ``"safe"``
            (``round((T_i - 1) q)``); see :func:`quantile_indices`.

    Examples:
        >>> import numpy as np
        >>> score = np.arange(6.0).reshape(2, 3)
        >>> mask = np.array([[1, 1, 1], [1, 1, 0]], dtype=bool)
        >>> scores_at(score, mask, at=0.5).tolist(), scores_at(score, mask, at="stop").tolist()
        ([1.0, 4.0], [1.0, 4.0])
    """
    score, mask, lengths, _, tasks = validate_episodes("scores_at", "score", score, mask, None, task_id, False)
    return gather_steps(score, time_indices(lengths, tasks, at, task_min_length, "scores_at: ", time_index))


def time_indices(
    lengths: np.ndarray,
    tasks: np.ndarray,
    at: float | str,
    task_min_length: Mapping[int, int] | None,
    where: str,
    time_index: str = "project",
) -> np.ndarray:
    """The step ``[B]`` each episode is read at for ``at`` (a quantile, ``"stop"`` or ``"end"``).

    ``lengths`` and ``tasks`` are ``[B]``; ``task_min_length`` is ``{task: T_k}`` for ``"stop"``
    (``None``: this batch's minimum); ``where`` prefixes errors; ``time_index`` is the
    quantile convention (:func:`quantile_indices`). See :func:`scores_at`.
    """
    check_time_index(time_index, where)
    if isinstance(at, str):
        if at == "stop":
            return stop_indices(lengths, tasks, task_min_length)
        if at == "end":
            return lengths - 1
        raise ValueError(f"{where}at: expected a quantile in [0, 1], 'stop' or 'end', got {at!r}")
    if not 0.0 <= float(at) <= 1.0:
        raise ValueError(f"{where}at: a time quantile must lie in [0, 1], got {at}")
    return quantile_indices(lengths, float(at), time_index=time_index)


def running_max(score: ArrayLike, mask: ArrayLike) -> np.ndarray:
    """Running maximum over time ``[B, T]`` of per-step scores; padding repeats the last value.

    Examples:
        >>> import numpy as np
        >>> running_max(np.array([[0.1, 0.5, 0.2, 9.0]]), np.array([[1, 1, 1, 0]], dtype=bool)).tolist()
        [[0.1, 0.5, 0.5, 0.5]]
    """
    score, mask, lengths, _, _ = validate_episodes("running_max", "score", score, mask, None, None, False)
    return np.maximum.accumulate(pad_with_last(score, lengths), axis=1)


def pad_with_last(score: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """``[B, T]`` scores whose padded steps repeat each episode's last unpadded value."""
    steps = np.arange(score.shape[1])[None, :]
    index = np.minimum(steps, lengths[:, None] - 1)
    return np.take_along_axis(score, index, axis=1)

