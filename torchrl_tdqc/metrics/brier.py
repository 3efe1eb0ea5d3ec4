"""Brier scores of success probabilities: the sequential Brier score at time quantiles and at
each task's minimum length, and the Brier skill over each task's base rate."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from torchrl_tdqc.metrics.indexing import (
    DEFAULT_QUANTILES,
    check_time_index,
    gather_steps,
    quantile_indices,
    stop_indices,
    time_indices,
)
from torchrl_tdqc.metrics.validation import ArrayLike, check_quantiles, validate_episodes

__all__ = ["SequentialBrier", "TaskBrierSkill", "sequential_brier", "brier_skill_over_task_rate"]


@dataclass
class SequentialBrier:
    """Sequential Brier scores (lower is better).

    Attributes:
        quantiles: the time quantiles evaluated.
        pooled: ``{q: Brier over all episodes at t = min(floor(q T_i), T_i - 1)}``.
        per_task: ``{task: {q: Brier over the task's episodes}}``.
        stop_time: pooled Brier at each task's minimum length, ``t_i = min(T_k, T_i) - 1``.
        stop_time_per_task: ``{task: Brier at its stop time}``.
        task_min_length: ``{task: T_k}`` used for the stop time.
    """

    quantiles: tuple[float, ...]
    pooled: dict[float, float]
    per_task: dict[int, dict[float, float]]
    stop_time: float
    stop_time_per_task: dict[int, float]
    task_min_length: dict[int, int] = field(default_factory=dict)


def _brier(prob: np.ndarray, label: np.ndarray) -> float:
    return float(np.mean((prob - label) ** 2))


def sequential_brier(
    success_prob: ArrayLike,
    mask: ArrayLike,
    success: ArrayLike,
    task_id: ArrayLike | None = None,
    *,
    quantiles: Sequence[float] = DEFAULT_QUANTILES,
    task_min_length: Mapping[int, int] | None = None,
    time_index: str = "project",
) -> SequentialBrier:
    """Sequential Brier score at time quantiles and at each task's minimum length.

    Episode ``i`` contributes ``(f_i(t_i) - y_i) ** 2`` with the score *at* step ``t_i`` (no
    running max): ``t_i = min(floor(q T_i), T_i - 1)`` for quantile ``q``, and
    ``t_i = min(T_k, T_i) - 1`` at the stop time.

    Args:
        success_prob: ``[B, T]`` (or ``[B, T, 1]``) P(success) in [0, 1].
        mask: ``[B, T]`` bool padding mask.
        success: ``[B]`` labels in {0, 1}.
        task_id: ``[B]`` task ids; ``None`` treats the batch as one task (id 0).

    Keyword Args:
        quantiles: time quantiles in [0, 1]. Defaults to ``(0, .2, .4, .6, .8, 1.0)``.
        task_min_length: ``{task: T_k}`` for the stop time; defaults to this batch's minimum
            (pass :func:`~torchrl_tdqc.metrics.task_min_lengths` of all of a task's rollouts
            for SAFE's convention).
        time_index: ``"project"`` (``t_i = min(floor(q T_i), T_i - 1)``) or ``"safe"``
            (``t_i = round((T_i - 1) q)``), see :func:`~torchrl_tdqc.metrics.quantile_indices`.

    Examples:
        >>> import numpy as np
        >>> prob = np.array([[0.5, 0.9, 0.0], [0.5, 0.2, 0.1]])
        >>> mask = np.array([[1, 1, 0], [1, 1, 1]], dtype=bool)
        >>> res = sequential_brier(prob, mask, np.array([1, 0]), quantiles=(0.0, 1.0))
        >>> round(res.pooled[0.0], 4), round(res.pooled[1.0], 4), round(res.stop_time, 4)
        (0.25, 0.01, 0.025)
    """
    fn = "sequential_brier: "
    quantiles = check_quantiles(quantiles, fn)
    check_time_index(time_index, fn)
    prob, mask, lengths, labels, tasks = validate_episodes(
        "sequential_brier", "success_prob", success_prob, mask, success, task_id, True
    )
    if task_min_length is None:
        task_min_length = {int(k): int(lengths[tasks == k].min()) for k in np.unique(tasks)}
    stop = gather_steps(prob, stop_indices(lengths, tasks, task_min_length))
    at_q = {q: gather_steps(prob, quantile_indices(lengths, q, time_index=time_index)) for q in quantiles}
    task_list = [int(k) for k in np.unique(tasks)]
    return SequentialBrier(
        quantiles=quantiles,
        pooled={q: _brier(v, labels) for q, v in at_q.items()},
        per_task={k: {q: _brier(v[tasks == k], labels[tasks == k]) for q, v in at_q.items()} for k in task_list},
        stop_time=_brier(stop, labels),
        stop_time_per_task={k: _brier(stop[tasks == k], labels[tasks == k]) for k in task_list},
        task_min_length={int(k): int(v) for k, v in task_min_length.items()},
    )


@dataclass
class TaskBrierSkill:
    """Brier skill over each task's base rate: what a predictor adds beyond knowing the task.

    Attributes:
        skill: ``1 - brier / base_brier`` (``nan`` when ``base_brier == 0``); > 0 means the
            predictor beats the per-task base-rate predictor, 0 ties it, < 0 loses to it.
        brier: Brier of the predictor at the chosen time, over all episodes.
        base_brier: Brier of the predictor that outputs ``base_rate[task of i]`` for episode ``i``.
        per_task: ``{task: 1 - brier_k / base_brier_k}`` (``nan`` where ``base_brier_k == 0``).
        base_rate: ``{task: the rate used}``.
        oracle_tasks: tasks whose rate was taken from the evaluated episodes themselves.
    """

    skill: float
    brier: float
    base_brier: float
    per_task: dict[int, float]
    base_rate: dict[int, float]
    oracle_tasks: list[int]


def _skill(brier: float, base: float) -> float:
    return 1.0 - brier / base if base > 0 else math.nan


def brier_skill_over_task_rate(
    success_prob: ArrayLike,
    mask: ArrayLike,
    success: ArrayLike,
    task_id: ArrayLike | None = None,
    *,
    base_rate: Mapping[int, float] | None = None,
    at: float | str = "stop",
    task_min_length: Mapping[int, int] | None = None,
    time_index: str = "project",
) -> TaskBrierSkill:
    """Brier skill score against the per-task base-rate predictor, at one time.

    ``skill = 1 - sum_i (f_i(t_i) - y_i)^2 / sum_i (r_{k(i)} - y_i)^2`` with ``t_i`` as in
    :func:`scores_at` and ``r_k`` the base rate of task ``k``. Unlike a skill over one pooled
    rate, a predictor gets no credit for telling easy tasks from hard ones: it must read the
    episode.

    Which rate: ``base_rate[k]`` where given (for tasks seen in training, their training
    success rate: what a monitor of that task knows beforehand). A task missing from
    ``base_rate`` (or all tasks, with ``None``) gets the *oracle* rate, the success rate of its
    evaluated episodes: no method knows it for an unseen task, so ``skill > 0`` there means the
    history adds more than knowing the task's true rate. The oracle rate is the best constant
    per task, so on those tasks ``skill <= 0`` for any predictor constant within a task.

    Args:
        success_prob: ``[B, T]`` (or ``[B, T, 1]``) P(success) in [0, 1].
        mask: ``[B, T]`` bool padding mask.
        success: ``[B]`` labels in {0, 1}.
        task_id: ``[B]`` task ids; ``None``: one task.

    Keyword Args:
        base_rate: ``{task: rate in [0, 1]}``; tasks not in it get the oracle rate.
        at: ``"stop"`` (each task's minimum length, the default), ``"end"`` or a time quantile.
        task_min_length: ``{task: T_k}`` for ``"stop"``; defaults to this batch's minimum.
        time_index: the quantile convention for a quantile ``at`` (see :func:`sequential_brier`).

    Examples:
        >>> import numpy as np
        >>> prob = np.array([[0.9], [0.1], [0.6], [0.4]])
        >>> mask = np.ones((4, 1), dtype=bool)
        >>> res = brier_skill_over_task_rate(prob, mask, np.array([1, 0, 1, 0]), np.array([0, 0, 1, 1]))
        >>> round(res.skill, 4), res.oracle_tasks   # squared errors 0.02 + 0.32 against 0.5 + 0.5
        (0.66, [0, 1])
        >>> round(brier_skill_over_task_rate(prob, mask, np.array([1, 0, 1, 0]), np.array([0, 0, 1, 1]),
        ...                                  base_rate={0: 0.5, 1: 0.9}).per_task[1], 4)   # 0.32 vs 0.82
        0.6098
    """
    fn = "brier_skill_over_task_rate"
    prob, mask, lengths, labels, tasks = validate_episodes(fn, "success_prob", success_prob, mask, success, task_id, True)
    prob = gather_steps(prob, time_indices(lengths, tasks, at, task_min_length, f"{fn}: ", time_index))
    task_list = [int(k) for k in np.unique(tasks)]
    given = {} if base_rate is None else {int(k): float(v) for k, v in base_rate.items()}
    bad = {k: v for k, v in given.items() if not 0.0 <= v <= 1.0}
    if bad:
        raise ValueError(f"{fn}: base_rate must lie in [0, 1], got {bad}")
    oracle = [k for k in task_list if k not in given]
    rates = {k: given[k] if k in given else float(labels[tasks == k].mean()) for k in task_list}
    base = np.array([rates[int(k)] for k in tasks])
    squared, base_squared = (prob - labels) ** 2, (base - labels) ** 2
    return TaskBrierSkill(
        skill=_skill(float(squared.mean()), float(base_squared.mean())),
        brier=float(squared.mean()),
        base_brier=float(base_squared.mean()),
        per_task={k: _skill(float(squared[tasks == k].mean()), float(base_squared[tasks == k].mean()))
                  for k in task_list},
        base_rate=rates,
        oracle_tasks=oracle,
    )

