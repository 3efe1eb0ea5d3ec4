"""Plots: files written atomically, readable, carrying the numbers they show."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image
from scipy.stats import spearmanr

from torchrl_tdqc.conformal import FunctionalConformalBand, sweep_alpha
from torchrl_tdqc.metrics import sequential_brier
from torchrl_tdqc.plotting import (
    plot_brier_by_quantile,
    plot_detection_vs_alpha,
    plot_episode_band,
    plot_roc_auc_vs_brier,
)


def _check_png(path, tmp_path):
    assert path.exists() and path.suffix == ".png"
    image = np.asarray(Image.open(path).convert("L"), dtype=np.float64)
    assert image.shape[0] > 100 and image.shape[1] > 100
    assert image.std() > 5  # not a blank canvas
    assert not [p for p in tmp_path.rglob(".*") if p.is_file()]  # no temporary file left behind
    return Image.open(path).info


def test_brier_by_quantile_from_results_and_seeds(tmp_path):
    rng = np.random.default_rng(0)
    mask = np.ones((30, 10), dtype=bool)
    labels = rng.integers(0, 2, 30)
    runs = [sequential_brier(rng.uniform(size=(30, 10)), mask, labels) for _ in range(3)]
    out = plot_brier_by_quantile(
        {"random (3 seeds)": runs, "table": {0.0: 0.2, 0.5: 0.1, 1.0: 0.05}},
        tmp_path / "sub" / "brier.png",
        constant=0.25,
    )
    _check_png(out, tmp_path)
    with pytest.raises(ValueError, match="mixes different quantiles"):
        plot_brier_by_quantile({"bad": [{0.0: 0.1}, {0.5: 0.1}]}, tmp_path / "x.png")
    with pytest.raises(ValueError, match="results is empty"):
        plot_brier_by_quantile({}, tmp_path / "x.png")


def test_roc_auc_vs_brier_reports_spearman(tmp_path):
    rng = np.random.default_rng(1)
    brier = rng.uniform(0.05, 0.25, 40)
    auc = 1.0 - brier + rng.normal(0, 0.05, 40)
    auc[3] = np.nan  # dropped
    groups = ["TDQC"] * 20 + ["BCE"] * 20
    out = plot_roc_auc_vs_brier(brier, auc, tmp_path / "auc.png", groups=groups)
    info = _check_png(out, tmp_path)
    keep = np.isfinite(auc)
    rho = spearmanr(brier[keep], auc[keep]).statistic
    assert info["Description"] == f"spearman_rho={float(rho)!r} n=39"
    assert rho < -0.5
    with pytest.raises(ValueError, match="groups has 2 entries"):
        plot_roc_auc_vs_brier(brier, auc, tmp_path / "x.png", groups=["a", "b"])
    with pytest.raises(ValueError, match="brier has 40 points, roc_auc 3"):
        plot_roc_auc_vs_brier(brier, auc[:3], tmp_path / "x.png")


def test_detection_vs_alpha_and_episode_band(tmp_path):
    rng = np.random.default_rng(2)
    cal = rng.uniform(0.0, 0.4, size=(80, 15))
    ones = np.ones((80, 15), dtype=bool)
    test = np.concatenate([rng.uniform(0.0, 0.4, (40, 15)), rng.uniform(0.2, 1.0, (40, 15))])
    labels = np.r_[np.ones(40), np.zeros(40)].astype(int)
    sweep = sweep_alpha(cal, ones, test, ones, labels, alphas=(0.1, 0.2, 0.3))
    _check_png(plot_detection_vs_alpha({"method": sweep}, tmp_path / "alpha.png"), tmp_path)

    band = FunctionalConformalBand(0.1).fit(cal, ones)
    episode = np.linspace(0.1, 0.9, 25)  # longer than the band's horizon of 15
    info = _check_png(plot_episode_band(episode, band, tmp_path / "ep.png", success=False), tmp_path)
    expected = int(np.flatnonzero(episode > band.band(25))[0])
    assert info["Description"] == f"first_alarm={expected}"
    info = _check_png(plot_episode_band(np.full(5, 0.1), np.full(3, 0.5), tmp_path / "quiet.png"), tmp_path)
    assert info["Description"] == "first_alarm=-1"
    with pytest.raises(ValueError, match="non-empty finite"):
        plot_episode_band(np.array([np.nan]), np.full(3, 0.5), tmp_path / "x.png")


def test_pdf_output(tmp_path):
    out = plot_roc_auc_vs_brier([0.1, 0.2, 0.3], [0.9, 0.7, 0.8], tmp_path / "auc.pdf")
    assert out.read_bytes()[:4] == b"%PDF"
