"""TD(0) against Monte-Carlo on a task whose exact P(success | history) is known.

    python trainers/synthetic_demo.py
    python trainers/synthetic_demo.py methods=[RNN-TDQC,RNN-BCE] seeds=[0,1,2]

1. sample train / val / test episodes of ``HiddenProgressTask`` (a hidden progress state
   seen through noisy observations, terminal success label, exact values by an HMM filter);
2. for each method of the registry (:mod:`torchrl_tdqc.experiment.methods`: ``RNN-TDQC``, TD(0);
   ``RNN-TDQC-lambda0.8``, TD(lambda); ``RNN-BCE``, the Monte-Carlo target with BCE;
   ``RNN-TDQC-categorical``, HL-Gauss TD(0)) and seed, build its network and loss reading
   ``model.in_key``, and train it early-stopped on the validation per-step Brier;
3. print the held-out sequential Brier (averaged over time quantiles 0, .2, ..., 1, and per
   step) beside the Bayes-optimal Brier of the exact values; write ``results.json``.
"""
from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import torch
from omegaconf import DictConfig, OmegaConf

from envs.configs import validate
from torchrl_tdqc.data import to_padded_episodes
from torchrl_tdqc.data.synthetic import HiddenProgressTask
from torchrl_tdqc.experiment.cli import hydra_cli
from torchrl_tdqc.experiment.methods import build_loss, build_predictor, resolve_methods
from torchrl_tdqc.experiment.report import write_json
from torchrl_tdqc.training import fit_predictor, predict_padded, quantile_brier, stepwise_brier


def train_method(spec, cfg: DictConfig, splits: dict, seed: int):
    """The registry's method ``spec`` reading ``cfg.model.in_key``, trained on ``splits["train"]``."""
    spec = dataclasses.replace(spec, in_key=str(cfg.model.in_key))
    torch.manual_seed(seed)
    net = build_predictor(spec, splits["train"].get(spec.in_key).shape[2:], OmegaConf.to_container(cfg.model))
    loss = build_loss(spec, net, class_weights=cfg.train.class_weights)
    result = fit_predictor(
        net, loss, splits["train"], splits["val"], epochs=cfg.train.epochs, lr=cfg.train.lr,
        weight_decay=cfg.train.weight_decay, batch_size=cfg.train.batch_size, patience=cfg.train.patience,
        min_epochs=cfg.train.min_epochs, target_update_interval=cfg.train.target_update_interval, seed=seed,
    )
    return net, result


@hydra_cli(config_name="synthetic_demo")
def main(cfg: DictConfig) -> None:
    validate(cfg)
    specs = resolve_methods(cfg.methods)
    torch.set_num_threads(int(cfg.threads))
    task = HiddenProgressTask(num_tasks=cfg.task.num_tasks,
                              horizons=None if cfg.task.horizons is None else tuple(cfg.task.horizons),
                              noise=cfg.task.noise)
    rows = []
    print(f"{'method':<22} {'seed':>4} {'Brier(q-avg)':>12} {'optimal':>8} {'gap':>8} "
          f"{'Brier(step)':>11} {'optimal':>8} {'gap':>8} {'epochs':>6} {'time s':>7}")
    for seed in cfg.seeds:
        splits = {
            name: to_padded_episodes(task.sample(int(n), seed=1000 * seed + i, first_episode_id=100_000 * i))
            for i, (name, n) in enumerate(
                (("train", cfg.data.train_episodes), ("val", cfg.data.val_episodes), ("test", cfg.data.test_episodes))
            )
        }
        test = splits["test"]
        exact = test.get("true_value").squeeze(-1)
        optimal_q, optimal_s = quantile_brier(exact, test), stepwise_brier(exact, test)
        for spec in specs:
            start = time.perf_counter()
            net, result = train_method(spec, cfg, splits, seed)
            pred = predict_padded(net, test)
            row = {
                "method": spec.name, "seed": int(seed),
                "brier_quantile_avg": quantile_brier(pred, test), "optimal_quantile_avg": optimal_q,
                "brier_step": stepwise_brier(pred, test), "optimal_step": optimal_s,
                "best_epoch": result.best_epoch, "seconds": time.perf_counter() - start,
            }
            rows.append(row)
            print(f"{spec.name:<22} {seed:>4} {row['brier_quantile_avg']:>12.4f} {optimal_q:>8.4f} "
                  f"{row['brier_quantile_avg'] - optimal_q:>+8.4f} {row['brier_step']:>11.4f} {optimal_s:>8.4f} "
                  f"{row['brier_step'] - optimal_s:>+8.4f} {result.best_epoch:>6} {row['seconds']:>7.1f}", flush=True)
    out = Path(cfg.run_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "results.json", {"config": OmegaConf.to_container(cfg, resolve=True), "results": rows})
    print(f"results: {out / 'results.json'}")


if __name__ == "__main__":
    main()
