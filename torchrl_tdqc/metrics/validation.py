"""Input checks shared by every metric: done once, before any work, with errors that name
the function and the argument.

A metric's inputs are ``[B, T]`` (or ``[B, T, 1]``) per-step scores, a ``[B, T]`` bool
padding mask (a contiguous prefix of ``True`` per row: no holes, no empty rows), ``[B]``
labels in {0, 1} and ``[B]`` integer task ids; torch tensors and numpy arrays both work.
These helpers are public so that other modules (the conformal bands, plotting, a user's
own metric) check their inputs the same way.

Examples:
    >>> import numpy as np
    >>> check_mask(np.array([[1, 1, 0], [1, 0, 0]], dtype=bool)).tolist()
    [2, 1]
"""
from __future__ import annotations

from typing import Sequence, Union

import numpy as np
import torch

__all__ = [
    "ArrayLike",
    "to_numpy",
    "check_mask",
    "check_scores",
    "check_finite",
    "check_labels",
    "check_task_ids",
    "check_quantiles",
    "validate_episodes",
]

ArrayLike = Union[torch.Tensor, np.ndarray, Sequence]


def to_numpy(name: str, value: ArrayLike) -> np.ndarray:
    """``value`` as a numpy array (a tensor is detached and moved to the CPU); ``name`` goes into the error."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    if isinstance(value, np.ndarray):
        return value
    try:
        return np.asarray(value)
    except Exception as err:  # pragma: no cover - exotic inputs
        raise TypeError(f"{name}: expected a torch.Tensor or numpy array, got {type(value).__name__}") from err


def check_mask(mask: ArrayLike, shape: tuple[int, ...] | None = None, where: str = "") -> np.ndarray:
    """Validates a padding mask and returns the episode lengths ``[B]``."""
    mask = to_numpy("mask", mask)
    if mask.dtype != np.bool_:
        raise TypeError(f"{where}mask: expected a bool array, got dtype {mask.dtype}")
    if mask.ndim != 2:
        raise ValueError(f"{where}mask: expected shape [B, T], got {tuple(mask.shape)}")
    if shape is not None and tuple(mask.shape) != tuple(shape):
        raise ValueError(f"{where}mask has shape {tuple(mask.shape)} but the scores have shape {tuple(shape)}")
    if mask.shape[0] == 0:
        raise ValueError(f"{where}mask: got no episodes (B = 0)")
    lengths = mask.sum(axis=1)
    empty = np.flatnonzero(lengths == 0)
    if empty.size:
        raise ValueError(f"{where}mask: episodes {empty[:10].tolist()} are empty (no True entry)")
    prefix = np.arange(mask.shape[1])[None, :] < lengths[:, None]
    holes = np.flatnonzero((prefix != mask).any(axis=1))
    if holes.size:
        raise ValueError(
            f"{where}mask: rows {holes[:10].tolist()} are not a contiguous prefix of True (holes or leading padding)"
        )
    return lengths.astype(np.int64)


def check_scores(name: str, value: ArrayLike, where: str = "") -> np.ndarray:
    """Validates ``[B, T]`` (or ``[B, T, 1]``) real scores and returns them as float64 ``[B, T]``."""
    value = to_numpy(name, value)
    if value.ndim == 3 and value.shape[-1] == 1:  # "state_value" is [B, T, 1]
        value = value[..., 0]
    if value.ndim != 2:
        raise ValueError(f"{where}{name}: expected shape [B, T] (or [B, T, 1]), got {tuple(value.shape)}")
    if not np.issubdtype(value.dtype, np.number) or np.issubdtype(value.dtype, np.complexfloating):
        raise TypeError(f"{where}{name}: expected real numbers, got dtype {value.dtype}")
    return value.astype(np.float64)


def check_finite(name: str, value: np.ndarray, mask: np.ndarray, where: str, probability: bool) -> None:
    """Raises unless ``value`` is finite on unpadded steps (and in [0, 1] when ``probability``)."""
    valid = value[mask]
    if not np.isfinite(valid).all():
        raise ValueError(f"{where}{name}: non-finite values on unpadded steps")
    if probability and ((valid < 0) | (valid > 1)).any():
        bad = valid[(valid < 0) | (valid > 1)]
        raise ValueError(
            f"{where}{name}: probabilities must lie in [0, 1]; found values such as {bad[:3].tolist()}"
        )


def check_labels(success: ArrayLike, batch: int, where: str = "") -> np.ndarray:
    """Validates ``[B]`` (or ``[B, 1]``) labels in {0, 1} and returns them as int64 ``[B]``."""
    success = to_numpy("success", success)
    if success.ndim == 2 and success.shape[-1] == 1:
        success = success[:, 0]
    if success.ndim != 1 or success.shape[0] != batch:
        raise ValueError(f"{where}success: expected shape [{batch}], got {tuple(success.shape)}")
    if not np.isin(success, (0, 1)).all():
        raise ValueError(f"{where}success: labels must be 0 or 1, got values {np.unique(success)[:5].tolist()}")
    return success.astype(np.int64)


def check_seed(seed, where: str) -> int:
    """``seed`` as an int; a bool, a float (``int(1.7)`` would silently be 1) or anything else is refused.

    Raises:
        TypeError: ``seed`` is not an integer (``numpy`` integers pass), naming ``where``.
    """
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"{where}: seed={seed!r}; expected an int")
    return int(seed)


def check_task_ids(task_id: ArrayLike | None, batch: int, where: str = "") -> np.ndarray:
    """Validates ``[B]`` integer task ids (``None``: one task, id 0) and returns int64 ``[B]``."""
    if task_id is None:
        return np.zeros(batch, dtype=np.int64)
    task_id = to_numpy("task_id", task_id)
    if task_id.ndim != 1 or task_id.shape[0] != batch:
        raise ValueError(f"{where}task_id: expected shape [{batch}], got {tuple(task_id.shape)}")
    if not np.issubdtype(task_id.dtype, np.integer):
        raise TypeError(f"{where}task_id: expected integers, got dtype {task_id.dtype}")
    return task_id.astype(np.int64)


def check_quantiles(quantiles: Sequence[float], where: str) -> tuple[float, ...]:
    """Validates time quantiles in [0, 1] and returns them as a tuple of floats."""
    quantiles = tuple(float(q) for q in quantiles)
    for q in quantiles:
        if not 0.0 <= q <= 1.0:
            raise ValueError(f"{where}quantiles: each quantile must lie in [0, 1], got {q}")
    return quantiles


def validate_episodes(
    fn: str,
    score_name: str,
    score: ArrayLike,
    mask: ArrayLike,
    success: ArrayLike | None,
    task_id: ArrayLike | None,
    probability: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None, np.ndarray]:
    """Validates one metric call's inputs.

    Args:
        fn: the calling function's name (prefixes every error).
        score_name: the score argument's name (``"success_prob"``, ``"failure_score"``, ...).
        score: ``[B, T]`` (or ``[B, T, 1]``) per-step scores.
        mask: ``[B, T]`` (or ``[B, T, 1]``) bool padding mask.
        success: ``[B]`` labels in {0, 1}, or ``None`` when the metric needs none.
        task_id: ``[B]`` task ids, or ``None`` (one task).
        probability: whether the scores must lie in [0, 1].

    Returns:
        ``(score [B, T] float64, mask [B, T] bool, lengths [B], labels [B] or None, tasks [B])``.
    """
    where = f"{fn}: "
    score = check_scores(score_name, score, where)
    mask_np = to_numpy("mask", mask)
    if mask_np.ndim == 3 and mask_np.shape[-1] == 1:
        mask_np = mask_np[..., 0]
    lengths = check_mask(mask_np, score.shape, where)
    mask_np = mask_np.astype(bool)
    check_finite(score_name, score, mask_np, where, probability)
    labels = None if success is None else check_labels(success, score.shape[0], where)
    tasks = check_task_ids(task_id, score.shape[0], where)
    return score, mask_np, lengths, labels, tasks

