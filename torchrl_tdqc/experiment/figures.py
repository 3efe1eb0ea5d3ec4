"""The paper's figures from evaluation results, drawn by ``torchrl_tdqc.plotting``.

- ``brier_by_quantile_<split>.png``: Brier against the time quantile per learned method (mean
  +- std over seeds) with the constant predictor's line;
- ``roc_auc_vs_brier.png``: ROC-AUC against Brier at stop time, one point per (learned
  method, split, seed), Spearman rho in the title;
- ``ece_vs_brier.png``: ECE against Brier, one point per (method, split, quantile) seed mean;
- ``tpr_fpr_vs_alpha_<split>.png``: the functional band's TPR and FPR against alpha (seed means)
  for the TDQC methods and their BCE twins;
- ``episode_band.png``: one unseen episode's failure score with its band.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from torchrl_tdqc.conformal import AlphaSweep
from torchrl_tdqc.experiment.evaluation import BandExample, ConformalResult
from torchrl_tdqc.experiment.jobs import JobResult
from torchrl_tdqc.plotting import (
    plot_brier_by_quantile,
    plot_detection_vs_alpha,
    plot_episode_band,
    plot_roc_auc_vs_brier,
)

from torchrl_tdqc.experiment.methods import Method
from torchrl_tdqc.experiment.report import as_methods, split_title

__all__ = ["draw_figures"]


def _main(results: Sequence[JobResult]) -> list[JobResult]:
    return [r for r in results if r.variant is None and r.phase == "eval"]


def _mean_sweep(sweeps: Sequence[ConformalResult]) -> AlphaSweep | None:
    """Seed-mean TPR/FPR/detection time over sweeps that share their alphas."""
    sweeps = [s for s in sweeps if s.alphas]
    if not sweeps:
        return None
    alphas = sweeps[0].alphas
    sweeps = [s for s in sweeps if s.alphas == alphas]
    mean = lambda key: np.nanmean(np.array([getattr(s, key) for s in sweeps], dtype=np.float64), axis=0)  # noqa: E731
    tpr, fpr = mean("tpr"), mean("fpr")
    return AlphaSweep(
        alphas=np.asarray(alphas, dtype=np.float64), tpr=tpr, fpr=fpr, tnr=1 - fpr, fnr=1 - tpr,
        balanced_accuracy=(tpr + 1 - fpr) / 2, mean_detection_time=mean("detection_time"), bands=[],
    )


def _outcome(example: BandExample) -> str:
    label = "succeeded" if example.success else "failed"
    stop = example.stopped_at
    return f"episode {label}, " + ("never stopped" if stop is None else f"stopped at step {stop}")


def draw_figures(
    results: Sequence[JobResult],
    methods: Sequence[Method | str],
    splits: Sequence[str],
    out_dir: str | Path,
    *,
    example_method: str | None = None,
) -> dict[str, str]:
    """Draws every figure it has data for; returns ``{figure name: path}``.

    ``methods`` are the methods given to :func:`~torchrl_tdqc.experiment.protocol.run_protocol` (a registry
    name stands for its spec); results of other methods are not drawn."""
    out_dir = Path(out_dir)
    by_name = {m.name: m for m in as_methods(methods)}
    results = [r for r in _main(results) if r.method in by_name]
    paths: dict[str, str] = {}
    for split in splits:
        curves: dict[str, list[dict[float, float]]] = {}
        constant = None
        for name, spec in by_name.items():
            runs = [
                dict(r.splits[split]["brier_q"])
                for r in results
                if r.method == name and split in r.splits and "brier_q" in r.splits[split]
            ]
            if not runs:
                continue
            if spec.family == "constant":
                constant = runs
            elif spec.trained:  # as the paper's figure: learned methods, constant line
                curves[spec.display] = runs
        if curves:
            path = plot_brier_by_quantile(
                curves, out_dir / f"brier_by_quantile_{split.replace(':', '_')}.png", constant=constant,
                title=f"Sequential Brier by time quantile ({split_title(split)} tasks)",
            )
            paths[f"brier_by_quantile_{split}"] = str(path)

    brier, roc, groups = [], [], []
    for r in results:
        spec = by_name[r.method]
        if not (spec.trained and spec.has_brier):
            continue
        for split in splits:
            values = r.splits.get(split, {})
            if "brier_stop" in values:
                brier.append(values["brier_stop"])
                roc.append(values["roc_auc"])
                groups.append(f"{spec.name} / {split_title(split)}")
    if len(brier) >= 3:
        paths["roc_auc_vs_brier"] = str(plot_roc_auc_vs_brier(
            brier, roc, out_dir / "roc_auc_vs_brier.png", groups=groups,
            title="ROC-AUC vs Brier at stop time (learned methods x splits x seeds)",
        ))

    ece, brier_q, ece_groups = [], [], []
    for r in results:
        spec = by_name[r.method]
        if not spec.has_brier:
            continue
        for split in splits:
            values = r.splits.get(split, {})
            for q, b in values.get("brier_q", {}).items():
                ece.append(values["ece_q"][q])
                brier_q.append(b)
                ece_groups.append(split_title(split))
    if len(ece) >= 3:
        # the scatter helper puts the first argument on x: Brier, and ECE on y
        paths["ece_vs_brier"] = str(plot_roc_auc_vs_brier(
            brier_q, ece, out_dir / "ece_vs_brier.png", groups=ece_groups,
            title="ECE (y) vs sequential Brier (x), all methods x quantiles x seeds",
        ))

    for split in splits:
        sweeps = {}
        for name, spec in by_name.items():
            runs = [r.conformal[split] for r in results if r.method == name and split in r.conformal]
            sweep = _mean_sweep(runs)
            # the TDQC methods and their BCE twins (the ablations would crowd the figure)
            if sweep is not None and (spec.twin or any(s.twin == name for s in by_name.values())) and (
                not spec.ablation
            ):
                sweeps[name] = sweep
        if sweeps:
            paths[f"tpr_fpr_vs_alpha_{split}"] = str(plot_detection_vs_alpha(
                sweeps, out_dir / f"tpr_fpr_vs_alpha_{split.replace(':', '_')}.png",
                title=f"Functional CP early stopping on {split_title(split)} tasks (mean over seeds)",
            ))

    candidates = [r for r in results if "unseen" in r.conformal and r.conformal["unseen"].example is not None]
    preferred = [r for r in candidates if r.method == example_method] or [
        r for r in candidates if by_name[r.method].trained
    ] or candidates
    if preferred:
        r = min(preferred, key=lambda r: r.seed)
        ex = r.conformal["unseen"].example
        paths["episode_band"] = str(plot_episode_band(
            np.asarray(ex.failure_score), np.asarray(ex.band), out_dir / "episode_band.png",
            success=bool(ex.success),
            title=f"{by_name[r.method].display}, seed {r.seed}, unseen episode {ex.episode} "
                  f"(task {ex.task_id}), alpha={ex.alpha:g}\n{_outcome(ex)}",
        ))
    return paths
