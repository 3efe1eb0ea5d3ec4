"""TD(0) against Monte-Carlo on a task whose exact P(success | history) is known.

    python trainers/synthetic_demo.py
    python trainers/synthetic_demo.py methods=[td0,mc_bce] seeds=[0,1,2]

1. sample train / val / test episodes of ``HiddenProgressTask`` (a hidden progress state
   seen through noisy observations, terminal success label, exact values by an HMM filter);
2. for each method and seed, train a ``RecurrentSuccessPredictor`` with ``TDQCLoss``
   (``td0``: TDQC; ``td_lambda``; ``mc_bce``: TD1 targets with BCE, the RNN-BCE baseline;
   ``categorical``: HL-Gauss TD(0)), early-stopped on the validation per-step Brier;
3. print the held-out sequential Brier (averaged over time quantiles 0, .2, ..., 1, and per
   step) beside the Bayes-optimal Brier of the exact values; write ``results.json``.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.objectives.utils import ValueEstimators

from calibration_lib.validation import check_synthetic_demo_config
from torchrl_tdqc.data import to_padded_episodes
from torchrl_tdqc.data.synthetic import HiddenProgressTask
from torchrl_tdqc.modules import RecurrentSuccessPredictor
from torchrl_tdqc.objectives import TDQCLoss
from torchrl_tdqc.training import fit_predictor, predict_padded, quantile_brier, stepwise_brier

METHODS = {
    "td0": (ValueEstimators.TD0, "l2", False),
    "td_lambda": (ValueEstimators.TDLambda, "l2", False),
    "mc_bce": (ValueEstimators.TD1, "bce", False),
    "categorical": (ValueEstimators.TD0, "l2", True),
}


def train_method(name: str, cfg: DictConfig, splits: dict, seed: int):
    if name not in METHODS:
        raise ValueError(f"synthetic_demo: unknown method {name!r}; expected one of {sorted(METHODS)}")
    estimator, distance, categorical = METHODS[name]
    in_key = cfg.model.in_key
    torch.manual_seed(seed)
    net = RecurrentSuccessPredictor(
        in_key, tuple(splits["train"].get(in_key).shape[2:]), hidden_size=cfg.model.hidden_size,
        num_bins=cfg.num_bins if categorical else None,
    )
    loss = TDQCLoss(net, loss_function=distance, class_weights=cfg.train.class_weights,
                    delay_value=estimator != ValueEstimators.TD1)
    loss.make_value_estimator(estimator, **({"lmbda": cfg.lmbda} if estimator == ValueEstimators.TDLambda else {}))
    result = fit_predictor(
        net, loss, splits["train"], splits["val"], epochs=cfg.train.epochs, lr=cfg.train.lr,
        weight_decay=cfg.train.weight_decay, batch_size=cfg.train.batch_size, patience=cfg.train.patience,
        min_epochs=cfg.train.min_epochs,
        target_update_interval=cfg.train.target_update_interval, seed=seed,
    )
    return net, result


@hydra.main(version_base=None, config_path="config", config_name="synthetic_demo")
def main(cfg: DictConfig) -> None:
    check_synthetic_demo_config(cfg, list(METHODS))
    torch.set_num_threads(int(cfg.threads))
    task = HiddenProgressTask(num_tasks=cfg.task.num_tasks,
                              horizons=None if cfg.task.horizons is None else tuple(cfg.task.horizons),
                              noise=cfg.task.noise)
    rows = []
    print(f"{'method':<12} {'seed':>4} {'Brier(q-avg)':>12} {'optimal':>8} {'gap':>8} "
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
        for name in cfg.methods:
            start = time.perf_counter()
            net, result = train_method(name, cfg, splits, seed)
            pred = predict_padded(net, test)
            row = {
                "method": name, "seed": int(seed),
                "brier_quantile_avg": quantile_brier(pred, test), "optimal_quantile_avg": optimal_q,
                "brier_step": stepwise_brier(pred, test), "optimal_step": optimal_s,
                "best_epoch": result.best_epoch, "seconds": time.perf_counter() - start,
            }
            rows.append(row)
            print(f"{name:<12} {seed:>4} {row['brier_quantile_avg']:>12.4f} {optimal_q:>8.4f} "
                  f"{row['brier_quantile_avg'] - optimal_q:>+8.4f} {row['brier_step']:>11.4f} {optimal_s:>8.4f} "
                  f"{row['brier_step'] - optimal_s:>+8.4f} {result.best_epoch:>6} {row['seconds']:>7.1f}", flush=True)
    out = Path(cfg.run_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps({"config": OmegaConf.to_container(cfg, resolve=True),
                                                  "results": rows}, indent=2))
    print(f"results: {out / 'results.json'}")


if __name__ == "__main__":
    main()
