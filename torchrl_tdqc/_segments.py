"""Episode segmentation: where episodes start in a batch of steps, and per-episode reductions
along time.

Two layouts, one rule (an episode starts where a flag says so, or at the first row):

* ``[..., T]`` batches with ``is_init`` (time = last dim): :func:`episode_start`,
  :func:`segment_cumsum`, :func:`segment_mean`;
* flat ``[N]`` step sequences (a collector's output, a stored dataset):
  :func:`segment_bounds`, from ``is_init`` or from a change of episode id
  (:func:`id_changes`).
"""
from __future__ import annotations

import torch


def episode_start(is_init: torch.Tensor) -> torch.Tensor:
    """Index of the latest ``is_init`` at or before each step (0 if none); time = last dim."""
    steps = torch.arange(is_init.shape[-1], device=is_init.device).expand_as(is_init)
    return torch.where(is_init, steps, torch.zeros_like(steps)).cummax(-1).values


def segment_cumsum(x: torch.Tensor, is_init: torch.Tensor) -> torch.Tensor:
    """Cumulative sum of ``x`` along the last dim, restarting where ``is_init`` is True."""
    total = x.cumsum(-1)
    return total - (total - x).gather(-1, episode_start(is_init))


def segment_mean(x: torch.Tensor, is_init: torch.Tensor) -> torch.Tensor:
    """Mean of ``x[..., j]`` over ``j <= t`` since the latest ``is_init`` (time = last dim)."""
    steps = torch.arange(x.shape[-1], device=x.device).expand_as(x)
    return segment_cumsum(x, is_init) / (steps - episode_start(is_init) + 1).to(x.dtype)


def id_changes(ids: torch.Tensor) -> torch.Tensor:
    """``[N]`` bool: True where ``ids[n]`` differs from ``ids[n - 1]`` (and at ``n = 0``)."""
    ids = ids.reshape(-1)
    changes = torch.ones_like(ids, dtype=torch.bool)
    changes[1:] = ids[1:] != ids[:-1]
    return changes


def segment_bounds(starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """First rows ``[E]`` and lengths ``[E]`` of the segments of a flat ``[N]`` sequence.

    A segment begins at row 0 and wherever ``starts`` (``[N]`` or ``[N, 1]`` bool, e.g.
    ``is_init`` or :func:`id_changes`) is True.

    Examples:
        >>> first, length = segment_bounds(torch.tensor([False, False, True, False, True]))
        >>> first.tolist(), length.tolist()
        ([0, 2, 4], [2, 2, 1])
    """
    flags = starts.reshape(-1).clone()
    if flags.numel() == 0:
        empty = torch.zeros(0, dtype=torch.int64)
        return empty, empty
    flags[0] = True
    first = flags.nonzero().reshape(-1)
    end = torch.cat([first[1:], torch.tensor([flags.numel()], device=first.device)])
    return first, end - first
