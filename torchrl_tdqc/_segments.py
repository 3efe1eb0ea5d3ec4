"""Per-episode reductions along the time dimension of ``[..., T]`` batches."""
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
