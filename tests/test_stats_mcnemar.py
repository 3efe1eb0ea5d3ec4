"""Exact McNemar (torchrl_tdqc.experiment.stats.mcnemar_exact) against scipy's exact binomial test."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import binomtest

from torchrl_tdqc.experiment.stats import mcnemar_exact


def _paired(b: int, c: int, both: int, neither: int, rng) -> tuple[np.ndarray, np.ndarray]:
    """Outcomes of A and B with exactly b (A only), c (B only) and the concordant counts, shuffled."""
    a = np.array([1] * b + [0] * c + [1] * both + [0] * neither)
    other = np.array([0] * b + [1] * c + [1] * both + [0] * neither)
    order = rng.permutation(len(a))
    return a[order], other[order]


@pytest.mark.parametrize(
    "b, c, both, neither",
    [(3, 0, 1, 2), (12, 3, 40, 25), (7, 7, 10, 0), (0, 9, 5, 5), (1, 0, 0, 0), (30, 18, 60, 72), (25, 2, 0, 153)],
)
def test_counts_and_p_value_match_scipy_binomtest(b, c, both, neither):
    a, other = _paired(b, c, both, neither, np.random.default_rng(b * 100 + c))
    result = mcnemar_exact(a, other)
    assert (result.b, result.c, result.n) == (b, c, b + c + both + neither)
    assert result.difference == pytest.approx((a.mean() - other.mean()))
    assert result.p_value == pytest.approx(binomtest(b, b + c, 0.5).pvalue, rel=1e-12)
    # Swapping the methods swaps b and c and keeps the two-sided p-value.
    swapped = mcnemar_exact(other, a)
    assert (swapped.b, swapped.c) == (c, b) and swapped.p_value == pytest.approx(result.p_value, rel=1e-12)


def test_no_discordant_pairs_gives_p_one():
    result = mcnemar_exact([1, 0, 1], [True, False, True])
    assert (result.b, result.c, result.p_value, result.difference) == (0, 0, 1.0, 0.0)


@pytest.mark.parametrize(
    "a, b, match",
    [
        ([1, 0], [1, 0, 1], "same episodes"),
        ([1, 0.5], [1, 0], "0/1 outcomes"),
        ([[1, 0]], [[1, 0]], "one-dimensional"),
        ([], [], "no matched episodes"),
    ],
)
def test_bad_outcomes_are_named(a, b, match):
    with pytest.raises(ValueError, match=match):
        mcnemar_exact(a, b)
