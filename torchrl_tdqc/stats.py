"""The report's tests: paired tests over seeds, and rank correlations between metrics.

Every evaluation seed gives both methods the same split, so their per-seed numbers are
paired; :func:`paired_wilcoxon` takes the two paired sequences ``x[i]``, ``y[i]`` (seed ``i``).
:func:`spearman` asks whether two metrics rank (method, split) points alike.
"""
from __future__ import annotations

import math
from typing import Literal, Sequence

import numpy as np
from scipy import stats

__all__ = ["paired_wilcoxon", "spearman"]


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


def spearman(x: Sequence[float], y: Sequence[float]) -> tuple[float, float]:
    """``(rho, p-value)`` of scipy's Spearman rank correlation; ``(nan, nan)`` with fewer than 3 points.

    Examples:
        >>> spearman([0.1, 0.2, 0.3, 0.4], [4.0, 3.0, 2.0, 1.0])[0]
        -1.0
        >>> spearman([0.1, 0.2], [1.0, 2.0])
        (nan, nan)
    """
    if len(x) != len(y):
        raise ValueError(f"spearman: x has {len(x)} values and y {len(y)}; expected one pair per point")
    if len(x) < 3:
        return math.nan, math.nan
    res = stats.spearmanr(x, y)
    return float(res.statistic), float(res.pvalue)
