"""From a method spec to a trained predictor: network, loss, optimiser, early stopping.

:func:`build_predictor` and :func:`build_loss` turn a :class:`~calibration_lib.methods.MethodSpec`
and the model settings into the library's objects (``torchrl_tdqc.modules`` predictors,
``TDQCLoss`` with its value estimator, ``SafeCumulativeLoss``). :func:`fit_learned` trains
them with the library's loop (whole rollouts, loss, AdamW step, periodic hard target
update) and early-stops on the validation metric of the method (val-seen Brier at stop
time, or val-seen ROC-AUC for SAFE-MLP), keeping the best weights.
"""
from __future__ import annotations

import math
import sys
import warnings
from typing import Any, Mapping, Sequence

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.objectives.utils import ValueEstimators
from tqdm.auto import tqdm

from torchrl_tdqc.modules import MLPSuccessPredictor, RecurrentSuccessPredictor, start_head_at
from torchrl_tdqc.objectives import SafeCumulativeLoss, TDQCLoss
from torchrl_tdqc.training import fit_predictor, predict_padded

from .evaluation import cumulative_score, split_metrics
from .methods import MethodSpec

__all__ = ["SELECTION_METRICS", "build_predictor", "build_loss", "fit_learned"]


def build_predictor(spec: MethodSpec, input_shape: Sequence[int], model: Mapping[str, Any]) -> torch.nn.Module:
    """The method's network, sized by ``model`` (``rnn_hidden``, ``safe_hidden``, ``mlp_hidden``, ``head_hidden``)."""
    shape = tuple(int(s) for s in input_shape)
    if spec.predictor == "mlp":
        return MLPSuccessPredictor(spec.in_key, shape, hidden_size=int(model["mlp_hidden"]), num_layers=2,
                                   num_bins=spec.num_bins)
    if spec.predictor == "lstm":
        hidden = int(model["safe_hidden"])
        return RecurrentSuccessPredictor(
            spec.in_key, shape, hidden_size=hidden, rnn="lstm", projection_layers=spec.projection_layers,
            head_hidden=0 if spec.linear_head else int(model["head_hidden"]), num_bins=spec.num_bins,
        )
    if spec.predictor == "gru":
        return RecurrentSuccessPredictor(
            spec.in_key, shape, hidden_size=int(model["rnn_hidden"]), rnn="gru",
            projection_layers=spec.projection_layers, head_hidden=int(model["head_hidden"]), num_bins=spec.num_bins,
        )
    raise ValueError(f"build_predictor: method {spec.name!r} has no predictor")


def build_loss(spec: MethodSpec, predictor: torch.nn.Module, *, class_weights: str | None) -> torch.nn.Module:
    """``TDQCLoss`` with the spec's estimator (gamma = 1) and distance, or ``SafeCumulativeLoss``."""
    if spec.loss == "safe_cumulative":
        return SafeCumulativeLoss(predictor, class_weights=class_weights)
    # the Monte-Carlo target needs no target network
    loss = TDQCLoss(
        predictor, loss_function=spec.loss_function, class_weights=class_weights,
        delay_value=spec.estimator != "td1", sigma_ratio=spec.sigma_ratio,
    )
    if spec.estimator == "td0":
        loss.make_value_estimator(ValueEstimators.TD0, gamma=1.0)
    else:
        # TorchRL's vectorised TD(lambda)/TD(1) estimators are an O(T^2) conv1d: at T = 500 about
        # 8x slower than the recursion. TD(1) is TD(lambda = 1), bit for bit, because every
        # episode ends terminated (no bootstrap at the end; tested in test_offline_calibrate).
        lmbda = 1.0 if spec.estimator == "td1" else float(spec.lmbda)
        loss.make_value_estimator(ValueEstimators.TDLambda, gamma=1.0, lmbda=lmbda, vectorized=False)
    return loss


#: What early stopping (and the tuning grid) can select on, each turned into a score to minimise.
SELECTION_METRICS = ("brier", "roc_auc", "roc_auc_task_mean")


def _selection_metric(spec: MethodSpec, override: str | None) -> str:
    metric = override or spec.select_by
    if metric not in SELECTION_METRICS:
        raise ValueError(f"train.select_by={metric!r}; expected null (the method's own) or one of {SELECTION_METRICS}")
    if metric == "brier" and not spec.has_brier:
        return spec.select_by  # SAFE-MLP outputs no probability: it keeps its ROC-AUC
    return metric


