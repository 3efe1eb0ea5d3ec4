"""Tables, paired tests and the success-versus-compute figure of the search experiment.

Everything here is arithmetic on the per-episode rows that
:func:`envs.search_experiment.evaluate_task` returns (one row per (seed, task, variation,
method): success, extra simulator steps, episode length, deviated steps): means and standard
errors over seeds, exact McNemar tests on matched episodes
(:func:`torchrl_tdqc.experiment.stats.mcnemar_exact`), the markdown table and the figure.
"""
from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from omegaconf import DictConfig

from envs.search_experiment import SearchMethod
from torchrl_tdqc.data import atomic_file
from torchrl_tdqc.experiment.stats import mcnemar_exact


def mean_se(values: Sequence[float]) -> tuple[float, float]:
    """Mean and standard error (ddof 1; NaN with one value)."""
    x = np.asarray(values, dtype=float)
    se = float(x.std(ddof=1) / math.sqrt(len(x))) if len(x) > 1 else float("nan")
    return float(x.mean()), se


def summarise(rows: list[dict], methods: Sequence[SearchMethod], tasks: Sequence[str], seeds: Sequence[int]) -> list[dict]:
    """Per method: success per task and on average, extra steps per episode, mean +- SE over seeds."""
    summary = []
    for method in methods:
        mine = [r for r in rows if r["method"] == method.name]
        entry: dict[str, Any] = dict(method=method.name)
        per_seed_avg, per_seed_extra, per_seed_searched, per_seed_len, per_seed_ms = [], [], [], [], []
        for task in tasks:
            per_seed = [np.mean([r["success"] for r in mine if r["seed"] == s and r["task"] == task]) for s in seeds]
            entry[f"success/{task}"] = mean_se(per_seed)
        for s in seeds:
            ep = [r for r in mine if r["seed"] == s]
            per_seed_avg.append(np.mean([np.mean([r["success"] for r in ep if r["task"] == t]) for t in tasks]))
            per_seed_extra.append(np.mean([r["extra_sim_steps"] for r in ep]))
            per_seed_searched.append(np.sum([r["searched_steps"] for r in ep]) / np.sum([r["length"] for r in ep]))
            per_seed_len.append(np.mean([r["length"] for r in ep]))
            # wall clock per executed step (the decision, its lookaheads, the env's step); NaN for rows without it
            per_seed_ms.append(1000 * np.sum([r.get("seconds", np.nan) for r in ep]) / np.sum([r["length"] for r in ep]))
        entry["success/average"] = mean_se(per_seed_avg)
        entry["extra_sim_steps"] = mean_se(per_seed_extra)
        entry["searched_fraction"] = mean_se(per_seed_searched)
        entry["episode_length"] = mean_se(per_seed_len)
        entry["ms_per_decision"] = mean_se(per_seed_ms)
        entry["per_seed_average"] = [float(v) for v in per_seed_avg]
        summary.append(entry)
    return summary


def paired_differences(rows: list[dict], a: str, b: str, seeds: Sequence[int]) -> dict[str, Any]:
    """Method ``a`` minus ``b``: per-seed average success difference, and matched-episode wins/losses."""
    def avg(method, s):
        ep = [r for r in rows if r["method"] == method and r["seed"] == s]
        tasks = sorted({r["task"] for r in ep})
        return np.mean([np.mean([r["success"] for r in ep if r["task"] == t]) for t in tasks])

    diff = mean_se([avg(a, s) - avg(b, s) for s in seeds])
    key = lambda r: (r["seed"], r["task"], r["episode"])  # noqa: E731
    other = {key(r): r["success"] for r in rows if r["method"] == b}
    mine = [r for r in rows if r["method"] == a]
    test = mcnemar_exact([r["success"] for r in mine], [other[key(r)] for r in mine])
    return dict(a=a, b=b, difference=diff, wins=test.b, losses=test.c, episodes=test.n, p_value=test.p_value)


def comparison_pairs(methods: Sequence[SearchMethod]) -> list[tuple[str, str]]:
    """The paired tests of the report: every method against greedy, each guided search against the
    other guides' (same threshold), against probs-entropy and against the lookahead alone, each
    threshold variant against its full search.

    Examples:
        >>> from envs.search_experiment import parse_methods
        >>> comparison_pairs(parse_methods(["greedy", "RNN-BCE", "RNN-TDQC", "RNN-TDQC@0.3"]))  # doctest: +NORMALIZE_WHITESPACE
        [('RNN-BCE', 'greedy'), ('RNN-TDQC', 'greedy'), ('RNN-TDQC@0.3', 'greedy'),
         ('RNN-TDQC', 'RNN-BCE'), ('RNN-TDQC@0.3', 'RNN-TDQC')]
    """
    names = {m.name for m in methods}
    pairs = [(m.name, "greedy") for m in methods if m.name != "greedy" and "greedy" in names]
    guided = [m for m in methods if m.kind in ("value", "q")]
    for i, a in enumerate(guided):
        for b in guided[:i]:
            if a.threshold == b.threshold:
                pairs.append((a.name, b.name))
        if a.threshold is None:
            pairs += [(a.name, m.name) for m in methods if m.kind in ("entropy", "lookahead")]
        elif a.name.partition("@")[0] in names:
            pairs.append((a.name, a.name.partition("@")[0]))
    return pairs


