"""Rollout-level class weights and masked means shared by the losses."""
from __future__ import annotations

import torch

__all__ = ["masked_mean", "rollout_class_weights"]


def rollout_class_weights(labels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse-frequency weights ``(w_fail, w_succ)`` with ``w_c = N / (n_c + 1)``.

    Args:
        labels: ``[N]`` one label per rollout, in {0, 1}.
    """
    labels = labels.reshape(-1).float()
    total = labels.new_tensor(float(labels.numel()))
    n_succ = (labels > 0.5).sum().to(total)
    return total / (total - n_succ + 1), total / (n_succ + 1)


def masked_mean(x: torch.Tensor, mask: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
    """``sum(w * x) / sum(w)`` over ``mask``; masked entries (even NaN) contribute nothing."""
    zero = torch.zeros((), dtype=x.dtype, device=x.device)
    w = mask.to(x.dtype) if weights is None else torch.where(mask, weights.to(x.dtype), zero)
    return torch.where(mask, x * w, zero).sum() / w.sum().clamp_min(1e-12)
