"""The cached labelled-rollout datasets of the benchmark: build once, then load."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from envs.bc import BCConfig, load_or_train_policy
from envs.cache import announce, cache_path
from envs.diversity import ActionDiversity, DiverseTokenPolicy
from envs.factory import MAX_STEPS
from envs.policy import checkpoint_hash
from envs.rollouts import collect_dataset, episode_plan
from envs.suites import suite_tasks

if TYPE_CHECKING:
    from torchrl_tdqc.experiment.launchers import Launcher

__all__ = ["dataset_path", "rollout_dataset"]


def dataset_path(
    suite: str = "mt10",
    *,
    policy_config: BCConfig | None = None,
    tasks: Sequence[str] | None = None,
    num_episodes: int = 50,
    seed: int = 0,
    max_steps: int = MAX_STEPS,
    diversity: ActionDiversity | None = None,
    obs_noise: float = 0.0,
    action_noise: float = 0.0,
) -> Path:
    """Where the dataset of these settings is cached (the policy's own suite drives the actions).

    An active ``diversity`` (a share of non-greedy episodes) adds its settings to the name;
    a greedy collection keeps the name it always had. Deployment noise extends the name
    (``-obsnoise0.01``, ``-actnoise0.1``) only when it is on, so a noise-free dataset keeps its key.

    Examples:
        >>> dataset_path("mt10").name
        'mt10-all-ep50-seed0-max500-by-mt10-n5-noise0-mlp64x64-steps3000-bs256-lr0.001-wd0.01-seed0'
    """
    policy_config = policy_config or BCConfig(suite=suite)
    all_tasks = suite_tasks(suite)
    which = "all" if tasks is None or list(tasks) == list(all_tasks) else "+".join(t.removesuffix("-v3") for t in tasks)
    behaviour = f"-{diversity.name()}" if diversity is not None and diversity.active else ""
    noise = (f"-obsnoise{float(obs_noise):g}" if obs_noise else "") + (
        f"-actnoise{float(action_noise):g}" if action_noise else "")
    return cache_path(
        "datasets",
        f"{suite}-{which}-ep{num_episodes}-seed{seed}-max{max_steps}{noise}{behaviour}-by-{policy_config.name()}",
    )


def rollout_dataset(
    suite: str = "mt10",
    *,
    policy_config: BCConfig | None = None,
    tasks: Sequence[str] | None = None,
    num_episodes: int = 50,
    seed: int = 0,
    max_steps: int = MAX_STEPS,
    num_workers: int = 2,
    envs_per_worker: int | None = None,
    frames_per_batch: int = 1000,
    shard_size: int = 10,
    offline: bool = False,
    progress: bool = True,
    diversity: ActionDiversity | None = None,
    obs_noise: float = 0.0,
    action_noise: float = 0.0,
    launcher: Launcher | None = None,
) -> Path:
    """The cached rollout dataset of the policy of ``policy_config`` on ``suite``; collected if missing.

    The policy (trained on ``policy_config.suite``, which must be ``suite``: its task one-hot is
    over that suite) is itself loaded from the cache or trained first. An interrupted
    collection resumes where it stopped.

    Keyword Args:
        policy_config (BCConfig, optional): the acting policy; defaults to ``BCConfig(suite=suite)``.
        tasks, num_episodes, seed, max_steps: the plan and env (see :func:`envs.rollouts.collect_dataset`).
        num_workers, envs_per_worker, frames_per_batch, shard_size: the collector and the resumable
            shards (:func:`envs.rollouts.collect_dataset`; not in the cache key: the data do not depend on them).
        offline (bool): never build anything; a missing dataset raises ``FileNotFoundError``.
        diversity (ActionDiversity, optional): play a seeded share of the episodes off the
            greedy policy (:class:`envs.diversity.DiverseTokenPolicy`); the settings and the
            diverse episodes' ids go into the metadata (``"action_diversity"``).
        obs_noise, action_noise (float): deployment sensor and actuation noise
            (:class:`envs.factory.MetaWorldSchedule`); in the cache key and the metadata.
        launcher (Launcher, optional): play the episodes as jobs on this launcher (a Ray
            cluster: :class:`torchrl_tdqc.experiment.launchers.RayLauncher`) instead of the collector's own
            workers; the same dataset (:func:`envs.rollouts.collect_dataset`), so not in the cache key.

    Returns:
        the dataset folder, readable with :func:`torchrl_tdqc.data.load_dataset`.

    Examples:
        >>> from torchrl_tdqc.data import load_dataset
        >>> path = rollout_dataset("mt10", tasks=["reach-v3"], num_episodes=2, max_steps=20)  # doctest: +SKIP
        >>> td, meta = load_dataset(path)  # doctest: +SKIP
    """
    policy_config = policy_config or BCConfig(suite=suite)
    if policy_config.suite != suite:
        raise ValueError(
            f"rollout_dataset: the policy is trained on suite {policy_config.suite!r} but the rollouts are on "
            f"{suite!r}; the task one-hot is per suite, so train a policy on {suite!r} (BCConfig(suite={suite!r}))"
        )
    path = dataset_path(
        suite, policy_config=policy_config, tasks=tasks, num_episodes=num_episodes, seed=seed, max_steps=max_steps,
        diversity=diversity, obs_noise=obs_noise, action_noise=action_noise,
    )
    if (path / "metadata.json").is_file():
        return path
    if offline:
        raise FileNotFoundError(f"rollout_dataset: no dataset at {path} and offline=True (run python trainers/collect_rollouts.py)")
    actor, checkpoint = load_or_train_policy(policy_config)
    metadata = dict(policy_checkpoint=str(checkpoint), bc_config=policy_config.to_dict())
    if diversity is not None and diversity.active:
        plan = episode_plan(suite, tasks, num_episodes, seed)
        metadata["action_diversity"] = dict(
            diversity.to_dict(), diverse_episodes=sorted(s.episode for s in plan if diversity.is_diverse(s.episode))
        )
        actor = DiverseTokenPolicy(policy=actor, diversity=diversity)
    announce(f"building rollout dataset {path.name} at {path}")
    collect_dataset(
        actor,
        path,
        suite=suite,
        tasks=tasks,
        num_episodes=num_episodes,
        seed=seed,
        max_steps=max_steps,
        num_workers=num_workers,
        envs_per_worker=envs_per_worker,
        frames_per_batch=frames_per_batch,
        shard_size=shard_size,
        policy_hash=checkpoint_hash(checkpoint),
        metadata=metadata,
        progress=progress,
        obs_noise=obs_noise,
        action_noise=action_noise,
        launcher=launcher,
    )
    return path