def _cell(value: tuple[float, float], digits: int = 2) -> str:
    mean, se = value
    return f"{mean:.{digits}f}" if math.isnan(se) else f"{mean:.{digits}f} ± {se:.{digits}f}"


def table_markdown(summary, methods, tasks, temperature: float) -> str:
    header = ["Method", *[t.replace("-v3", "") for t in tasks], "Average", "Extra sim steps / episode", "Searched steps",
              "Episode length", "Wall clock / decision (ms)"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for entry, method in zip(summary, methods):
        ms = entry.get("ms_per_decision", (float("nan"), float("nan")))  # n/a: rows written before episodes were timed
        cells = [method.display(temperature)]
        cells += [_cell(entry[f"success/{t}"]) for t in tasks]
        cells += [f"**{_cell(entry['success/average'])}**", _cell(entry["extra_sim_steps"], 0),
                  f"{100 * entry['searched_fraction'][0]:.0f}%", _cell(entry["episode_length"], 0),
                  _cell(ms, 1) if not math.isnan(ms[0]) else "n/a"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_csv(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def plot_success_vs_compute(path: Path, summary, methods, temperature: float, title: str, group: str = "unseen") -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    for entry, method in zip(summary, methods):
        (x, xe), (y, ye) = entry["extra_sim_steps"], entry["success/average"]
        marker = {"greedy": "s", "sample": "D", "entropy": "^", "lookahead": "v", "q": "*"}.get(method.kind, "o")
        ax.errorbar(x, y, xerr=None if math.isnan(xe) else xe, yerr=None if math.isnan(ye) else ye,
                    fmt=marker, capsize=3, label=method.display(temperature))
    ax.set_ylim(-0.03, 1.03)
    ax.set_xlabel("extra simulator steps per episode (lookahead)")
    ax.set_ylabel(f"success rate on {group} tasks")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    with atomic_file(path) as tmp:
        fig.savefig(tmp, format="png", dpi=130)

def results_markdown(cfg: DictConfig, group: str, tasks: Sequence[str], seeds: Sequence[int], table: str,
                     comparisons: Sequence[dict]) -> str:
    """``results.md``: the run's settings, the success table and the paired comparisons."""
    temperature = float(cfg.search.temperature)
    header = (
        f"{group.capitalize()} tasks {tasks} (split seed {cfg.split.seed}), seeds {seeds}, {cfg.episodes_per_task} episodes "
        f"per task and seed, max {cfg.max_steps} steps, M = {cfg.search.num_candidates}, "
        f"temperature {temperature:g}{', greedy action among the candidates' if cfg.search.include_greedy else ''}"
        f"{', duplicate candidates dropped' if cfg.search.get('dedupe') else ''}"
        f"{f', lookahead depth {cfg.search.depth}' if int(cfg.search.get('depth', 1)) > 1 else ''}"
        f"{f', search only at steps <= {cfg.search.search_until_step}' if cfg.search.get('search_until_step') is not None else ''}"
        f"{f', every {cfg.search.search_every} steps' if int(cfg.search.get('search_every', 1)) > 1 else ''}"
        f"{f', greedy kept unless a candidate scores more than {cfg.search.margin:g} above it' if float(cfg.search.get('margin', 0)) > 0 else ''}. "
        f"Success: mean ± standard error over seeds. Paired tests: exact McNemar on the matched episodes "
        f"(same seed, task and variation), two-sided."
    )
    lines = [f"# Value-guided action search\n\n{header}\n\n{table}\n\n## Paired differences (a - b)\n",
             "| a | b | average success difference | matched episodes a only / b only (of n) | McNemar p |",
             "|---|---|---|---|---|"]
    for c in comparisons:
        lines.append(f"| {c['a']} | {c['b']} | {_cell(c['difference'], 3)} | {c['wins']} / {c['losses']} "
                     f"(of {c['episodes']}) | {c['p_value']:.3g} |")
    markdown = "\n".join(lines) + "\n"
    return markdown

