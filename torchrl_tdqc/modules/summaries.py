"""Running summaries of per-step signals over an episode so far: inputs that mean the same on every task."""
from __future__ import annotations

import math
from typing import Sequence

import torch

__all__ = ["running_summaries"]


def running_summaries(
    signals: Sequence[torch.Tensor],
    step_count: torch.Tensor,
    *,
    window: int = 10,
    budget: int = 500,
) -> torch.Tensor:
    """Per step ``t`` of ``[B, T]`` episodes (each row one episode from its step 0): every signal's
    mean over steps ``0..t`` and over the last ``window`` steps, then the elapsed time as
    ``log(1 + t) / log(1 + budget)`` and ``t / budget``.

    A recurrent predictor on the raw signals can learn which task it is on (the token distribution of
    a task is its own), which does not carry to a task it never saw; these summaries keep only how
    sure the policy is, how much it moves and how long it has run, the same quantities on every task.
    Step ``t`` reads steps ``<= t`` only, so the summaries at a step are what a monitor knows there.

    Args:
        signals: ``[B, T, F_i]`` per-step signals (float), e.g. the per-dimension token entropy.
        step_count: ``[B, T]`` the step within the episode, ``0, 1, ...`` (padding after the end is
            ignored: each step's summaries read earlier steps only).

    Keyword Args:
        window: the trailing mean's length in steps.
        budget: the step budget the elapsed time is a fraction of.

    Returns:
        ``[B, T, 2 * sum_i F_i + 2]``: the running means, the trailing means, then the two time features.

    Examples:
        >>> x = torch.tensor([[[1.0], [3.0], [5.0], [7.0]]])
        >>> out = running_summaries([x], torch.arange(4)[None], window=2, budget=3)
        >>> out[0, :, 0].tolist(), out[0, :, 1].tolist(), out[0, :, 3].tolist()
        ([1.0, 2.0, 3.0, 4.0], [1.0, 2.0, 4.0, 6.0], [0.0, 0.3333333432674408, 0.6666666865348389, 1.0])
    """
    if not signals:
        raise ValueError("running_summaries: no signals; expected at least one [B, T, F] tensor")
    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ValueError(f"running_summaries: window={window!r}; expected an int >= 1")
    if isinstance(budget, bool) or not isinstance(budget, int) or budget < 1:
        raise ValueError(f"running_summaries: budget={budget!r}; expected an int >= 1")
    shapes = {tuple(x.shape[:2]) for x in signals} | {tuple(step_count.shape)}
    if len(shapes) != 1 or step_count.dim() != 2 or any(x.dim() != 3 for x in signals):
        raise ValueError(f"running_summaries: signals {[tuple(x.shape) for x in signals]} and step_count "
                         f"{tuple(step_count.shape)}; expected [B, T, F] signals over the step_count's [B, T]")
    per_step = torch.cat([x.to(torch.float64) for x in signals], dim=-1)
    # float64 sums: a difference of running sums over 500 steps keeps the trailing means exact enough
    total = per_step.cumsum(dim=1)
    steps = torch.arange(1, per_step.shape[1] + 1, dtype=torch.float64).view(1, -1, 1)
    running = total / steps
    lagged = torch.zeros_like(total)
    if per_step.shape[1] > window:
        lagged[:, window:] = total[:, :-window]
    trailing = (total - lagged) / steps.clamp(max=window)
    t = step_count.to(torch.float64).unsqueeze(-1)
    time = torch.cat([torch.log1p(t) / math.log1p(budget), t / budget], dim=-1)
    return torch.cat([running, trailing, time], dim=-1).to(torch.float32)