def _selection_score(spec: MethodSpec, val_arrays: Mapping[str, np.ndarray], quantiles: Sequence[float],
                     metric: str = "brier"):
    """``(predictor, val) -> float`` to minimise: val-seen Brier at stop time, or minus a val-seen
    ROC-AUC (pooled, or within tasks: ``roc_auc_task_mean``, which no base-rate guess can raise)."""

    def score(predictor: torch.nn.Module, val: TensorDictBase) -> float:
        value = predict_padded(predictor, val)
        if spec.has_brier:
            prob = value.double().numpy()
            metrics = split_metrics(prob, 1.0 - prob, val_arrays, quantiles=quantiles)
        else:
            metrics = split_metrics(None, cumulative_score(value, val).double().numpy(), val_arrays,
                                    quantiles=quantiles)
        chosen = metrics["brier_stop"] if metric == "brier" else -metrics[metric]
        return math.inf if math.isnan(chosen) else float(chosen)

    return score


def fit_learned(
    spec: MethodSpec,
    train: TensorDictBase,
    val: TensorDictBase,
    val_arrays: Mapping[str, np.ndarray],
    *,
    hparams: Mapping[str, Any],
    settings: Mapping[str, Any],
    seed: int,
    quantiles: Sequence[float],
    progress: bool = False,
    desc: str = "",
) -> tuple[torch.nn.Module, dict[str, Any]]:
    """Trains a learned method on ``[B, T]`` training episodes, early-stopped on val-seen.

    The loop is :func:`torchrl_tdqc.training.fit_predictor` (shuffled whole episodes, AdamW,
    hard target copy, best val-seen weights restored); the validation score is the method's
    selection metric (:attr:`MethodSpec.select_by`).

    Args:
        spec: the method.
        train, val: ``[B, T]`` padded episodes (training, val-seen).
        val_arrays: ``split_arrays(val)``.

    Keyword Args:
        hparams: the tuned hyperparameters (``lr``, or any ``settings`` key to override).
        settings: ``epochs``, ``patience``, ``batch_episodes``, ``weight_decay``,
            ``target_update_interval``, ``class_weights``, ``grad_clip``, ``model`` sizes and
            ``select_by`` (``None``: the method's own metric; else one of :data:`SELECTION_METRICS`).
        seed: seeds the episode shuffling.

    Returns:
        ``(predictor with the best val-seen weights, summary)``; the summary holds the
        per-epoch history (``train_loss``, ``val``: the selection metric, minimised),
        ``best_epoch`` (0: the untrained network was best) and ``epochs_run``.
    """
    cfg = {**settings, **hparams}
    metric = _selection_metric(spec, cfg.get("select_by"))
    input_shape = train.get(spec.in_key).shape[2:]
    predictor = build_predictor(spec, input_shape, cfg["model"])
    if spec.num_bins is not None:
        # a categorical head started near uniform spends the budget drifting to the base rate
        # and stays one constant; started at the training success rate it learns (start_head_at)
        rate = float(train.get("success")[:, 0].float().mean())
        start_head_at(predictor, min(max(rate, 0.01), 0.99), sigma_ratio=spec.sigma_ratio)
    loss = build_loss(spec, predictor, class_weights=cfg.get("class_weights") or None)
    bar = tqdm(total=int(cfg["epochs"]), desc=f"{desc}: epochs", leave=False, disable=not progress, file=sys.stderr)

    def on_epoch(record: dict[str, float]) -> None:
        bar.update(1)
        bar.set_postfix(loss=f"{record['train_loss']:.4f}", val=f"{record['val']:.4f}")

    try:
        with warnings.catch_warnings():
            # fit_predictor probes the loss's target parameters before attaching its updater
            warnings.filterwarnings("ignore", message="No target network updater")
            result = fit_predictor(
                predictor, loss, train, val,
                epochs=int(cfg["epochs"]), lr=float(cfg["lr"]), weight_decay=float(cfg["weight_decay"]),
                batch_size=int(cfg["batch_episodes"]), patience=int(cfg["patience"]),
                target_update_interval=int(cfg["target_update_interval"]), max_grad_norm=cfg.get("grad_clip"),
                seed=int(seed), val_score=_selection_score(spec, val_arrays, quantiles, metric), callback=on_epoch,
            )
    finally:
        bar.close()
    predictor.eval()
    best = result.best_val if metric == "brier" else -result.best_val
    return predictor, {
        "history": result.history,
        "best_epoch": int(result.best_epoch),
        "epochs_run": len(result.history),
        "selected_by": f"val_seen {'brier_stop' if metric == 'brier' else metric}",
        "best_val": float(best),
    }
