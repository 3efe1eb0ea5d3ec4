"""Everything the protocol reads, checked before any training starts.

:func:`check_dataset` loads and validates it against the trajectory contract and the
chosen methods' signals; :func:`check_protocol` checks the seeds and every seed's split.
Each failure is a ``ValueError`` (or ``FileNotFoundError``) that says what to do.
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

from torchrl_tdqc.conformal import FIT_FRACTION, FunctionalConformalBand, min_calibration_size
from torchrl_tdqc.data import EpisodeIndex, load_dataset, split_by_task
from torchrl_tdqc.experiment.methods import MethodSpec

__all__ = ["check_dataset", "check_protocol", "check_seeds", "required_keys", "methods_with_inputs", "resolve_split"]


def required_keys(specs: Sequence[MethodSpec]) -> list[str]:
    """The per-step signals the methods read (beyond the contract's keys; ``MethodSpec.signal_keys``)."""
    return list(dict.fromkeys(key for spec in specs for key in spec.signal_keys))


def methods_with_inputs(
    specs: Sequence[MethodSpec], path: str | Path, *, missing: str = "error"
) -> tuple[list[MethodSpec], dict[str, str]]:
    """The methods whose signals the dataset at ``path`` has, and ``{method: why it is skipped}``.

    With ``missing="error"`` every method is kept (:func:`check_dataset` then names the missing
    key); with ``"skip"`` (imported datasets: not every policy records every signal) the others
    are dropped with a reason, and it is an error only when none is left.
    """
    if missing not in ("error", "skip"):
        raise ValueError(f"dataset.missing_inputs={missing!r}; expected 'error' or 'skip'")
    if missing == "error":
        return list(specs), {}
    try:
        td, _ = load_dataset(path, validate=False)
    except (FileNotFoundError, ValueError):
        return list(specs), {}  # check_dataset says what is wrong with it
    keys = set(td.keys(include_nested=True, leaves_only=True))
    kept, skipped = [], {}
    for spec in specs:
        absent = [k for k in required_keys([spec]) if k not in keys]
        if not absent:
            kept.append(spec)
            continue
        why = f"needs {absent[0]!r}, which the dataset at {path} does not have ('{absent[0]}': missing)"
        if absent[0] == "features":
            why += "; a white-box method reads the policy's hidden states (import them with features=mean or flat)"
        skipped[spec.name] = why
    if not kept:
        raise ValueError("no chosen method has its inputs in the dataset: "
                         + "; ".join(f"{name} {why}" for name, why in skipped.items()))
    return kept, skipped


def check_dataset(path: str | Path, specs: Sequence[MethodSpec]) -> tuple[EpisodeIndex, dict[str, Any], dict]:
    """Loads and validates a dataset; returns ``(episode index, metadata, {key: per-step shape})``."""
    try:
        td, metadata = load_dataset(path, validate=False)
    except (FileNotFoundError, ValueError) as err:
        raise ValueError(f"dataset at {path} cannot be read: {err}. Rebuild it (delete the folder and rerun, "
                         "or run python trainers/collect_rollouts.py)") from None
    from torchrl_tdqc.data import validate_trajectories

    needed = required_keys(specs)
    try:
        index = validate_trajectories(td, required_keys=needed)
    except ValueError as err:
        raise ValueError(
            f"dataset at {path} fails the trajectory contract: {err}. The chosen methods read {needed}. "
            "Delete the folder and rebuild it (python trainers/collect_rollouts.py for MetaWorld), or choose "
            "methods whose signals the dataset has"
        ) from None
    shapes = {key: tuple(td.get(key).shape[1:]) for key in needed}
    return index, metadata, shapes


def resolve_split(split: Mapping[str, Any], metadata: Mapping[str, Any], *, path: str | Path) -> dict[str, Any]:
    """``split_by_task`` keyword arguments from a ``split`` config: task names to the dataset's task ids.

    ``split["unseen_tasks"]`` names tasks of ``metadata["tasks"]`` (whose position is a task id);
    keys left ``None`` are dropped, so a config without them gives ``split_by_task``'s defaults.

    Examples:
        >>> resolve_split({"unseen_fraction": 0.3, "unseen_tasks": ["b"], "num_seen_tasks": None},
        ...               {"tasks": ["a", "b", "c"]}, path="ds")
        {'unseen_fraction': 0.3, 'unseen_tasks': [1]}
    """
    resolved = {key: value for key, value in dict(split).items() if value is not None}
    if "unseen_tasks" in resolved:
        tasks = list(metadata.get("tasks") or [])
        unknown = [t for t in resolved["unseen_tasks"] if t not in tasks]
        if unknown:
            raise ValueError(f"split.unseen_tasks: {unknown} are not tasks of the dataset at {path} "
                             f"(its metadata lists {tasks})")
        resolved["unseen_tasks"] = [tasks.index(t) for t in resolved["unseen_tasks"]]
    return resolved


def check_seeds(tuning_seeds: Sequence[int], eval_seeds: Sequence[int]) -> None:
    """At least one evaluation seed, no seed repeated, no seed both tuning and evaluation."""
    tuning_seeds, eval_seeds = [int(s) for s in tuning_seeds], [int(s) for s in eval_seeds]
    if not eval_seeds:
        raise ValueError("seeds.eval is empty: list at least one evaluation seed (the paper uses 19)")
    for name, seeds in (("seeds.tuning", tuning_seeds), ("seeds.eval", eval_seeds)):
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"{name}={seeds} repeats a seed")
    overlap = sorted(set(tuning_seeds) & set(eval_seeds))
    if overlap:
        raise ValueError(
            f"seeds {overlap} are both tuning and evaluation seeds; the protocol keeps them apart "
            "(hyperparameters chosen on tuning seeds are frozen for the evaluation seeds)"
        )


