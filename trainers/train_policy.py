"""Train (or load) the token policy by behaviour cloning and report its success table.

    python trainers/train_policy.py                 # mt10, the default knobs
    python trainers/train_policy.py size=ci         # seconds
    python trainers/train_policy.py policy.num_demos=10 retrain=true

Steps: expert demonstrations (cached) -> behaviour cloning (cached checkpoint) ->
greedy success rate per task over held-out seeded variations (a collector, 2 workers).
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from envs.bc import BCConfig, load_or_train_policy
from envs.rollouts import success_table
from torchrl_tdqc.experiment.cli import hydra_cli


def format_table(table: dict[str, float], num_episodes: int) -> str:
    lines = [f"{'task':<26} success  (of {num_episodes})"]
    lines += [f"{task:<26} {rate:6.2f}" for task, rate in table.items() if task != "overall"]
    lines.append(f"{'overall':<26} {table['overall']:6.2f}")
    return "\n".join(lines)


@hydra_cli(config_name="train_policy")
def main(cfg: DictConfig) -> None:
    torch.set_num_threads(1)
    config = BCConfig(**OmegaConf.to_container(cfg.policy, resolve=True))
    start = time.perf_counter()
    policy, checkpoint = load_or_train_policy(config, retrain=cfg.retrain)
    print(f"policy {checkpoint} ({time.perf_counter() - start:.1f} s)")
    if not cfg.evaluate.enabled:
        return
    ev = cfg.evaluate
    start = time.perf_counter()
    table = success_table(
        policy,
        suite=config.suite,
        tasks=list(ev.tasks) if ev.tasks is not None else None,
        num_episodes=ev.num_episodes,
        seed=ev.seed,
        max_steps=ev.max_steps,
        num_workers=ev.num_workers,
    )
    elapsed = time.perf_counter() - start
    print(format_table(table, ev.num_episodes))
    print(f"evaluation: {elapsed:.1f} s, variation seed {ev.seed}, policy seed {config.seed}")
    result = dict(table=table, evaluate=OmegaConf.to_container(ev), policy=config.name(), seconds=elapsed)
    out = Path(hydra.core.hydra_config.HydraConfig.get().runtime.output_dir) / "success_table.json"
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
