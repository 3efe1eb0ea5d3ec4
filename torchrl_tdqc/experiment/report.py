"""From per-(seed, method) results to the paper's tables, paired tests and correlations.

Inputs are the :class:`~torchrl_tdqc.experiment.jobs.JobResult` of :func:`torchrl_tdqc.experiment.jobs.run_job` (evaluation
phase) and the methods they are of (:class:`~torchrl_tdqc.experiment.methods.Method` objects, a user's own
included; a registry name stands for its :class:`~torchrl_tdqc.experiment.methods.MethodSpec`); everything
here is arithmetic on them, no training. Means and standard
deviations are over evaluation seeds; the standard deviation is the sample one
(``ddof=1``), ``nan`` with a single seed.
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
from pathlib import Path
from collections import defaultdict
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import torch

from torchrl_tdqc.experiment.evaluation import CONVENTIONS, within_task_metric
from torchrl_tdqc.experiment.jobs import JobResult, SplitName, failed_fraction_variant
from torchrl_tdqc.experiment.methods import METHODS, Method
from torchrl_tdqc.metrics import SELECTION_METRICS
from torchrl_tdqc.experiment.stats import paired_wilcoxon, spearman

__all__ = [
    "SPLIT_TITLES",
    "as_methods",
    "collect",
    "metric_table",
    "table_markdown",
    "table_csv",
    "paired_tests",
    "tests_markdown",
    "spearman_roc_vs_brier",
    "quantile_table",
    "spearman_ece_vs_brier",
    "failed_fraction_table",
    "build_report",
    "plain",
    "write_json",
]

# Rows that are never bold: the baseline and the references are yardsticks, not monitors.
_NOT_RANKED = tuple(dict.fromkeys(s.group for s in METHODS.values() if s.family in ("constant", "reference")))

#: What each within-task readout reads, for the tables' titles.
READOUT_WORDS = {
    "at_time": "the failure score at that step",
    "max_so_far": "the running max of the failure score",
    "smoothed": "the failure score's trailing 10-step mean",
    "first_step": "the failure score at step 0",
}

#: Column titles of the evaluated splits.
SPLIT_TITLES = {"val_seen": "Seen", "unseen": "Unseen"}


def as_methods(methods: Iterable[Method | str]) -> list[Method]:
    """``methods`` as :class:`~torchrl_tdqc.experiment.methods.Method` objects: a name is the registry's method."""
    out = []
    for m in methods:
        if not isinstance(m, Method):
            if m not in METHODS:
                raise ValueError(f"methods: {m!r} is not a registry method; pass the Method object itself "
                                 f"(the one given to run_protocol), or one of {list(METHODS)}")
            m = METHODS[m]
        out.append(m)
    return out


def split_title(split: str) -> str:
    """A split's name in the tables (``"val_seen"``: ``"Seen"``, ``"cross:mt5x"``: ``"Cross-suite mt5x"``)."""
    if split in SPLIT_TITLES:
        return SPLIT_TITLES[split]
    try:
        name = SplitName.parse(split)
    except ValueError:
        return split  # a set this module does not name (a user's own) reads as it is
    return f"Cross-suite {name.suite}" if name.other_suite else split


def _finite(values: Iterable[float]) -> list[float]:
    return [float(v) for v in values if v is not None and not math.isnan(float(v))]


def mean_std(values: Sequence[float]) -> tuple[float, float, int]:
    """``(mean, sample std, n)`` of the finite values; ``nan`` where undefined."""
    vals = _finite(values)
    if not vals:
        return math.nan, math.nan, 0
    std = float(np.std(vals, ddof=1)) if len(vals) > 1 else math.nan
    return float(np.mean(vals)), std, len(vals)


def collect(results: Sequence[JobResult], metric: str, *, variant: str | None = None) -> dict:
    """``{method: {split: {seed: value}}}`` of one metric of the evaluation results.

    ``metric`` is a key of each split's metrics (``"brier_stop"``, ``"roc_auc"``, ...);
    ``variant`` restricts to the results of one ablation variant (``None``: the main one).
    """
    out: dict[str, dict[str, dict[int, float]]] = defaultdict(lambda: defaultdict(dict))
    for res in results:
        if res.variant != variant:
            continue
        for split, values in res.splits.items():
            if metric in values:
                out[res.method][split][int(res.seed)] = values[metric]
    return out


