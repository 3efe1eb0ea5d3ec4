"""Rollout-level class weights and masked means shared by the losses."""
from __future__ import annotations

import torch

__all__ = ["check_class_weights", "masked_mean", "rollout_class_weights"]


def check_class_weights(class_weights, where: str):
    """``"balanced"``, ``None`` or a float tensor ``[w_fail, w_succ]`` of finite weights >= 0, not both 0.

    Raises:
        TypeError: anything else (a list, a tuple, a number): wrap it in ``torch.tensor``.
        ValueError: an unknown string, a wrong shape, or negative / non-finite / all-zero weights.
    """
    if class_weights is None or (isinstance(class_weights, str) and class_weights == "balanced"):
        return class_weights
    if isinstance(class_weights, str):
        raise ValueError(f"{where}: class_weights={class_weights!r}; expected 'balanced', a tensor or None")
    if not isinstance(class_weights, torch.Tensor):
        raise TypeError(
            f"{where}: class_weights is a {type(class_weights).__name__} ({class_weights!r}); expected 'balanced', "
            "None or a float tensor [w_fail, w_succ], e.g. torch.tensor([1.0, 2.0])"
        )
    if class_weights.shape != (2,) or not class_weights.is_floating_point():
        raise ValueError(
            f"{where}: class_weights tensor has shape {tuple(class_weights.shape)} and dtype {class_weights.dtype}; "
            "expected a float tensor [2] = [w_fail, w_succ]"
        )
    if not bool(torch.isfinite(class_weights).all()) or bool((class_weights < 0).any()) or not bool(
        (class_weights > 0).any()
    ):
        raise ValueError(
            f"{where}: class_weights={class_weights.tolist()}; expected finite weights >= 0, not both 0"
        )
    return class_weights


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
