"""Everything the experiment reads, checked before any training starts.

:func:`prepare_dataset` finds (or builds) the dataset a ``dataset`` config asks for;
:func:`check_dataset` loads and validates it against the trajectory contract and the
chosen methods' signals; :func:`check_protocol` checks the seeds and every seed's split.
Each failure is a ``ValueError`` (or ``FileNotFoundError``) that says what to do.
"""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any, Mapping, Sequence

from omegaconf import DictConfig, OmegaConf

from torchrl_tdqc.conformal import FunctionalConformalBand, min_calibration_size
from torchrl_tdqc.data import EpisodeIndex, load_dataset, save_dataset, split_by_task

from .methods import MethodSpec

__all__ = ["prepare_dataset", "check_dataset", "check_protocol", "required_keys", "methods_with_inputs"]


def _synthetic_path(dcfg: Mapping[str, Any], cache_root: Path) -> Path:
    params = {k: dcfg[k] for k in sorted(dcfg) if k not in ("kind",)}
    digest = hashlib.sha1(json.dumps(params, sort_keys=True, default=str).encode()).hexdigest()[:10]
    return cache_root / "datasets" / f"synthetic-{digest}"


def _build_synthetic(dcfg: Mapping[str, Any], path: Path) -> Path:
    from torchrl_tdqc.data.synthetic import HiddenProgressTask

    task = HiddenProgressTask(
        num_tasks=int(dcfg["num_tasks"]), obs_dim=int(dcfg["obs_dim"]), noise=float(dcfg["noise"]),
        action_dims=int(dcfg["action_dims"]), vocab=int(dcfg["vocab"]), top_k=int(dcfg["top_k"]),
        policy_seed=int(dcfg.get("policy_seed", 0)),
    )
    td = task.sample(int(dcfg["num_episodes"]), seed=int(dcfg["seed"]))
    # plain JSON: a hydra config holds ListConfig / DictConfig values
    config = OmegaConf.to_container(dcfg, resolve=True) if isinstance(dcfg, DictConfig) else dict(dcfg)
    meta = {"kind": "synthetic", "tasks": [f"synthetic-{k}" for k in range(task.num_tasks)],
            "config": json.loads(json.dumps(config, default=str))}
    return save_dataset(td, path, meta)


def prepare_dataset(dcfg: Mapping[str, Any], *, offline: bool, cache_root: Path, suite: str | None = None) -> Path:
    """The folder of the dataset ``dcfg`` describes, building it first when needed and allowed.

    ``dcfg["kind"]``:

    - ``"path"``: an existing dataset folder at ``dcfg["path"]``;
    - ``"synthetic"``: :class:`~torchrl_tdqc.data.synthetic.HiddenProgressTask` samples, cached
      under ``cache_root/datasets`` (built in seconds, no simulator); with ``suite``, a second
      synthetic set with another token projection and other draws (the cross-suite stand-in);
    - ``"metaworld"``: the token policy's labelled rollouts on a suite, built through
      ``trainers/collect_rollouts.py``'s cache (``suite`` overrides ``dcfg["suite"]``, for the
      cross-suite set). With ``offline`` a missing cache is an error.
    """
    kind = dcfg.get("kind")
    if kind == "path":
        if suite is not None:
            raise ValueError(
                f"cross_suite={suite!r} needs dataset=mt10 (MetaWorld) or dataset=synthetic: a dataset folder "
                "(dataset=path) has no second suite"
            )
        path = Path(str(dcfg["path"])).expanduser()
        if not path.exists():
            raise FileNotFoundError(
                f"dataset.path={str(path)!r} does not exist; point it at a folder written by "
                "torchrl_tdqc.data.save_dataset (e.g. by python trainers/collect_rollouts.py)"
            )
        return path
    if kind == "synthetic":
        if suite is not None:
            # another "suite" of the synthetic family: a different token projection and draws
            salt = int(hashlib.sha1(suite.encode()).hexdigest()[:6], 16)
            dcfg = {**dcfg, "policy_seed": salt, "seed": int(dcfg["seed"]) + salt}
        path = _synthetic_path(dcfg, cache_root)
        if not path.exists():
            _build_synthetic(dcfg, path)
        return path
    if kind == "metaworld":
        from .metaworld import metaworld_dataset

        return metaworld_dataset(dcfg, offline=offline, suite=suite)
    raise ValueError(f"dataset.kind={kind!r}; expected 'metaworld', 'synthetic' or 'path'")


def required_keys(specs: Sequence[MethodSpec]) -> list[str]:
    """The per-step signals the methods read (beyond the contract's keys)."""
    keys = []
    for spec in specs:
        if spec.family == "static":
            keys.append("chosen_token_probs" if spec.static_kind.endswith("prob") else "token_entropy")
        elif spec.in_key is not None:
            keys.append(spec.in_key)
    return list(dict.fromkeys(keys))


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


def check_protocol(
    index: EpisodeIndex,
    *,
    tuning_seeds: Sequence[int],
    eval_seeds: Sequence[int],
    split: Mapping[str, float],
    path: str | Path,
    alphas: Sequence[float] = (),
    fit_fraction: float = 0.5,
) -> None:
    """Seeds and splits: disjoint tuning/evaluation seeds, enough tasks, both classes to train on.

    An alpha that no split of this dataset can calibrate (split B of the band would need more
    successful episodes than the dataset holds) is an error; one that only some evaluation
    seeds' val-seen successes are too few for is announced here, before any job (the jobs skip
    it on those seeds and list it under ``conformal.skipped``).
    """
    tuning_seeds, eval_seeds = [int(s) for s in tuning_seeds], [int(s) for s in eval_seeds]
    if not eval_seeds:
        raise ValueError("seeds.eval is empty: list at least one evaluation seed (the paper uses 19)")
    overlap = sorted(set(tuning_seeds) & set(eval_seeds))
    if overlap:
        raise ValueError(
            f"seeds {overlap} are both tuning and evaluation seeds; the protocol keeps them apart "
            "(hyperparameters chosen on tuning seeds are frozen for the evaluation seeds)"
        )
    for name, seeds in (("seeds.tuning", tuning_seeds), ("seeds.eval", eval_seeds)):
        if len(set(seeds)) != len(seeds):
            raise ValueError(f"{name}={seeds} repeats a seed")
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