def metric_table(
    results: Sequence[JobResult],
    metric: str,
    methods: Sequence[Method | str],
    splits: Sequence[str],
    *,
    scale: float = 1.0,
    variant: str | None = None,
) -> list[dict[str, Any]]:
    """Rows ``{"method", "display", "group", <split>: (mean, std, n)}``; ``None`` where undefined."""
    values = collect(results, metric, variant=variant)
    rows = []
    for spec in as_methods(methods):
        name = spec.name
        row: dict[str, Any] = {"method": name, "display": spec.display, "group": spec.group}
        for split in splits:
            per_seed = values.get(name, {}).get(split, {})
            mean, std, n = mean_std([v * scale for v in per_seed.values()])
            row[split] = None if n == 0 else (mean, std, n)
        rows.append(row)
    return rows


def _cell(cell: tuple[float, float, int] | None, digits: int) -> str:
    if cell is None:
        return "-"
    mean, std, _ = cell
    if math.isnan(std):
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} ± {std:.{digits}f}"


def table_markdown(
    rows: Sequence[Mapping[str, Any]], splits: Sequence[str], *, title: str, arrow: str, digits: int = 3,
    best: str = "min",
) -> str:
    """A markdown table in the paper's layout: group | method | one column per split; best in bold."""
    bests = {}
    for split in splits:
        means = [r[split][0] for r in rows if r[split] is not None and r["group"] not in _NOT_RANKED]
        means = _finite(means)
        if means:
            bests[split] = min(means) if best == "min" else max(means)
    header = "| | Method | " + " | ".join(f"{split_title(s)} {arrow}" for s in splits) + " |"
    lines = [f"**{title}**", "", header, "|---|---|" + "---|" * len(splits)]
    previous_group = None
    for r in rows:
        group = r["group"] if r["group"] != previous_group else ""
        previous_group = r["group"]
        cells = []
        for split in splits:
            text = _cell(r[split], digits)
            if r[split] is not None and split in bests and r["group"] not in _NOT_RANKED and (
                round(r[split][0], digits) == round(bests[split], digits)
            ):
                text = f"**{text}**"
            cells.append(text)
        lines.append(f"| {group} | {r['display']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table_csv(rows: Sequence[Mapping[str, Any]], splits: Sequence[str], *, metric: str) -> str:
    """CSV: ``metric, method, display, group, <split>_mean, <split>_std, <split>_n`` per row."""
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["metric", "method", "display", "group"] + [f"{s}_{k}" for s in splits for k in ("mean", "std", "n")])
    for r in rows:
        cells = []
        for s in splits:
            cells += ["", "", 0] if r[s] is None else [f"{r[s][0]:.6f}", f"{r[s][1]:.6f}", r[s][2]]
        writer.writerow([metric, r["method"], r["display"], r["group"]] + cells)
    return buf.getvalue()


# ----------------------------------------------------------------------------------------
# Paired tests over seeds
# ----------------------------------------------------------------------------------------
def paired_tests(
    results: Sequence[JobResult],
    pairs: Sequence[tuple[str, str]],
    splits: Sequence[str],
    *,
    variant: str | None = None,
) -> list[dict[str, Any]]:
    """Wilcoxon signed-rank tests over seeds of each TDQC method against its BCE twin.

    For the Brier at stop time (lower is better) and the ROC-AUC (higher is better), on each
    split: the seeds where both have a value, the mean paired difference (TDQC - BCE), how
    many seeds TDQC wins, the two-sided p-value and the one-sided p-value for "TDQC is
    better". With ``n`` seeds the smallest two-sided p-value of the exact test is
    ``2 / 2**n`` (0.25 with 3 seeds): few seeds cannot show significance.
    """
    out = []
    for metric in (SELECTION_METRICS["brier"], SELECTION_METRICS["roc_auc"]):
        values = collect(results, metric.key, variant=variant)
        for method, twin in pairs:
            for split in splits:
                a, b = values.get(method, {}).get(split, {}), values.get(twin, {}).get(split, {})
                seeds = sorted(s for s in set(a) & set(b) if not (math.isnan(a[s]) or math.isnan(b[s])))
                x, y = [a[s] for s in seeds], [b[s] for s in seeds]
                wins = sum(metric.better(xi, yi) for xi, yi in zip(x, y))
                out.append(
                    {
                        "metric": metric.key,
                        "split": split,
                        "method": method,
                        "twin": twin,
                        "seeds": seeds,
                        "n": len(seeds),
                        "mean_difference": float(np.mean(np.subtract(x, y))) if seeds else math.nan,
                        "wins": int(wins),
                        "p_two_sided": paired_wilcoxon(x, y, alternative="two-sided") if seeds else math.nan,
                        "p_one_sided": paired_wilcoxon(x, y, alternative=metric.alternative) if seeds else math.nan,
                        "alternative": f"TDQC {'>' if metric.higher_is_better else '<'} twin",
                    }
                )
    return out


