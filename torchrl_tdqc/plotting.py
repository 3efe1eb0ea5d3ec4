"""Figures of the evaluation: Brier over time, ROC-AUC against Brier, TPR/FPR against alpha,
and one episode's failure score with its conformal band.

Every function draws on a fresh :class:`matplotlib.figure.Figure` with the Agg canvas (no
display, no global ``pyplot`` state), writes the file atomically
(:func:`torchrl_tdqc.data.atomic_file`) and returns its path. The format follows the path's
suffix (``.png``, ``.pdf``, ...).
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Mapping, Sequence, Union

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from scipy.stats import spearmanr

from torchrl_tdqc.conformal import AlphaSweep, FunctionalConformalBand
from torchrl_tdqc.data.storage import atomic_file
from torchrl_tdqc.metrics import ArrayLike, SequentialBrier
from torchrl_tdqc.metrics.validation import to_numpy

__all__ = [
    "plot_brier_by_quantile",
    "plot_roc_auc_vs_brier",
    "plot_detection_vs_alpha",
    "plot_episode_band",
]

BrierInput = Union[SequentialBrier, Mapping[float, float], Sequence[SequentialBrier], Sequence[Mapping[float, float]]]


def _save(fig: Figure, path: str | os.PathLike, dpi: int, description: str = "") -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    # The numbers behind a figure ride in its metadata, so a file can be checked without eyes.
    metadata = {".png": {"Description": description}, ".pdf": {"Subject": description}}.get(path.suffix.lower())
    with atomic_file(path) as tmp:
        # the temporary name has no suffix: the format comes from the destination's
        fig.savefig(tmp, format=path.suffix.lstrip(".").lower() or None, dpi=dpi, bbox_inches="tight",
                    metadata=metadata if description else None)
    return path


def _colours(n: int) -> list:
    """``n`` colours: tab10 up to 10, tab20 up to 20; past 20 the colours repeat."""
    from matplotlib import colormaps

    cmap = colormaps["tab10" if n <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n)]


def _legend(ax) -> None:
    """A legend inside the axes when short, to their right when it would cover the data."""
    handles, _ = ax.get_legend_handles_labels()
    if len(handles) <= 4:
        ax.legend(fontsize="small")
    else:
        ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0)


def _brier_curve(value: BrierInput, name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(quantiles, mean, std)`` from one result or a list of results (one per seed)."""
    runs = [value] if isinstance(value, (SequentialBrier, Mapping)) else list(value)
    if not runs:
        raise ValueError(f"plot_brier_by_quantile: method {name!r} has no results")
    tables = [run.pooled if isinstance(run, SequentialBrier) else dict(run) for run in runs]
    quantiles = sorted(tables[0])
    for table in tables[1:]:
        if sorted(table) != quantiles:
            raise ValueError(f"plot_brier_by_quantile: method {name!r} mixes different quantiles across runs")
    values = np.array([[table[q] for q in quantiles] for table in tables], dtype=np.float64)
    return np.array(quantiles), values.mean(axis=0), values.std(axis=0)


def plot_brier_by_quantile(
    results: Mapping[str, BrierInput],
    path: str | os.PathLike,
    *,
    constant: float | BrierInput | None = None,
    title: str = "Sequential Brier score by time quantile",
    dpi: int = 120,
) -> Path:
    """Brier score against the time quantile ``q``, one line per method (lower is better).

    Args:
        results: ``{method: result}`` where a result is a :class:`~torchrl_tdqc.metrics.SequentialBrier`
            (its ``pooled`` table), a ``{q: brier}`` mapping, or a list of either (one per seed:
            the line is the mean, the shaded area +- one std).
        path: output file.

    Keyword Args:
        constant: the constant predictor's Brier (a float, drawn as a dotted horizontal line,
            or a result, drawn as a dotted line over quantiles).
        title, dpi: figure title and resolution.

    Examples:
        >>> import tempfile, os
        >>> out = plot_brier_by_quantile({"TDQC": {0.0: 0.24, 0.5: 0.15, 1.0: 0.05}},
        ...                              os.path.join(tempfile.mkdtemp(), "brier.png"), constant=0.24)
        >>> out.exists()
        True
    """
    if not results:
        raise ValueError("plot_brier_by_quantile: results is empty")
    fig = Figure(figsize=(6.0, 4.0))
    ax = fig.add_subplot()
    for (name, value), colour in zip(results.items(), _colours(len(results))):
        q, mean, std = _brier_curve(value, name)
        (line,) = ax.plot(q, mean, marker="o", color=colour, label=name)
        if np.any(std > 0):
            ax.fill_between(q, mean - std, mean + std, color=line.get_color(), alpha=0.15)
    if constant is not None:
        if isinstance(constant, (int, float)):
            ax.axhline(float(constant), color="black", linestyle=":", label=f"constant ({float(constant):.3f})")
        else:
            q, mean, _ = _brier_curve(constant, "constant")
            ax.plot(q, mean, color="black", linestyle=":", label="constant")
    ax.set_xlabel("time quantile q (t = floor(q T_i))")
    ax.set_ylabel("Brier score")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    _legend(ax)
    return _save(fig, path, dpi)


