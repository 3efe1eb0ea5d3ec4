"""The dataset a trainer's ``dataset`` config names: a folder, a synthetic task, or MetaWorld rollouts.

:func:`prepare_dataset` dispatches on ``dataset.kind``. MetaWorld datasets go through the
benchmark's cache (``envs.datasets``): the first run trains the token policy (behaviour
cloning on scripted-expert demos) and collects its labelled rollouts, exactly as
``python trainers/collect_rollouts.py`` does; later runs load them from ``$TORCHRL_TDQC_HOME``.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any, Mapping

from omegaconf import DictConfig, OmegaConf

from torchrl_tdqc.data import save_dataset

__all__ = ["prepare_dataset", "metaworld_dataset"]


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


def prepare_dataset(
    dcfg: Mapping[str, Any], *, offline: bool, cache_root: Path, suite: str | None = None, launcher: Any = None,
) -> Path:
    """The folder of the dataset ``dcfg`` describes, building it first when needed and allowed.

    ``dcfg["kind"]``:

    - ``"path"``: an existing dataset folder at ``dcfg["path"]``;
    - ``"synthetic"``: :class:`~torchrl_tdqc.data.synthetic.HiddenProgressTask` samples, cached
      under ``cache_root/datasets`` (built in seconds, no simulator); with ``suite``, a second
      synthetic set with another token projection and other draws (the cross-suite stand-in);
    - ``"metaworld"``: the token policy's labelled rollouts on a suite, built through
      ``trainers/collect_rollouts.py``'s cache (``suite`` overrides ``dcfg["suite"]``, for the
      cross-suite set). With ``offline`` a missing cache is an error. A ``launcher``
      (:mod:`torchrl_tdqc.experiment.launchers`) plays a missing collection's episodes as its jobs (the same dataset).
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
        return metaworld_dataset(dcfg, offline=offline, suite=suite, launcher=launcher)
    raise ValueError(f"dataset.kind={kind!r}; expected 'metaworld', 'synthetic' or 'path'")




def metaworld_dataset(dcfg: Mapping[str, Any], *, offline: bool, suite: str | None = None, launcher: Any = None) -> Path:
    """The cached rollouts ``dcfg`` describes (``suite`` overrides its suite: the cross-suite set).

    ``dcfg`` keys: ``suite``, ``tasks`` (``None``: all of the suite's; ignored for another
    suite), ``num_episodes`` per task, ``seed``, ``max_steps``, ``policy`` (``envs.bc.BCConfig``
    fields; the policy is trained on the dataset's suite), ``deployment`` (``obs_noise``,
    ``action_noise``: the deployment noise of ``envs.factory.MetaWorldSchedule``), ``num_workers``,
    ``diversity`` (``envs.diversity.ActionDiversity`` fields, or ``None`` for greedy rollouts).
    ``launcher``: where a missing collection runs (``None``: the ``num_workers``-process collector).
    """
    from envs.bc import BCConfig
    from envs.datasets import dataset_path, rollout_dataset
    from envs.diversity import ActionDiversity

    main_suite = str(dcfg["suite"])
    suite = suite or main_suite
    tasks = dcfg.get("tasks") if suite == main_suite else None
    tasks = list(tasks) if tasks else None
    overrides = dict(dcfg.get("policy") or {})
    if suite != main_suite:  # per-task demo counts name the main suite's tasks
        overrides.pop("task_num_demos", None)
    policy = BCConfig(suite=suite, **overrides)
    deployment = dict(dcfg.get("deployment") or {})
    unknown = sorted(set(deployment) - {"obs_noise", "action_noise"})
    if unknown:
        raise ValueError(f"dataset.deployment: unknown keys {unknown}; expected obs_noise, action_noise")
    diversity = dcfg.get("diversity")
    kwargs = dict(policy_config=policy, tasks=tasks, num_episodes=int(dcfg["num_episodes"]), seed=int(dcfg["seed"]),
                  max_steps=int(dcfg["max_steps"]), diversity=ActionDiversity(**dict(diversity)) if diversity else None,
                  **{k: float(v) for k, v in deployment.items()})
    if offline:
        path = dataset_path(suite, **kwargs)
        if not (path / "metadata.json").is_file():
            raise FileNotFoundError(
                f"offline=true and there is no cached {suite} dataset at {path}. Build it first with "
                f"`python trainers/collect_rollouts.py` (same dataset settings), or run without offline=true "
                f"to build it now (TORCHRL_TDQC_HOME={path.parents[1]})"
            )
        return path
    return rollout_dataset(suite, num_workers=int(dcfg.get("num_workers", 2)), offline=False, launcher=launcher,
                           **kwargs)
