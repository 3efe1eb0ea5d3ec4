"""Fitting success predictors: a config-free, logger-free loop over a TorchRL loss.

:func:`fit_predictor` trains any predictor through any loss on whole padded episodes with
early stopping. The experiment layer's fit of a registered method (its network, loss and
selection metric from a config) is :func:`torchrl_tdqc.experiment.methods.fit_learned`.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field
from typing import Any, Callable

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import HardUpdate, LossModule, SoftUpdate

from torchrl_tdqc.metrics import sequential_brier

__all__ = ["FitResult", "fit_predictor", "predict_padded", "quantile_brier", "stepwise_brier"]


@torch.no_grad()
def predict_padded(
    predictor: TensorDictModuleBase,
    padded: TensorDictBase,
    *,
    batch_size: int = 256,
    out_key="state_value",
) -> torch.Tensor:
    """Scores ``[B, T]`` whole episodes in one packed recurrent pass per chunk.

    The predictor runs on a ``select``-ed copy inside ``set_recurrent_mode(True)`` (outside
    it, a recurrent module would treat the batch as ``B * T`` single steps).

    Returns:
        ``[B, T]`` scores (values on padded steps are meaningless).
    """
    if padded.batch_dims != 2:
        raise ValueError(f"predict_padded: expected [B, T] episodes, got batch_size {tuple(padded.batch_size)}")
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"predict_padded: batch_size={batch_size!r}; expected an int >= 1 (episodes per chunk)")
    was_training = predictor.training
    predictor.eval()
    chunks = []
    try:
        for start in range(0, padded.batch_size[0], batch_size):
            chunk = padded[start : start + batch_size].select(*predictor.in_keys, strict=False)
            with set_recurrent_mode(True):
                chunks.append(predictor(chunk).get(out_key).reshape(chunk.batch_size))
    finally:
        predictor.train(was_training)
    return torch.cat(chunks, 0)


def quantile_brier(score: torch.Tensor, padded: TensorDictBase, *, mask_key="mask", label_key="success") -> float:
    """Sequential Brier averaged over the time quantiles ``0, .2, ..., 1`` (metrics.sequential_brier)."""
    mask = padded.get(mask_key).reshape(padded.batch_size)
    labels = padded.get(label_key).reshape(padded.batch_size)[:, 0]
    result = sequential_brier(score.detach().cpu().numpy(), mask.cpu().numpy(), labels.cpu().numpy())
    return float(sum(result.pooled.values()) / len(result.pooled))


def stepwise_brier(score: torch.Tensor, padded: TensorDictBase, *, mask_key="mask", label_key="success") -> float:
    """Mean of ``(f(h_t) - y)^2`` over every real step (each step weighs the same).

    Unlike the quantile Brier, where the evaluated step ``floor(q T_i)`` depends on the
    episode's length (its future), this is a proper score: it is minimised, in
    expectation, by the true P(success | h_t), so it is the default early-stopping score.
    """
    mask = padded.get(mask_key).reshape(padded.batch_size)
    labels = padded.get(label_key).reshape(padded.batch_size)
    err = (score.to(labels.dtype) - labels).pow(2)
    return float(torch.where(mask, err, torch.zeros_like(err)).sum() / mask.sum().clamp_min(1))


@dataclass
class FitResult:
    """What :func:`fit_predictor` returns.

    Attributes:
        best_state: the predictor's ``state_dict`` at the best validation score.
        best_epoch: epoch (from 1) of the best validation score; 0 is before training.
        best_val: the best validation score (lower is better).
        history: one record per epoch: ``epoch``, ``train_loss``, ``td_error`` (if the loss
            reports it), ``val``, ``grad_steps``.
    """

    best_state: dict[str, torch.Tensor]
    best_epoch: int
    best_val: float
    history: list[dict[str, float]] = field(default_factory=list)


def fit_predictor(
    predictor: TensorDictModuleBase,
    loss: LossModule,
    train_padded: TensorDictBase,
    val_padded: TensorDictBase,
    *,
    epochs: int = 30,
    lr: float = 1e-3,
    weight_decay: float = 0.01,
    batch_size: int = 64,
    patience: int | None = 10,
    min_epochs: int = 0,
    target_update_interval: int | None = 10,
    tau: float | None = None,
    max_grad_norm: float | None = 1.0,
    seed: int = 0,
    val_score: Callable[[TensorDictModuleBase, TensorDictBase], float] | None = None,
    restore_best: bool = True,
    callback: Callable[[dict[str, float]], Any] | None = None,
) -> FitResult:
    """Trains ``predictor`` through ``loss`` on whole padded episodes, early-stopping on validation.

    Each epoch shuffles the training episodes (a generator seeded with ``seed``) into
    ``[batch_size, T]`` batches, trimmed to their longest episode, and takes one AdamW step
    per batch on the predictor's own parameters (the target copy is never regularised).
    A target network, if the loss has one, is moved by ``HardUpdate`` every
    ``target_update_interval`` steps (the paper: 10) or, with ``tau``, by ``SoftUpdate``.
    After every epoch the validation score is computed (default: the Brier of
    ``state_value`` over every real step, :func:`stepwise_brier`, a proper score; the
    quantile-averaged Brier rewards predictors biased by the episode-length selection);
    training stops after ``patience`` epochs without improvement.

    Args:
        predictor: the module the loss trains (its parameters are updated in place).
        loss: e.g. :class:`~torchrl_tdqc.objectives.TDQCLoss` built on ``predictor``.
        train_padded, val_padded: ``[B, T]`` episodes from ``to_padded_episodes``.

    Keyword Args:
        epochs, lr, weight_decay, batch_size, patience (None: no early stopping),
        min_epochs (no early stop before this many epochs: a categorical head may sit on a
        plateau for its first epochs),
        target_update_interval, tau, max_grad_norm (None: no clipping), seed: as above.
        val_score: ``(predictor, val_padded) -> float`` to minimise instead of the Brier.
        restore_best: load ``best_state`` into the predictor before returning. Defaults to True.
        callback: called with each epoch's record (logging hooks).

    Returns:
        a :class:`FitResult`.

    Examples:
        >>> import torch
        >>> from torchrl_tdqc.data import to_padded_episodes
        >>> from torchrl_tdqc.data.synthetic import HiddenProgressTask
        >>> from torchrl_tdqc.modules import RecurrentSuccessPredictor
        >>> from torchrl_tdqc.objectives import TDQCLoss
        >>> task = HiddenProgressTask()
        >>> train, val = (to_padded_episodes(task.sample(64, seed=s)) for s in (0, 1))
        >>> _ = torch.manual_seed(0)
        >>> net = RecurrentSuccessPredictor("features", (8,), hidden_size=16)
        >>> result = fit_predictor(net, TDQCLoss(net, class_weights=None), train, val, epochs=2, batch_size=32)
        >>> len(result.history)
        2
    """
    for name, padded in (("train_padded", train_padded), ("val_padded", val_padded)):
        if not isinstance(padded, TensorDictBase) or padded.batch_dims != 2:
            raise ValueError(f"fit_predictor: {name} must be [B, T] padded episodes")
        if "mask" not in padded.keys():
            raise ValueError(f"fit_predictor: {name} has no 'mask' (use to_padded_episodes)")
        if padded.batch_size[0] == 0 or not bool(padded.get("mask").any()):
            raise ValueError(f"fit_predictor: {name} holds no episode (batch_size {tuple(padded.batch_size)})")
    if epochs < 1 or batch_size < 1:
        raise ValueError(f"fit_predictor: epochs={epochs}, batch_size={batch_size}; expected >= 1")
    score_fn = val_score or (lambda net, padded: stepwise_brier(predict_padded(net, padded), padded))
    params = [p for p in predictor.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)
    updater = None
    # only delay_value is read: touching target_value_network_params before an updater is
    # attached makes TorchRL warn
    if getattr(loss, "delay_value", False):
        if tau is not None:
            updater = SoftUpdate(loss, tau=tau)
        elif target_update_interval is not None:
            # HardUpdate copies every interval + 1 steps
            updater = HardUpdate(loss, value_network_update_interval=max(target_update_interval - 1, 0))
    generator = torch.Generator().manual_seed(int(seed))
    lengths = train_padded.get("mask").sum(-1)
    num_train = train_padded.batch_size[0]
    best_val = score_fn(predictor, val_padded)
    best_state = copy.deepcopy(predictor.state_dict())
    best_epoch, stale, grad_steps = 0, 0, 0
    history: list[dict[str, float]] = []
    for epoch in range(1, epochs + 1):
        order = torch.randperm(num_train, generator=generator)
        losses, errors = [], []
        for start in range(0, num_train, batch_size):
            rows = order[start : start + batch_size]
            batch = train_padded[rows][:, : int(lengths[rows].max())]
            out = loss(batch)
            optimizer.zero_grad()
            out["loss_value"].backward()
            if max_grad_norm is not None:
                torch.nn.utils.clip_grad_norm_(params, max_grad_norm)
            optimizer.step()
            if updater is not None:
                updater.step()
            grad_steps += 1
            losses.append(float(out["loss_value"].detach()))
            if "td_error" in out.keys():
                errors.append(float(out["td_error"]))
        val = score_fn(predictor, val_padded)
        record = {
            "epoch": epoch,
            "train_loss": sum(losses) / len(losses),
            "val": val,
            "grad_steps": grad_steps,
        }
        if errors:
            record["td_error"] = sum(errors) / len(errors)
        history.append(record)
        if callback is not None:
            callback(record)
        if math.isfinite(val) and val < best_val:
            best_val, best_epoch, stale = val, epoch, 0
            best_state = copy.deepcopy(predictor.state_dict())
        else:
            stale += 1
            if patience is not None and stale >= patience and epoch >= min_epochs:
                break
    if restore_best:
        predictor.load_state_dict(best_state)
    return FitResult(best_state=best_state, best_epoch=best_epoch, best_val=best_val, history=history)