def plot_roc_auc_vs_brier(
    brier: ArrayLike,
    roc_auc: ArrayLike,
    path: str | os.PathLike,
    *,
    groups: Sequence[str] | None = None,
    title: str = "ROC-AUC vs Brier score",
    dpi: int = 120,
) -> Path:
    """Scatter of ROC-AUC against Brier (one point per method x seed x split), a dashed least-squares
    line and Spearman's rho (``scipy.stats.spearmanr``) in the title.

    Args:
        brier: ``[N]`` Brier scores (e.g. at the stop time).
        roc_auc: ``[N]`` ROC-AUC values (e.g. at the per-task minimum length); NaN points are dropped.
        path: output file.

    Keyword Args:
        groups: ``[N]`` labels (e.g. ``"TDQC / unseen"``); points of a group share a colour.
        title, dpi: figure title (rho is appended) and resolution.

    Examples:
        >>> import tempfile, os
        >>> out = plot_roc_auc_vs_brier([0.2, 0.15, 0.1], [0.6, 0.7, 0.8],
        ...                             os.path.join(tempfile.mkdtemp(), "auc.png"))
        >>> out.suffix
        '.png'
    """
    x = to_numpy("brier", brier).astype(np.float64).reshape(-1)
    y = to_numpy("roc_auc", roc_auc).astype(np.float64).reshape(-1)
    if x.shape != y.shape:
        raise ValueError(f"plot_roc_auc_vs_brier: brier has {x.size} points, roc_auc {y.size}")
    labels = np.array(["all"] * x.size if groups is None else list(groups), dtype=object)
    if labels.size != x.size:
        raise ValueError(f"plot_roc_auc_vs_brier: groups has {labels.size} entries for {x.size} points")
    keep = np.isfinite(x) & np.isfinite(y)
    x, y, labels = x[keep], y[keep], labels[keep]
    if x.size < 2:
        raise ValueError("plot_roc_auc_vs_brier: need at least 2 finite points")
    rho = float(spearmanr(x, y).statistic) if np.ptp(x) > 0 and np.ptp(y) > 0 else math.nan
    fig = Figure(figsize=(5.5, 4.5))
    ax = fig.add_subplot()
    names = list(dict.fromkeys(labels.tolist()))
    for i, (group, colour) in enumerate(zip(names, _colours(len(names)))):
        sel = labels == group
        marker = "osD^v"[(i // 20) % 5]
        ax.scatter(x[sel], y[sel], s=22, alpha=0.8, color=colour, marker=marker, label=None if groups is None else group)
    if np.ptp(x) > 0:
        slope, intercept = np.polyfit(x, y, 1)
        grid = np.linspace(x.min(), x.max(), 50)
        ax.plot(grid, slope * grid + intercept, "k--", linewidth=1)
    ax.set_xlabel("Brier score (lower is better)")
    ax.set_ylabel("ROC-AUC (higher is better)")
    ax.set_title(f"{title}\nSpearman rho = {rho:.3f}")
    ax.grid(alpha=0.3)
    if groups is not None:
        _legend(ax)
    return _save(fig, path, dpi, description=f"spearman_rho={rho!r} n={x.size}")


def plot_detection_vs_alpha(
    sweeps: AlphaSweep | Mapping[str, AlphaSweep],
    path: str | os.PathLike,
    *,
    title: str = "Early stopping: TPR and FPR vs alpha",
    dpi: int = 120,
) -> Path:
    """TPR and FPR of the functional band against the miscoverage level ``alpha``.

    The dotted diagonal ``FPR = alpha`` is the guarantee's bound for exchangeable successful
    episodes (unseen tasks may break exchangeability and cross it).

    Args:
        sweeps: one :class:`~torchrl_tdqc.conformal.AlphaSweep` or ``{method: sweep}``.
        path: output file.

    Examples:
        >>> import tempfile, os
        >>> import numpy as np
        >>> from torchrl_tdqc.conformal import sweep_alpha
        >>> rng = np.random.default_rng(0)
        >>> ones = np.ones((60, 10), dtype=bool)
        >>> sweep = sweep_alpha(rng.uniform(0, .5, (60, 10)), ones, rng.uniform(0, 1, (60, 10)), ones,
        ...                     np.arange(60) % 2, alphas=(0.2, 0.3))
        >>> plot_detection_vs_alpha(sweep, os.path.join(tempfile.mkdtemp(), "alpha.png")).exists()
        True
    """
    if isinstance(sweeps, AlphaSweep):
        sweeps = {"": sweeps}
    if not sweeps:
        raise ValueError("plot_detection_vs_alpha: sweeps is empty")
    fig = Figure(figsize=(6.0, 4.0))
    ax = fig.add_subplot()
    top = 0.0
    for (name, sweep), colour in zip(sweeps.items(), _colours(len(sweeps))):
        prefix = f"{name} " if name else ""
        (line,) = ax.plot(sweep.alphas, sweep.tpr, marker="o", color=colour, label=f"{prefix}TPR")
        ax.plot(sweep.alphas, sweep.fpr, marker="s", linestyle="--", color=line.get_color(), label=f"{prefix}FPR")
        top = max(top, float(np.max(sweep.alphas)))
    ax.plot([0, top], [0, top], color="grey", linestyle=":", label="FPR = alpha")
    ax.set_xlabel("alpha")
    ax.set_ylabel("rate")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    _legend(ax)
    return _save(fig, path, dpi)


def plot_episode_band(
    failure_score: ArrayLike,
    band: FunctionalConformalBand | ArrayLike,
    path: str | os.PathLike,
    *,
    success: bool | None = None,
    title: str | None = None,
    dpi: int = 120,
) -> Path:
    """One episode's failure score ``[T]`` with its band ``delta_t``, the band's mean curve
    (when a fitted band is given) and the first alarm (``failure_score > delta_t``).

    Args:
        failure_score: ``[T]`` (or ``[T, 1]``) failure scores of one episode (unpadded).
        band: a fitted :class:`~torchrl_tdqc.conformal.FunctionalConformalBand` or a ``[T']`` band
            (its last value repeats past ``T'``).
        path: output file.

    Keyword Args:
        success: the episode's label, shown in the title.

    Examples:
        >>> import tempfile, os
        >>> import numpy as np
        >>> out = plot_episode_band(np.linspace(0.1, 0.9, 20), np.full(20, 0.5),
        ...                         os.path.join(tempfile.mkdtemp(), "ep.png"), success=False)
        >>> out.exists()
        True
    """
    score = to_numpy("failure_score", failure_score).astype(np.float64).reshape(-1)
    if score.size == 0 or not np.isfinite(score).all():
        raise ValueError("plot_episode_band: failure_score must be a non-empty finite [T] curve")
    mean = None
    if isinstance(band, FunctionalConformalBand):
        values = band.band(score.size)
        mean = band.mean_[np.minimum(np.arange(score.size), band.mean_.size - 1)]
    else:
        values = to_numpy("band", band).astype(np.float64).reshape(-1)
        if values.size == 0:
            raise ValueError("plot_episode_band: band is empty")
        values = values[np.minimum(np.arange(score.size), values.size - 1)]
    steps = np.arange(score.size)
    above = np.flatnonzero(score > values)
    fig = Figure(figsize=(6.0, 3.8))
    ax = fig.add_subplot()
    ax.plot(steps, score, label="failure score 1 - f(h_t)")
    ax.plot(steps, values, color="tab:red", label="band delta_t")
    if mean is not None:
        ax.plot(steps, mean, color="tab:red", linestyle=":", alpha=0.6, label="band mean mu(t)")
    if above.size:
        ax.axvline(above[0], color="black", linestyle="--", linewidth=1, label=f"first alarm (t = {above[0]})")
        ax.scatter([above[0]], [score[above[0]]], color="black", zorder=3)
    label = "" if success is None else (" (success)" if success else " (failure)")
    ax.set_title(title or f"Failure score and conformal band{label}")
    ax.set_xlabel("step t")
    ax.set_ylabel("failure score")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    first = int(above[0]) if above.size else -1
    return _save(fig, path, dpi, description=f"first_alarm={first}")
