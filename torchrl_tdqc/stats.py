"""Paired tests over seeds: is one method better than another on the same splits?

Every evaluation seed gives both methods the same split, so their per-seed numbers are
paired; the tests here take the two paired sequences ``x[i]``, ``y[i]`` (seed ``i``).
"""
from __future__ import annotations

import math
from typing import Literal, Sequence

import numpy as np
from scipy import stats

__all__ = ["paired_wilcoxon"]


def paired_wilcoxon(
    x: Sequence[float], y: Sequence[float], *, alternative: Literal["two-sided", "less", "greater"] = "two-sided"
) -> float:
    """The p-value of scipy's Wilcoxon signed-rank test of ``x - y`` (``nan`` when undefined).

    With ``n`` pairs the exact test's smallest two-sided p-value is ``2 / 2**n`` (0.25 with 3
    seeds): few seeds cannot show significance. No pair, or all differences zero, gives ``nan``.

    Args:
        x, y: paired values, one per seed (``[n]``).

    Keyword Args:
        alternative: ``"less"``: ``x`` tends to be smaller than ``y``; ``"greater"``; or ``"two-sided"``.

    Examples:
        >>> round(paired_wilcoxon([0.1, 0.2, 0.3, 0.4], [0.2, 0.3, 0.4, 0.5], alternative="less"), 4)
        0.0625
        >>> paired_wilcoxon([0.1], [0.1])
        nan
    """
    if len(x) != len(y):
        raise ValueError(f"paired_wilcoxon: x has {len(x)} values and y {len(y)}; expected one pair per seed")
    diff = np.asarray(x, dtype=float) - np.asarray(y, dtype=float)
    if len(diff) == 0 or np.all(diff == 0):
        return math.nan
    return float(stats.wilcoxon(x, y, alternative=alternative).pvalue)
