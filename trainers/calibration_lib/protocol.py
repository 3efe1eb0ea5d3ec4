"""The paper's protocol as job lists: a tuning grid on tuning seeds, then frozen evaluation.

1. :func:`tuning_jobs`: every learned method x every grid point x every tuning seed
   (val-seen numbers only);
2. :func:`select_hparams`: per method, the grid point with the best mean val-seen
   selection metric over the tuning seeds (Brier at stop time, lower; ROC-AUC for SAFE-MLP,
   higher); ties go to the first grid point;
3. :func:`eval_jobs`: every method x every evaluation seed with its frozen
   hyperparameters, plus the failed-episode ablation's variants.
"""
from __future__ import annotations

import itertools
import math
from typing import Any, Mapping, Sequence

import numpy as np

from .jobs import Job
from .methods import MethodSpec

__all__ = ["grid_points", "tuning_jobs", "select_hparams", "eval_jobs"]


def grid_points(grid: Mapping[str, Sequence[Any]] | None) -> list[dict[str, Any]]:
    """The product of a ``{name: [values]}`` grid, in order (``[{}]`` for an empty grid).

    Examples:
        >>> grid_points({"lr": [1e-3, 3e-3], "batch_episodes": [32]})
        [{'lr': 0.001, 'batch_episodes': 32}, {'lr': 0.003, 'batch_episodes': 32}]
    """
    if not grid:
        return [{}]
    names = list(grid)
    for name in names:
        if isinstance(grid[name], (str, bytes)) or not isinstance(grid[name], Sequence) or not grid[name]:
            raise ValueError(f"tuning.grid.{name}={grid[name]!r}; expected a non-empty list of values")
    return [dict(zip(names, values)) for values in itertools.product(*(list(grid[n]) for n in names))]


def tuning_jobs(
    specs: Sequence[MethodSpec], seeds: Sequence[int], grid: Mapping[str, Sequence[Any]] | None, **common: Any
) -> list[Job]:
    """Jobs of the tuning phase: learned methods only, one per (seed, method, grid point).

    A method whose ``hparams_from`` source is also listed is not tuned: it reuses the source's choice.
    """
    points = grid_points(grid)
    names = {s.name for s in specs}
    return [
        Job(phase="tune", seed=int(seed), method=spec.name, hparams=dict(point), **common)
        for seed in seeds
        for spec in specs
        if spec.trained and spec.hparams_from not in names
        for point in points
    ]


def select_hparams(
    specs: Sequence[MethodSpec], results: Sequence[Mapping[str, Any]], default: Mapping[str, Any],
    select_by: str | None = None,
) -> tuple[dict[str, dict[str, Any]], list[dict[str, Any]]]:
    """Frozen hyperparameters per method, and the tuning table (every grid point's mean score).

    Methods without tuning results (untrained ones, or tuning disabled) get ``default`` for
    learned methods and ``{}`` otherwise. ``select_by`` (``train.select_by``) replaces each
    method's own metric, as it does for early stopping (``"brier"`` only for methods with a Brier).
    """
    chosen: dict[str, dict[str, Any]] = {}
    table: list[dict[str, Any]] = []
    names = {s.name for s in specs}
    for spec in sorted(specs, key=lambda s: s.hparams_from in names):
        if not spec.trained:
            chosen[spec.name] = {}
            continue
        if spec.hparams_from in names:
            chosen[spec.name] = dict(chosen[spec.hparams_from])
            continue
        rows = [r for r in results if r["method"] == spec.name]
        if not rows:
            chosen[spec.name] = dict(default)
            continue
        chosen_by = select_by if select_by is not None and (select_by != "brier" or spec.has_brier) else spec.select_by
        metric = "brier_stop" if chosen_by == "brier" else chosen_by
        points: list[dict[str, Any]] = []
        for r in rows:
            if r["hparams"] not in points:
                points.append(r["hparams"])
        best, best_score = None, math.inf
        for point in points:
            values = [r["splits"]["val_seen"][metric] for r in rows if r["hparams"] == point]
            finite = [v for v in values if not math.isnan(v)]
            mean = float(np.mean(finite)) if finite else math.nan
            score = mean if chosen_by == "brier" else -mean
            table.append({"method": spec.name, "hparams": dict(point), "metric": f"val_seen {metric}",
                          "mean": mean, "seeds": [int(r["seed"]) for r in rows if r["hparams"] == point]})
            if not math.isnan(score) and score < best_score:
                best, best_score = point, score
        chosen[spec.name] = dict(best if best is not None else points[0])
    return {spec.name: chosen[spec.name] for spec in specs}, table


def eval_jobs(
    specs: Sequence[MethodSpec],
    seeds: Sequence[int],
    hparams: Mapping[str, Mapping[str, Any]],
    *,
    failed_fractions: Sequence[float] = (1.0,),
    failed_methods: Sequence[str] = (),
    **common: Any,
) -> list[Job]:
    """Jobs of the evaluation phase, seed-major; ablation variants after the main jobs of a seed."""
    jobs = []
    for seed in seeds:
        for spec in specs:
            jobs.append(Job(phase="eval", seed=int(seed), method=spec.name, hparams=dict(hparams[spec.name]), **common))
        for fraction in failed_fractions:
            if float(fraction) >= 1.0:
                continue
            for spec in specs:
                if spec.name in failed_methods:
                    jobs.append(
                        Job(phase="eval", seed=int(seed), method=spec.name, hparams=dict(hparams[spec.name]),
                            failed_fraction=float(fraction), variant=f"failed_fraction={float(fraction):g}", **common)
                    )
    return jobs
