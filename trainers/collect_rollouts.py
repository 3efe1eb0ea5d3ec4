"""Collect the labelled rollout dataset of the token policy on a suite (cached, resumable).

    python trainers/collect_rollouts.py             # mt10, 50 episodes per task
    python trainers/collect_rollouts.py size=ci     # two tasks, three short episodes each
    python trainers/collect_rollouts.py suite=mt5x  # the cross-suite set (its own policy)
    python trainers/collect_rollouts.py diversity.share=0.5 diversity.step_prob=0.1  # half the episodes perturbed
    python trainers/collect_rollouts.py launcher=ray launcher.address=auto  # on a Ray cluster, the same dataset

Steps: load or train the policy (envs.bc) -> play num_episodes seeded variations per
task with a 2-worker TorchRL collector (or, with launcher=ray|local, shard_size-episode jobs
on the launcher's workers) -> atomic shards -> the dataset, saved with
torchrl_tdqc.data.save_dataset under $TORCHRL_TDQC_HOME/datasets.
"""
from __future__ import annotations

import sys
import time

import torch
from omegaconf import DictConfig, OmegaConf

from envs.bc import BCConfig
from envs.configs import validate
from envs.datasets import rollout_dataset
from envs.diversity import ActionDiversity
from torchrl_tdqc.data import load_dataset
from torchrl_tdqc.experiment.cli import hydra_cli
from torchrl_tdqc.experiment.launchers import make_launcher


@hydra_cli(config_name="collect_rollouts")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(1)
    start = time.perf_counter()
    validate(cfg)
    try:
        path = _collect(cfg)
    except KeyboardInterrupt:
        # the finished shards are on disk; the same command resumes from them
        print("[collect_rollouts] interrupted: the episodes collected so far are saved; rerun the same command "
              "to resume", file=sys.stderr, flush=True)
        sys.exit(130)
    td, meta = load_dataset(path)
    print(
        f"dataset {path}: {meta['num_episodes']} episodes, {meta['num_steps']} steps, "
        f"success rate {meta['success_rate']:.3f} ({time.perf_counter() - start:.1f} s)"
    )


def _collect(cfg: DictConfig):
    # no launcher group (the default): the collector's own workers, unchanged
    launcher = None
    if cfg.get("launcher") is not None:
        launcher = make_launcher(OmegaConf.to_container(cfg.launcher, resolve=True), progress=bool(cfg.progress))
    try:
        return _rollouts(cfg, launcher)
    finally:
        if launcher is not None:
            launcher.close()


def _rollouts(cfg: DictConfig, launcher):
    return rollout_dataset(
        cfg.suite,
        policy_config=BCConfig(**OmegaConf.to_container(cfg.policy, resolve=True)),
        tasks=list(cfg.tasks) if cfg.tasks is not None else None,
        num_episodes=cfg.num_episodes,
        seed=cfg.seed,
        max_steps=cfg.max_steps,
        num_workers=cfg.num_workers,
        envs_per_worker=cfg.get("envs_per_worker"),
        frames_per_batch=cfg.frames_per_batch,
        shard_size=cfg.shard_size,
        progress=cfg.progress,
        diversity=ActionDiversity(**OmegaConf.to_container(cfg.diversity, resolve=True)) if cfg.get("diversity") else None,
        launcher=launcher,
    )


if __name__ == "__main__":
    main()
