"""Which signals rank the episodes of a task the predictor never saw.

A monitor deployed on a new task must tell its failing episodes from its successful ones with
nothing learned about that task. :func:`signal_transfer_table` asks that of simple per-episode
signals, no training involved: each :class:`EpisodeSignal` reduces an episode's first ``T_k``
steps (``T_k`` its task's shortest episode: the window in which the protocol reads its
within-task ROC-AUC, before any episode of the task has ended) to one number. Its direction
(does a higher value mean success?) is chosen on the tuning seeds' *seen* tasks; the table then
reports its within-task ROC-AUC on each evaluation seed's *unseen* tasks in that direction, so
no unseen label chooses anything. A signal at 50 carries nothing across tasks; one near a
learned predictor's within-task ROC-AUC is what the predictor reads.

:data:`TOKEN_SIGNALS` and :data:`ACTION_SIGNALS` read the trajectory contract's optional keys of
any token policy; a benchmark adds signals of its own state (MetaWorld's: :mod:`envs.signals`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from sklearn.metrics import roc_auc_score
from tensordict import TensorDictBase

from torchrl_tdqc.data import episode_index, split_by_task

__all__ = [
    "EpisodeSignal",
    "TOKEN_SIGNALS",
    "ACTION_SIGNALS",
    "episode_signal_values",
    "within_task_auc",
    "signal_transfer_table",
    "signal_transfer_markdown",
]


@dataclass(frozen=True)
class EpisodeSignal:
    """One number per episode from its first steps.

    Attributes:
        name: short name (table rows, ``results.json``).
        description: what it measures, for the table.
        keys: the per-step dataset keys it reads.
        reduce: ``{key: array [L, *shape]}`` of one episode's first ``L >= 1`` steps -> a float.
        kind: ``"tokens"``, ``"action"``, ``"state"`` or ``"features"`` (what a monitor needs access to).
        shapes: the per-step shape a key must have, for a signal that reads a layout (e.g. MetaWorld's
            39-dim observation); keys not listed take any shape.
    """

    name: str
    description: str
    keys: tuple[str, ...]
    reduce: Callable[[Mapping[str, np.ndarray]], float]
    kind: str
    shapes: Mapping[str, tuple[int, ...]] | None = None

    def missing_input(self, td: TensorDictBase) -> str | None:
        """Why ``td`` cannot feed this signal (a missing key, a per-step shape of another layout), or ``None``."""
        present = set(td.keys(include_nested=True, leaves_only=True))
        for key in self.keys:
            if key not in present:
                return f"signal {self.name!r} reads {key!r}, which the dataset does not have"
            want = (self.shapes or {}).get(key)
            if want is not None and tuple(td.get(key).shape[1:]) != tuple(want):
                return (f"signal {self.name!r} reads {key!r} with per-step shape {tuple(want)}; the dataset's is "
                        f"{tuple(td.get(key).shape[1:])}")
        return None


def _early_late(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    quarter = max(1, len(x) // 4)
    return x[:quarter], x[-quarter:]


def _late_minus_early(key: str) -> Callable[[Mapping[str, np.ndarray]], float]:
    def reduce(steps: Mapping[str, np.ndarray]) -> float:
        early, late = _early_late(steps[key])
        return float(late.mean() - early.mean())

    return reduce


#: Signals of the policy's token distribution (black box).
TOKEN_SIGNALS: tuple[EpisodeSignal, ...] = (
    EpisodeSignal("chosen_prob", "mean probability of the chosen tokens", ("chosen_token_probs",),
                  lambda s: float(s["chosen_token_probs"].mean()), "tokens"),
    EpisodeSignal("chosen_prob_min", "lowest probability of a chosen token", ("chosen_token_probs",),
                  lambda s: float(s["chosen_token_probs"].min()), "tokens"),
    EpisodeSignal("top1_prob", "mean top-1 token probability", ("token_probs",),
                  lambda s: float(s["token_probs"][..., 0].mean()), "tokens"),
    EpisodeSignal("entropy", "mean token entropy", ("token_entropy",),
                  lambda s: float(s["token_entropy"].mean()), "tokens"),
    EpisodeSignal("entropy_trend", "token entropy, last quarter minus first quarter of the window",
                  ("token_entropy",), _late_minus_early("token_entropy"), "tokens"),
    EpisodeSignal("chosen_prob_trend", "chosen-token probability, last quarter minus first quarter",
                  ("chosen_token_probs",), _late_minus_early("chosen_token_probs"), "tokens"),
    # an ensemble policy's (or a dropout head's) members disagreeing: the mutual information between
    # the token and the member, recorded only by policies that have members
    EpisodeSignal("disagreement", "mean disagreement of the policy's members (mutual information)",
                  ("token_disagreement",), lambda s: float(s["token_disagreement"].mean()), "tokens"),
    EpisodeSignal("disagreement_trend", "members' disagreement, last quarter minus first quarter",
                  ("token_disagreement",), _late_minus_early("token_disagreement"), "tokens"),
)

#: Signals of the executed actions (black box: what the policy outputs).
ACTION_SIGNALS: tuple[EpisodeSignal, ...] = (
    EpisodeSignal("action_magnitude", "mean absolute action", ("action",),
                  lambda s: float(np.abs(s["action"]).mean()), "action"),
    EpisodeSignal("action_change", "mean absolute change of the action between steps", ("action",),
                  lambda s: float(np.abs(np.diff(s["action"], axis=0)).mean()) if len(s["action"]) > 1 else 0.0,
                  "action"),
)


def _window_lengths(index, window: str | int) -> np.ndarray:
    lengths = index.length.numpy()
    tasks = index.task_id.numpy()
    if window == "task_min_length":
        shortest = {int(t): int(lengths[tasks == t].min()) for t in np.unique(tasks)}
        return np.array([shortest[int(t)] for t in tasks])
    if isinstance(window, bool) or not isinstance(window, int) or window < 1:
        raise ValueError(f"window={window!r}; expected 'task_min_length' or an int >= 1 (steps)")
    return np.minimum(lengths, window)


def episode_signal_values(
    td: TensorDictBase, signals: Sequence[EpisodeSignal], *, window: str | int = "task_min_length"
) -> dict[str, np.ndarray]:
    """``{signal name: [num_episodes] values}`` in the order of ``episode_index(td)``.

    Args:
        td: a flat dataset (trajectory contract) with every key the signals read.
        signals: what to compute.
        window: ``"task_min_length"`` (the first ``T_k`` steps) or a number of steps (capped at the length).

    Raises:
        KeyError: a signal reads a key the dataset lacks or has in another shape (named, with the signal).
    """
    index = episode_index(td)
    upto = _window_lengths(index, window)
    arrays: dict[str, np.ndarray] = {}
    for signal in signals:
        why = signal.missing_input(td)
        if why is not None:
            raise KeyError(why)
        for key in signal.keys:
            if key not in arrays:
                arrays[key] = td.get(key).numpy()
    starts = index.start.numpy()
    values = {}
    for signal in signals:
        out = np.empty(len(index))
        for e, (start, length) in enumerate(zip(starts, upto)):
            out[e] = signal.reduce({key: arrays[key][start:start + length] for key in signal.keys})
        if not np.isfinite(out).all():
            bad = int(index.episode[int(np.flatnonzero(~np.isfinite(out))[0])])
            raise ValueError(f"signal {signal.name!r} is not finite on episode {bad}")
        values[signal.name] = out
    return values


def within_task_auc(value: np.ndarray, success: np.ndarray, task_id: np.ndarray, tasks: Sequence[int]) -> float:
    """Mean over ``tasks`` (those with both outcomes) of the ROC-AUC of ``value`` for success, in percent.

    A task whose episodes all share one value scores 50; ``nan`` when no task has both outcomes.

    Examples:
        >>> within_task_auc(np.array([1., 2, 3, 4]), np.array([0, 1, 1, 0]), np.array([0, 0, 1, 1]), [0, 1])
        50.0
    """
    aucs = []
    for task in tasks:
        mine = task_id == task
        labels = success[mine]
        if labels.min() == labels.max():
            continue
        aucs.append(50.0 if np.ptp(value[mine]) == 0 else 100.0 * roc_auc_score(labels, value[mine]))
    return float(np.mean(aucs)) if aucs else math.nan


def signal_transfer_table(
    td: TensorDictBase,
    signals: Sequence[EpisodeSignal],
    *,
    tuning_seeds: Sequence[int],
    eval_seeds: Sequence[int],
    split: Mapping[str, Any] | None = None,
    window: str | int = "task_min_length",
) -> list[dict[str, Any]]:
    """Each signal's within-task ROC-AUC on unseen tasks, its direction chosen on the tuning seeds' seen tasks.

    Args:
        td: the dataset.
        signals: the signals (:data:`TOKEN_SIGNALS`, :data:`ACTION_SIGNALS`, a benchmark's own).
        tuning_seeds: split seeds whose seen tasks (train and val-seen episodes) choose each direction.
        eval_seeds: split seeds whose unseen tasks are scored.
        split: :func:`~torchrl_tdqc.data.split_by_task`'s keyword arguments (``unseen_fraction``, ...).
        window: as :func:`episode_signal_values`.

    Returns:
        one row per signal: ``{"signal", "description", "kind", "direction"`` (+1: higher means success),
        ``"seen_auc"`` (tuning seeds' seen tasks, oriented), ``"unseen_auc": [mean, std, seeds]``,
        ``"unseen_auc_by_seed"``, ``"per_task_auc"``, ``"tasks_agreeing"``}, in ``signals``' order.
        ``"per_task_auc"`` is ``{task id: ROC-AUC for success}`` over *all* of each task's episodes
        (tasks with both outcomes) and ``"tasks_agreeing"`` ``[k, n]``: on ``k`` of those ``n`` tasks
        the signal runs the chosen direction. Both read every task's labels, so they describe how
        consistent a signal's direction is across tasks; they choose nothing.

    Examples:
        >>> from torchrl_tdqc.data.synthetic import HiddenProgressTask
        >>> td = HiddenProgressTask(num_tasks=6).sample(120, seed=0)
        >>> row = signal_transfer_table(td, TOKEN_SIGNALS[:1], tuning_seeds=[0], eval_seeds=[1, 2])[0]
        >>> row["signal"], row["direction"] in (1, -1), len(row["unseen_auc_by_seed"])
        ('chosen_prob', True, 2)
    """
    if not tuning_seeds or not eval_seeds:
        raise ValueError(f"signal_transfer_table: tuning_seeds={list(tuning_seeds)} and eval_seeds={list(eval_seeds)} "
                         "must both be non-empty (directions are chosen on the first, scored on the second)")
    if set(tuning_seeds) & set(eval_seeds):
        raise ValueError(f"signal_transfer_table: seeds {sorted(set(tuning_seeds) & set(eval_seeds))} are both "
                         "tuning and evaluation seeds")
    split = dict(split or {})
    index = episode_index(td)
    values = episode_signal_values(td, signals, window=window)
    success = index.success.numpy().reshape(-1)
    task_id = index.task_id.numpy()

    def tasks_of(seed: int) -> tuple[list[int], list[int]]:
        # the split's task sets only: the tasks' episodes are read from the whole dataset
        parts = split_by_task(td, seed, **split)
        return list(parts.seen_tasks), list(parts.unseen_tasks)

    seen_sets = [tasks_of(s)[0] for s in tuning_seeds]
    unseen_sets = {int(s): tasks_of(s)[1] for s in eval_seeds}
    rows = []
    for signal in signals:
        value = values[signal.name]
        seen = float(np.nanmean([within_task_auc(value, success, task_id, tasks) for tasks in seen_sets]))
        direction = 1 if not seen < 50.0 else -1
        oriented = direction * value
        by_seed = {s: within_task_auc(oriented, success, task_id, tasks) for s, tasks in unseen_sets.items()}
        scores = [v for v in by_seed.values() if not math.isnan(v)]
        per_task = {int(t): within_task_auc(value, success, task_id, [t]) for t in np.unique(task_id)}
        per_task = {t: auc for t, auc in per_task.items() if not math.isnan(auc)}
        agreeing = sum(1 for auc in per_task.values() if (auc - 50.0) * direction > 0)
        rows.append({
            "signal": signal.name,
            "description": signal.description,
            "kind": signal.kind,
            "direction": direction,
            "seen_auc": seen if direction > 0 else 100.0 - seen,
            "unseen_auc": [float(np.mean(scores)) if scores else math.nan,
                           float(np.std(scores)) if scores else math.nan, len(scores)],
            "unseen_auc_by_seed": by_seed,
            "per_task_auc": per_task,
            "tasks_agreeing": [agreeing, len(per_task)],
        })
    return rows


def signal_transfer_markdown(rows: Sequence[Mapping[str, Any]]) -> str:
    """The table as markdown, best unseen within-task ROC-AUC first."""
    lines = ["| signal | reads | what it measures | higher means | seen tasks (tuning) | unseen tasks ↑ "
             "| tasks that agree (all episodes) |",
             "|---|---|---|---|---|---|---|"]
    for row in sorted(rows, key=lambda r: -np.nan_to_num(r["unseen_auc"][0], nan=-1.0)):
        mean, std, _ = row["unseen_auc"]
        agreeing, tasks = row["tasks_agreeing"]
        lines.append(f"| {row['signal']} | {row['kind']} | {row['description']} | "
                     f"{'success' if row['direction'] > 0 else 'failure'} | {row['seen_auc']:.1f} | "
                     f"{mean:.1f} ± {std:.1f} | {agreeing} / {tasks} |")
    return "\n".join(lines) + "\n"
