"""The transfer curve: unseen-task metrics against the number of tasks the predictors trained on.

Each point is one run of the calibration protocol with ``split.num_seen_tasks = n``; for a seed
the unseen tasks and each kept task's episodes do not depend on ``n``
(:func:`torchrl_tdqc.data.split_by_task`), so the curve shows what more training tasks buy.
:func:`transfer_table` reads the points' ``results.json`` summaries, checks that every point held
out the same tasks, and :func:`plot_transfer_curve` draws one panel a metric.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Mapping, Sequence

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from torchrl_tdqc.plotting import _save

__all__ = ["TRANSFER_METRICS", "unseen_tasks_by_seed", "transfer_table", "transfer_markdown", "plot_transfer_curve"]

#: ``(summary table, column title, higher is better)`` of each metric on the curve, all on unseen tasks.
TRANSFER_METRICS: dict[str, tuple[str, str, bool]] = {
    "brier": ("brier_table", "Brier", False),
    "brier_skill_task": ("brier_skill_task_table", "Brier skill over the task's rate", True),
    "roc_auc": ("roc_auc_table", "pooled ROC-AUC", True),
    "roc_auc_task_mean": ("roc_auc_task_mean_table", "within-task ROC-AUC", True),
}


def unseen_tasks_by_seed(results: Mapping[str, Any]) -> dict[int, list[int]]:
    """``{evaluation seed: unseen task ids}`` of one run's ``results.json`` (its evaluation jobs)."""
    found: dict[int, list[int]] = {}
    for job in results["jobs"]["eval"]:
        tasks = sorted(int(t) for t in job["unseen_tasks"])
        if found.setdefault(int(job["seed"]), tasks) != tasks:
            raise ValueError(f"seed {job['seed']}: the jobs of one run held out different tasks")
    return found


def transfer_table(points: Mapping[int, Mapping[str, Any]], methods: Sequence[str]) -> list[dict[str, Any]]:
    """One row per (number of training tasks, method): each metric's mean and std over the evaluation seeds.

    Args:
        points: ``{n: results.json content}`` of the runs with ``split.num_seen_tasks = n``.
        methods: registry names, in row order (a method a run skipped is left out of its point).

    Returns:
        rows ``{"num_seen_tasks", "method", "display", "<metric>": [mean, std, seeds]}`` for each metric of
        :data:`TRANSFER_METRICS`, sorted by ``n`` then ``methods``.

    Raises:
        ValueError: two points held out different tasks on some seed (the curve would compare other tasks).

    Examples:
        >>> def run(n, brier):
        ...     jobs = [{"seed": 1, "unseen_tasks": [3, 4]}]
        ...     tables = {t: [{"method": "m", "display": "M", "unseen": [brier, 0.0, 1]}]
        ...               for t, _, _ in TRANSFER_METRICS.values()}
        ...     return {"jobs": {"eval": jobs}, "summary": tables}
        >>> [row["brier"][0] for row in transfer_table({2: run(2, 0.3), 5: run(5, 0.2)}, ["m"])]
        [0.3, 0.2]
    """
    held_out = {n: unseen_tasks_by_seed(result) for n, result in points.items()}
    reference_n = min(held_out)
    for n, by_seed in held_out.items():
        if by_seed != held_out[reference_n]:
            raise ValueError(f"the transfer curve's points hold out different unseen tasks: n={reference_n} "
                             f"{held_out[reference_n]}, n={n} {by_seed}; every point needs the same split seeds")
    rows = []
    for n in sorted(points):
        summary = points[n]["summary"]
        by_metric = {metric: {row["method"]: row for row in summary[table]}
                     for metric, (table, _, _) in TRANSFER_METRICS.items()}
        for method in methods:
            if method not in by_metric["brier"]:
                continue
            row: dict[str, Any] = {"num_seen_tasks": int(n), "method": method,
                                   "display": by_metric["brier"][method]["display"]}
            for metric, rows_of in by_metric.items():
                row[metric] = list(rows_of[method]["unseen"]) if method in rows_of else [math.nan, math.nan, 0]
            rows.append(row)
    return rows


def _cell(value: Sequence[float], scale: float) -> str:
    mean, std = value[0], value[1]
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "-"
    digits = 1 if scale == 100 else 3
    std_text = "" if std is None or (isinstance(std, float) and math.isnan(std)) else f" ± {std:.{digits}f}"
    return f"{mean:.{digits}f}{std_text}"


def transfer_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """The transfer table as markdown: one line per (n, method), unseen-task metrics as mean ± std."""
    head = "| training tasks | Method | " + " | ".join(
        f"Unseen {title} {'↑' if up else '↓'}" for _, title, up in TRANSFER_METRICS.values()) + " |"
    lines = [head, "|" + "---|" * (2 + len(TRANSFER_METRICS))]
    for row in rows:
        cells = [_cell(row[m], 100 if "roc" in m else 1) for m in TRANSFER_METRICS]
        lines.append(f"| {row['num_seen_tasks']} | {row['display']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_transfer_curve(rows: Sequence[Mapping[str, Any]], path: str | os.PathLike, *, dpi: int = 120) -> Path:
    """One panel per metric of :data:`TRANSFER_METRICS`: its unseen mean (± std over seeds) against ``n``.

    Returns:
        the path written (atomically; the format follows its suffix; the plotted numbers ride in its metadata).
    """
    methods = list(dict.fromkeys(row["method"] for row in rows))
    fig = Figure(figsize=(4.0 * len(TRANSFER_METRICS), 3.6))
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, len(TRANSFER_METRICS))
    for ax, (metric, (_, title, up)) in zip(axes, TRANSFER_METRICS.items()):
        for method in methods:
            mine = sorted((r for r in rows if r["method"] == method), key=lambda r: r["num_seen_tasks"])
            ns = [r["num_seen_tasks"] for r in mine]
            means = [math.nan if r[metric][0] is None else r[metric][0] for r in mine]
            stds = [0.0 if r[metric][1] is None or math.isnan(r[metric][1]) else r[metric][1] for r in mine]
            line, = ax.plot(ns, means, marker="o", label=mine[0]["display"] if mine else method)
            ax.fill_between(ns, [m - s for m, s in zip(means, stds)], [m + s for m, s in zip(means, stds)],
                            color=line.get_color(), alpha=0.12, linewidth=0)
        ax.set_xlabel("training tasks")
        ax.set_title(f"unseen {title} ({'higher' if up else 'lower'} is better)", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path, dpi, description=json.dumps(
        [{k: row[k] for k in ("num_seen_tasks", "method", *TRANSFER_METRICS)} for row in rows]))