def check_protocol(
    index: EpisodeIndex,
    *,
    tuning_seeds: Sequence[int],
    eval_seeds: Sequence[int],
    split: Mapping[str, float],
    path: str | Path,
    alphas: Sequence[float] = (),
    fit_fraction: float = FIT_FRACTION,
) -> None:
    """Seeds and splits: disjoint tuning/evaluation seeds, enough tasks, both classes to train on.

    An alpha that no split of this dataset can calibrate (split B of the band would need more
    successful episodes than the dataset holds) is an error; one that only some evaluation
    seeds' val-seen successes are too few for is announced here, before any job (the jobs skip
    it on those seeds and list it under ``conformal.skipped``).
    """
    check_seeds(tuning_seeds, eval_seeds)
    tasks = sorted(set(index.task_id.tolist()))
    if len(tasks) < 2:
        raise ValueError(
            f"dataset at {path} has {len(tasks)} task(s) ({tasks}); the seen/unseen split needs at least 2 "
            "(one seen to train on, one unseen to test on): collect more tasks (dataset.tasks) or pick a suite"
        )
    # a cheap dry run of every seed's split, on the index alone
    from tensordict import TensorDict

    n = len(index)
    n_success_total = int((index.success > 0.5).sum())
    stub = TensorDict(
        {
            "episode": index.episode,
            "task_id": index.task_id,
            "success": index.success.reshape(n, 1),
        },
        [n],
    )
    for seed in tuning_seeds + eval_seeds:
        try:
            result = split_by_task(stub, seed, **split)
        except ValueError as err:
            raise ValueError(f"seed {seed}: {err} (dataset at {path}); collect more episodes per task") from None
        labels = result.train.get("success").reshape(-1)
        if seed in eval_seeds and alphas:
            _check_alphas(alphas, fit_fraction, result.val_seen, seed, n_success_total, path)
        if labels.min() == labels.max():
            only = "successes" if float(labels[0]) == 1.0 else "failures"
            raise ValueError(
                f"seed {seed}: the training episodes of seen tasks {result.seen_tasks} are all {only}; "
                "a success predictor needs both outcomes: collect more episodes or tasks"
            )


def _check_alphas(alphas, fit_fraction, val_seen, seed, n_success_total, path) -> None:
    def feasible(alpha: float, n: int) -> bool:
        # the same rule as the jobs' conformal_metrics
        return n >= 2 and FunctionalConformalBand(alpha, fit_fraction=fit_fraction).split_sizes(n)[1] >= \
            min_calibration_size(alpha)

    impossible = [a for a in alphas if not feasible(float(a), n_success_total)]
    if impossible:
        raise ValueError(
            f"evaluation.alphas {impossible}: the conformal band at alpha={impossible[0]} needs at least "
            f"{min_calibration_size(float(impossible[0]))} successful episodes in its calibration split, but the "
            f"dataset at {path} holds {n_success_total} successful episodes in all; use larger alphas"
        )
    n_val = int((val_seen.get("success").reshape(-1) > 0.5).sum())
    skipped = [a for a in alphas if not feasible(float(a), n_val)]
    if skipped:
        print(f"[offline_calibrate] warning: seed {seed}: {n_val} val-seen successes are too few for the conformal "
              f"band at alphas {skipped}; they are skipped on this seed (see conformal.skipped in results.json)",
              file=sys.stderr, flush=True)
