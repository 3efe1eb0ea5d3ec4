"""Paired tests and rank correlations of the reports.

Every evaluation seed gives two methods the same split, so their per-seed numbers are
paired: :func:`paired_wilcoxon` takes the two paired sequences ``x[i]``, ``y[i]`` (seed ``i``).
:func:`spearman` asks whether two metrics rank (method, split) points alike.

When two methods are played on the same seeded episodes (same task variation, same seed),
their binary outcomes are paired: only the episodes where they disagree carry information
about which is better. :func:`mcnemar_exact` is the exact McNemar test on those discordant
pairs: under the null hypothesis that both methods succeed equally often, each discordant
episode is a fair coin flip, so the number won by method A is ``Binomial(b + c, 1/2)`` and the
two-sided p-value is ``min(1, 2 * P(X <= min(b, c)))``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np
from scipy import stats

__all__ = ["McNemarResult", "mcnemar_exact", "paired_wilcoxon", "spearman"]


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


@dataclass(frozen=True)
class McNemarResult:
    """The exact McNemar test of two methods' paired 0/1 outcomes.

    Attributes:
        b: episodes where A succeeds and B fails.
        c: episodes where A fails and B succeeds.
        n: matched episodes in all (concordant ones included).
        difference: ``(b - c) / n``, A's success rate minus B's over the matched episodes.
        p_value: two-sided exact binomial p-value of ``b`` among ``b + c`` at 1/2 (1.0 when
            ``b + c == 0``).
    """

    b: int
    c: int
    n: int
    difference: float
    p_value: float


def _binary(name: str, value) -> np.ndarray:
    array = np.asarray(value, dtype=float)
    if array.ndim != 1:
        raise ValueError(f"mcnemar_exact: {name} must be one-dimensional [N] paired outcomes; got shape {array.shape}.")
    if not np.isin(array, (0.0, 1.0)).all():
        raise ValueError(f"mcnemar_exact: {name} must hold 0/1 outcomes; got values {np.unique(array)[:5].tolist()}.")
    return array.astype(bool)


def mcnemar_exact(a, b) -> McNemarResult:
    """Exact two-sided McNemar test of paired binary outcomes ``a`` and ``b``.

    Args:
        a: ``[N]`` method A's outcome (0/1, bool or float) per matched episode.
        b: ``[N]`` method B's outcome on the same episodes, in the same order.

    Returns:
        :class:`McNemarResult` with the discordant counts and the p-value.

    Examples:
        >>> result = mcnemar_exact([1, 1, 1, 0, 1, 0], [0, 0, 1, 0, 0, 0])
        >>> result.b, result.c, round(result.p_value, 3)
        (3, 0, 0.25)
    """
    first, second = _binary("a", a), _binary("b", b)
    if first.shape != second.shape:
        raise ValueError(
            f"mcnemar_exact: a and b must be paired outcomes of the same episodes; got {first.shape[0]} and "
            f"{second.shape[0]} entries."
        )
    if first.shape[0] == 0:
        raise ValueError("mcnemar_exact: no matched episodes (a and b are empty).")
    wins, losses = int((first & ~second).sum()), int((~first & second).sum())
    discordant = wins + losses
    # Integer arithmetic keeps the tail exact for any number of discordant pairs.
    tail = sum(math.comb(discordant, k) for k in range(min(wins, losses) + 1))
    p_value = min(1.0, 2 * tail / 2**discordant) if discordant else 1.0
    n = int(first.shape[0])
    return McNemarResult(b=wins, c=losses, n=n, difference=(wins - losses) / n, p_value=float(p_value))
