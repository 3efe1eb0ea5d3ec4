"""The MetaWorld datasets of the experiment, through the benchmark's cache (``envs.datasets``).

The first run trains the token policy (behaviour cloning on scripted-expert demos) and
collects its labelled rollouts, exactly as ``python trainers/collect_rollouts.py`` does;
later runs load them from ``$TORCHRL_TDQC_HOME``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

__all__ = ["metaworld_dataset"]


def metaworld_dataset(dcfg: Mapping[str, Any], *, offline: bool, suite: str | None = None) -> Path:
    """The cached rollouts ``dcfg`` describes (``suite`` overrides its suite: the cross-suite set).

    ``dcfg`` keys: ``suite``, ``tasks`` (``None``: all of the suite's; ignored for another
    suite), ``num_episodes`` per task, ``seed``, ``max_steps``, ``policy`` (``envs.bc.BCConfig``
    fields; the policy is trained on the dataset's suite), ``deployment`` (``obs_noise``,
    ``action_noise``: the deployment noise of ``envs.factory.MetaWorldSchedule``), ``num_workers``,
    ``diversity`` (``envs.diversity.ActionDiversity`` fields, or ``None`` for greedy rollouts).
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
    return rollout_dataset(suite, num_workers=int(dcfg.get("num_workers", 2)), offline=False, **kwargs)
