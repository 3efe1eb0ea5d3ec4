"""SAFE-MLP's cumulative failure-score loss (the docs' :ref:`methods` section)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from torchrl_tdqc._segments import segment_cumsum
from torchrl_tdqc.objectives.weights import check_class_weights, masked_mean, rollout_class_weights

__all__ = ["SafeCumulativeLoss", "cumulative_failure_score"]


def cumulative_failure_score(state_value: torch.Tensor, is_init: torch.Tensor) -> torch.Tensor:
    """SAFE-MLP's score ``S_t = sum_{tau <= t} (1 - state_value_tau)`` within each episode.

    ``1 - state_value = sigmoid(-logit)`` is SAFE's per-step ``sigmoid(MLP(e_tau))`` with the
    sign of the logit flipped (the predictor's positive class is success). ``S_t`` is a
    failure score, not a probability: it ranks rollouts (ROC-AUC, conformal bands) but has
    no Brier score.

    Args:
        state_value: ``[B, T, 1]`` or ``[B, T]`` per-step outputs in (0, 1).
        is_init: ``[B, T, 1]`` or ``[B, T]`` bool; the sum restarts where True.

    Returns:
        ``[B, T]`` cumulative failure scores.
    """
    if state_value.shape[-1:] == (1,) and state_value.ndim >= 2:
        state_value = state_value.squeeze(-1)
    is_init = is_init.reshape(state_value.shape)
    return segment_cumsum(1.0 - state_value, is_init)


class SafeCumulativeLoss(LossModule):
    """SAFE-MLP: a per-step network whose cumulative failure score separates the classes.

    ``S_t = sum_{tau <= t} (1 - f(e_tau))`` (see :func:`cumulative_failure_score`); the
    per-step loss is ``S_t`` on successful rollouts and ``-S_t`` on failed ones, averaged
    over real steps with rollout-level class weights.

    Args:
        network (TensorDictModule): a per-step predictor writing ``"state_value"``
            ``[B, T, 1]``, e.g. :class:`~torchrl_tdqc.modules.MLPSuccessPredictor`.

    Keyword Args:
        class_weights (str, Tensor or None): ``"balanced"`` (default): ``w_c = N / (n_c + 1)``
            over the batch's rollouts; a float tensor ``[w_fail, w_succ]`` of finite weights
            >= 0, not both 0; or ``None``. Anything else raises ``TypeError``.

    Reads: the network's in_keys, ``"is_init"`` ``[B, T, 1]``, ``"mask"`` ``[B, T]``,
    ``"success"`` ``[B, T, 1]``. Returns ``"loss_value"`` and ``"score_mean"`` (detached).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_tdqc.data import build_dataset, to_padded_episodes
        >>> from torchrl_tdqc.modules import MLPSuccessPredictor
        >>> eps = [TensorDict({"features": torch.randn(t, 3), "task_id": torch.zeros(t, dtype=torch.long)}, [t])
        ...        for t in (4, 2)]
        >>> batch = to_padded_episodes(build_dataset(eps, labels=[1, 0]))
        >>> loss = SafeCumulativeLoss(MLPSuccessPredictor("features", 3, hidden_size=8))
        >>> loss(batch)["loss_value"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Keys the loss reads.

        Attributes:
            value (NestedKey): per-step P(success) ``[B, T, 1]``. Defaults to ``"state_value"``.
            mask (NestedKey): real steps ``[B, T]``. Defaults to ``"mask"``.
            success (NestedKey): the label ``[B, T, 1]``. Defaults to ``"success"``.
            is_init (NestedKey): first steps ``[B, T, 1]``. Defaults to ``"is_init"``.
        """

        value: NestedKey = "state_value"
        mask: NestedKey = "mask"
        success: NestedKey = "success"
        is_init: NestedKey = "is_init"

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys = ["loss_value", "score_mean"]

    network: TensorDictModule
    network_params: TensorDictParams
    target_network_params: TensorDictParams

    def __init__(
        self,
        network: TensorDictModule,
        *,
        class_weights: Literal["balanced"] | torch.Tensor | None = "balanced",
    ) -> None:
        class_weights = check_class_weights(class_weights, "SafeCumulativeLoss")
        super().__init__()
        self.class_weights = class_weights
        self.convert_to_functional(network, "network", create_target_params=False)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        keys = self.tensor_keys
        return list(dict.fromkeys([*self.network.in_keys, keys.mask, keys.success, keys.is_init]))

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        if tensordict.batch_dims != 2:
            raise ValueError(
                f"SafeCumulativeLoss: expected a [B, T] batch, got batch_size {tuple(tensordict.batch_size)}"
            )
        keys = tensordict.keys(include_nested=True)
        for key in (self.tensor_keys.mask, self.tensor_keys.success, self.tensor_keys.is_init):
            if key not in keys:
                raise ValueError(f"SafeCumulativeLoss: key {key!r} not found in the batch (see set_keys)")
        shape = tensordict.batch_size
        mask = tensordict.get(self.tensor_keys.mask).reshape(shape)
        success = tensordict.get(self.tensor_keys.success).reshape(shape)
        is_init = tensordict.get(self.tensor_keys.is_init).reshape(shape)
        net_in = tensordict.select(*self.network.in_keys, strict=False)
        with self.network_params.to_module(self.network, preserve_module_state=False):
            out = self.network(net_in)
        value = out.get(self.tensor_keys.value).reshape(shape)
        # padded steps may hold anything: keep them out of the running sum
        value = torch.where(mask, value, torch.ones_like(value))
        score = cumulative_failure_score(value, is_init)
        per_step = torch.where(success > 0.5, score, -score)
        weights = None
        if isinstance(self.class_weights, torch.Tensor):
            w_fail, w_succ = self.class_weights.to(value)
            weights = torch.where(success > 0.5, w_succ, w_fail)
        elif self.class_weights == "balanced":
            w_fail, w_succ = rollout_class_weights(success[is_init & mask])
            weights = torch.where(success > 0.5, w_succ, w_fail)
        return TensorDict(
            {"loss_value": masked_mean(per_step, mask, weights), "score_mean": masked_mean(score.detach(), mask)},
            [],
        )