def _p(value: float) -> str:
    return "n/a" if value is None or math.isnan(value) else f"{value:.3g}"


def tests_markdown(tests: Sequence[Mapping[str, Any]]) -> str:
    lines = [
        "**Wilcoxon signed-rank over seeds: TDQC method vs its BCE twin**",
        "",
        "| Metric | Split | TDQC method | BCE twin | n seeds | mean diff (TDQC - twin) | TDQC wins | p two-sided | p one-sided (TDQC better) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for t in tests:
        lines.append(
            f"| {t['metric']} | {split_title(t['split'])} | {t['method']} | {t['twin']} | {t['n']} | "
            f"{t['mean_difference']:+.4f} | {t['wins']}/{t['n']} | {_p(t['p_two_sided'])} | {_p(t['p_one_sided'])} |"
        )
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------
# Correlations
# ----------------------------------------------------------------------------------------
def spearman_roc_vs_brier(
    results: Sequence[JobResult], methods: Sequence[Method | str], splits: Sequence[str]
) -> dict[str, Any]:
    """Spearman rho between ROC-AUC and Brier at stop time over (learned method, split) seed means.

    As the paper's figure: one point per learned method with a Brier score and per split.
    """
    brier = collect(results, "brier_stop")
    roc = collect(results, "roc_auc")
    points = []
    for spec in as_methods(methods):
        m = spec.name
        if not (spec.trained and spec.has_brier):
            continue
        for s in splits:
            b, r = mean_std(brier.get(m, {}).get(s, {}).values())[0], mean_std(roc.get(m, {}).get(s, {}).values())[0]
            if not (math.isnan(b) or math.isnan(r)):
                points.append({"method": m, "split": s, "brier": b, "roc_auc": r})
    rho, p = spearman([q["brier"] for q in points], [q["roc_auc"] for q in points])
    return {"points": points, "rho": rho, "p_value": p}


def quantile_table(
    results: Sequence[JobResult], metric: str, methods: Sequence[Method | str], splits: Sequence[str]
) -> dict[str, dict[str, dict[str, tuple[float, float, int]]]]:
    """``{method: {split: {q: (mean, std, n)}}}`` of a per-quantile metric (``"brier_q"``, ``"ece_q"``)."""
    out: dict[str, dict[str, dict[str, tuple[float, float, int]]]] = {}
    names = {m.name for m in as_methods(methods)}
    for res in results:
        if res.variant is not None or res.method not in names:
            continue
        for split in splits:
            per_q = res.splits.get(split, {}).get(metric)
            if per_q is None:
                continue
            for q, v in per_q.items():
                out.setdefault(res.method, {}).setdefault(split, {}).setdefault(q, []).append(v)
    return {
        m: {s: {q: mean_std(v) for q, v in per_q.items()} for s, per_q in per_split.items()}
        for m, per_split in out.items()
    }


def spearman_ece_vs_brier(
    results: Sequence[JobResult], methods: Sequence[Method | str], splits: Sequence[str]
) -> dict[str, Any]:
    """Spearman rho between ECE and sequential Brier over (method, split, time quantile) seed means."""
    brier = quantile_table(results, "brier_q", methods, splits)
    ece = quantile_table(results, "ece_q", methods, splits)
    points = []
    for spec in as_methods(methods):
        m = spec.name
        if not spec.has_brier:
            continue
        for s in splits:
            for q, (b, _, _) in brier.get(m, {}).get(s, {}).items():
                e = ece.get(m, {}).get(s, {}).get(q)
                if e is not None and not (math.isnan(b) or math.isnan(e[0])):
                    points.append({"method": m, "split": s, "quantile": float(q), "brier": b, "ece": e[0]})
    rho, p = spearman([q["brier"] for q in points], [q["ece"] for q in points])
    return {"points": points, "rho": rho, "p_value": p}


def failed_fraction_table(
    results: Sequence[JobResult], methods: Sequence[Method | str], fractions: Sequence[float], split: str = "unseen"
) -> tuple[str, list[dict[str, Any]]]:
    """The paper's failed-trajectory ablation: Brier and ROC-AUC on ``split`` per kept fraction."""
    rows = []
    lines = [
        f"**Failed-episode ablation ({split_title(split)} tasks): training with a fraction of the failed episodes**",
        "",
        "| Method | Failed traj. % | Brier ↓ | ROC-AUC ↑ |",
        "|---|---|---|---|",
    ]
    for spec in as_methods(methods):
        m = spec.name
        for f in fractions:
            variant = failed_fraction_variant(f)
            brier = mean_std(collect(results, "brier_stop", variant=variant).get(m, {}).get(split, {}).values())
            roc = mean_std([v * 100 for v in collect(results, "roc_auc", variant=variant).get(m, {}).get(split, {}).values()])
            rows.append({"method": m, "fraction": f, "brier": brier, "roc_auc": roc})
            b = "-" if brier[2] == 0 else _cell(brier, 3)
            r = "-" if roc[2] == 0 else _cell(roc, 2)
            lines.append(f"| {spec.display} | {round(100 * f)}% | {b} | {r} |")
    return "\n".join(lines), rows


def pooled_within_markdown(
    results: Sequence[JobResult], methods: Sequence[Method | str], splits: Sequence[str], *,
    within_task_readout: str = "at_time",
) -> tuple[str, list[dict[str, Any]]]:
    """Pooled and within-task numbers side by side, per split: ROC-AUC x 100 pooled | within
    tasks (read through ``within_task_readout``), Brier | Brier skill over the per-task base
    rate (seed means ± std)."""
    within = within_task_metric(within_task_readout)
    methods = as_methods(methods)
    columns = (("roc_auc", 100.0, 2), (within, 100.0, 2), ("brier_stop", 1.0, 3),
               ("brier_skill_task", 1.0, 3))
    tables = {metric: metric_table(results, metric, methods, splits, scale=scale) for metric, scale, _ in columns}
    titles = ("ROC-AUC pooled ↑", "ROC-AUC within tasks ↑", "Brier ↓", "Brier skill over task rate ↑")
    header = "| | Method | " + " | ".join(f"{split_title(s)}: {t}" for s in splits for t in titles) + " |"
    lines = [
        "**Pooled against within-task numbers** (ROC-AUC x 100 at the per-task minimum length: pooled, "
        "from the running max of the failure score; within tasks, averaged over tasks with both outcomes, "
        f"from {READOUT_WORDS[within_task_readout]}; Brier at stop time and its skill over each task's base "
        "rate: the seen-train rate on seen tasks, the oracle rate of the evaluated episodes on unseen ones; "
        "mean ± std over evaluation seeds)",
        "",
        header,
        "|---|---|" + "---|" * (len(splits) * len(columns)),
    ]
    rows, previous_group = [], None
    for i, spec in enumerate(methods):
        name = spec.name
        group = spec.group if spec.group != previous_group else ""
        previous_group = spec.group
        cells, row = [], {"method": name, "display": spec.display, "group": spec.group}
        for split in splits:
            for metric, _, digits in columns:
                cell = tables[metric][i][split]
                row[f"{split}:{'roc_auc_task_mean' if metric == within else metric}"] = cell
                cells.append(_cell(cell, digits))
        rows.append(row)
        lines.append(f"| {group} | {spec.display} | " + " | ".join(cells) + " |")
    return "\n".join(lines), rows


# ----------------------------------------------------------------------------------------
# The whole report
# ----------------------------------------------------------------------------------------
def ece_quantile_markdown(
    results: Sequence[JobResult], methods: Sequence[Method | str], splits: Sequence[str]
) -> tuple[str, str]:
    """Brier and ECE by time quantile side by side (seed means), markdown and CSV."""
    methods = as_methods(methods)
    brier = quantile_table(results, "brier_q", methods, splits)
    ece = quantile_table(results, "ece_q", methods, splits)
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["method", "split", "quantile", "brier_mean", "brier_std", "ece_mean", "ece_std", "n"])
    lines = [
        "**Sequential Brier / ECE (12 bins) by time quantile, mean over seeds**",
        "",
    ]
    for split in splits:
        qs = None
        for m in (spec.name for spec in methods):
            if m in brier and split in brier[m]:
                qs = list(brier[m][split])
                break
        if not qs:
            continue
        lines += [f"*{split_title(split)}* (cells: Brier / ECE)", "",
                  "| Method | " + " | ".join(f"q={q:g}" for q in qs) + " |", "|---|" + "---|" * len(qs)]
        for spec in methods:
            m = spec.name
            if m not in brier or split not in brier[m]:
                continue
            cells = []
            for q in qs:
                b, e = brier[m][split].get(q), ece[m][split].get(q)
                cells.append(f"{b[0]:.3f} / {e[0]:.3f}")
                writer.writerow([m, split, f"{q:g}", f"{b[0]:.6f}", f"{b[1]:.6f}", f"{e[0]:.6f}", f"{e[1]:.6f}", b[2]])
            lines.append(f"| {spec.display} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines), buf.getvalue()


def build_report(
    results: Sequence[JobResult],
    *,
    methods: Sequence[Method | str],
    splits: Sequence[str],
    pairs: Sequence[tuple[str, str]],
    failed_fractions: Sequence[float] = (1.0,),
    failed_methods: Sequence[Method | str] = (),
    within_task_readout: str = "at_time",
) -> tuple[str, dict[str, Any], dict[str, str]]:
    """``(markdown, summary, files)``: the printed report, the aggregate numbers for
    ``results.json`` and ``{file name: text}`` of the CSV/markdown tables.

    The within-task ROC-AUC columns read each episode's failure score at its task's minimum
    length through ``within_task_readout`` (``evaluation.conventions.within_task_readout``: the
    score at that step, its running max or its trailing mean); the pooled ROC-AUC keeps the
    paper's running max. ``roc_auc_task_mean_by_readout.md`` has every readout side by side.

    ``methods`` (and ``failed_methods``) are the methods given to
    :func:`~torchrl_tdqc.experiment.protocol.run_protocol` (a registry name stands for its spec), in table order."""
    files: dict[str, str] = {}
    methods = as_methods(methods)
    by_name = {m.name: m for m in methods}
    failed_methods = [by_name.get(m, m) if isinstance(m, str) else m for m in failed_methods]
    brier_rows = metric_table(results, "brier_stop", methods, splits)
    roc_rows = metric_table(results, "roc_auc", methods, splits, scale=100.0)
    brier_md = table_markdown(brier_rows, splits, title="Brier score at stop time (mean ± std over evaluation seeds)",
                              arrow="↓", digits=3, best="min")
    roc_md = table_markdown(roc_rows, splits, title="ROC-AUC x 100 at the per-task minimum length "
                            "(failure = positive; mean ± std over evaluation seeds)", arrow="↑", digits=2, best="max")
    files["brier_table.md"], files["roc_auc_table.md"] = brier_md + "\n", roc_md + "\n"
    files["brier_table.csv"] = table_csv(brier_rows, splits, metric="brier_stop")
    files["roc_auc_table.csv"] = table_csv(roc_rows, splits, metric="roc_auc_x100")
    # per-task ROC-AUC, averaged over tasks with both outcomes: no credit for telling tasks apart
    task_rows = metric_table(results, within_task_metric(within_task_readout), methods, splits, scale=100.0)
    task_md = table_markdown(task_rows, splits, title="ROC-AUC x 100 within tasks (per-task ROC-AUC at the minimum "
                             f"length from {READOUT_WORDS[within_task_readout]}, averaged over tasks with both "
                             "outcomes)", arrow="↑", digits=2, best="max")
    files["roc_auc_task_mean_table.md"] = task_md + "\n"
    files["roc_auc_task_mean_table.csv"] = table_csv(task_rows, splits, metric="roc_auc_task_mean_x100")
    skill_rows = metric_table(results, "brier_skill_task", methods, splits)
    skill_md = table_markdown(skill_rows, splits, title="Brier skill over each task's base rate at stop time "
                              "(1 - Brier / Brier of the per-task rate: seen-train rate on seen tasks, oracle rate "
                              "of the evaluated episodes on unseen tasks; > 0: the history adds to knowing the "
                              "task)", arrow="↑", digits=3, best="max")
    files["brier_skill_task_table.md"] = skill_md + "\n"
    files["brier_skill_task_table.csv"] = table_csv(skill_rows, splits, metric="brier_skill_task")
    side_md, side_rows = pooled_within_markdown(results, methods, splits, within_task_readout=within_task_readout)
    files["pooled_vs_within_task.md"] = side_md + "\n"
    # which score the within-task ranking is read from: each readout at the stop time, and step 0
    readout_rows = {name: metric_table(results, within_task_metric(name), methods, splits, scale=100.0)
                    for name in CONVENTIONS["within_task_readout"]}
    readout_rows["first_step"] = metric_table(results, "roc_auc_task_mean_first_step", methods, splits, scale=100.0)
    files["roc_auc_task_mean_by_readout.md"] = "\n\n".join(
        table_markdown(rows, splits, title=f"ROC-AUC x 100 within tasks, from {READOUT_WORDS[name]}"
                       + (" (the tables' readout)" if name == within_task_readout else ""),
                       arrow="↑", digits=2, best="max")
        for name, rows in readout_rows.items()
    ) + "\n"
    tests = paired_tests(results, pairs, splits)
    tests_md = tests_markdown(tests)
    files["paired_tests.md"] = tests_md + "\n"
    roc_brier = spearman_roc_vs_brier(results, methods, splits)
    ece_brier = spearman_ece_vs_brier(results, methods, splits)
    ece_md, ece_csv = ece_quantile_markdown(results, methods, splits)
    files["brier_ece_by_quantile.md"], files["brier_ece_by_quantile.csv"] = ece_md + "\n", ece_csv
    corr_md = (
        f"Spearman rho, ROC-AUC vs Brier at stop time over (learned method, split) seed means: "
        f"{roc_brier['rho']:.3f} (p = {_p(roc_brier['p_value'])}, {len(roc_brier['points'])} points)\n\n"
        f"Spearman rho, ECE vs sequential Brier over (method, split, quantile) seed means: "
        f"{ece_brier['rho']:.3f} (p = {_p(ece_brier['p_value'])}, {len(ece_brier['points'])} points)"
    )
    sections = [brier_md, roc_md, task_md, skill_md, side_md, tests_md, corr_md, ece_md]
    summary: dict[str, Any] = {
        "brier_table": brier_rows,
        "roc_auc_table": roc_rows,
        "roc_auc_task_mean_table": task_rows,
        "brier_skill_task_table": skill_rows,
        "pooled_vs_within_task": side_rows,
        "within_task_readout": within_task_readout,
        "roc_auc_task_mean_by_readout": readout_rows,
        "paired_tests": tests,
        "spearman_roc_auc_vs_brier": roc_brier,
        "spearman_ece_vs_brier": ece_brier,
        "brier_by_quantile": quantile_table(results, "brier_q", methods, splits),
        "ece_by_quantile": quantile_table(results, "ece_q", methods, splits),
    }
    if any(float(f) < 1.0 for f in failed_fractions) and failed_methods:
        ff_md, ff_rows = failed_fraction_table(results, failed_methods, failed_fractions)
        files["failed_fraction_table.md"] = ff_md + "\n"
        summary["failed_fraction_table"] = ff_rows
        sections.append(ff_md)
    return "\n\n".join(sections) + "\n", summary, files


def _key(key: Any) -> str:
    # a time quantile reads as the config wrote it: 0, 0.2, 1
    return f"{key:g}" if isinstance(key, float) else str(key)


def plain(value: Any) -> Any:
    """``value`` with every dataclass (:class:`~torchrl_tdqc.experiment.jobs.JobResult`, ...) as a dict of its
    fields, numpy and torch scalars and arrays as Python numbers and lists, and dict keys as strings
    (quantiles ``0``, ``0.2``); ``nan`` stays ``nan``. The one conversion results go through, at the edge.

    Examples:
        >>> import numpy as np
        >>> plain({"brier_q": {0.0: np.float64(0.25), 1.0: 0.5}, "per_task": {3: [np.int64(1)]}})
        {'brier_q': {'0': 0.25, '1': 0.5}, 'per_task': {'3': [1]}}
    """
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {_key(k): plain(v) for k, v in value.items()}
    if isinstance(value, list):
        return [plain(v) for v in value]
    if isinstance(value, tuple):
        return tuple(plain(v) for v in value)
    if isinstance(value, (np.ndarray, torch.Tensor)):
        return plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def _json_safe(value: Any) -> Any:
    # JSON has no nan: an undefined number (a one-class split's ROC-AUC) is written as null
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def write_json(path: str | Path, content: Any) -> Path:
    """Writes :func:`plain` ``(content)`` as indented JSON, non-finite numbers as ``null``; returns the path."""
    path = Path(path)
    path.write_text(json.dumps(_json_safe(plain(content)), indent=1, default=str))
    return path
