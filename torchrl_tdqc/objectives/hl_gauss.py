"""HL-Gauss projection of scalar targets onto a categorical value support."""
from __future__ import annotations

import math

import torch

__all__ = ["hl_gauss_projection"]


def hl_gauss_projection(target: torch.Tensor, support: torch.Tensor, *, sigma_ratio: float = 0.75) -> torch.Tensor:
    """Probabilities ``[..., m]`` of a Gaussian ``N(target, sigma^2)`` integrated over each bin.

    The support ``z`` is ``linspace(0, 1, m)``; bin ``i`` spans ``z_i +- w / 2`` with
    ``w = 1 / (m - 1)``, the support spacing (the authors used ``1 / m``, which does not
    match), and ``sigma = sigma_ratio * w``. Mass falling outside ``[-w/2, 1 + w/2]`` is
    renormalised away.

    Args:
        target: ``[..., 1]`` or ``[...]`` scalar targets in [0, 1].
        support: ``[m]`` evenly spaced bin centres.

    Examples:
        >>> import torch
        >>> p = hl_gauss_projection(torch.tensor([[1.0]]), torch.linspace(0, 1, 5))
        >>> p.argmax(-1).item(), round(p.sum().item(), 6)
        (4, 1.0)
    """
    if support.ndim != 1 or support.numel() < 2:
        raise ValueError(f"hl_gauss_projection: support must be 1-D with >= 2 bins, got shape {tuple(support.shape)}")
    if target.shape[-1:] == (1,):
        target = target.squeeze(-1)
    width = (support[-1] - support[0]) / (support.numel() - 1)
    sigma = sigma_ratio * width
    edges = torch.cat([support - width / 2, support[-1:] + width / 2])
    cdf = 0.5 * (1 + torch.erf((edges - target.unsqueeze(-1)) / (sigma * math.sqrt(2.0))))
    mass = cdf[..., 1:] - cdf[..., :-1]
    return mass / mass.sum(-1, keepdim=True).clamp_min(1e-12)
