"""Value heads: from a network's raw output to ``"state_value"`` = P(success) in (0, 1)."""
from __future__ import annotations

import torch
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP

__all__ = ["ValueHead", "value_support"]


def value_support(num_bins: int) -> torch.Tensor:
    """The categorical value support ``linspace(0, 1, num_bins)`` (bin spacing ``1 / (num_bins - 1)``)."""
    if not isinstance(num_bins, int) or num_bins < 2:
        raise ValueError(f"value_support: num_bins={num_bins!r}; expected an int >= 2")
    return torch.linspace(0.0, 1.0, num_bins)


class ValueHead(TensorDictModuleBase):
    """Turns logits into a success probability.

    With ``num_bins=None`` the logits are ``[..., 1]`` and ``state_value = sigmoid(logits)``.
    With ``num_bins=m`` the logits ``[..., m]`` are a categorical distribution over the value
    bins ``linspace(0, 1, m)`` and ``state_value`` ``[..., 1]`` is its expectation.

    Keyword Args:
        num_bins (int, optional): number of value bins; ``None`` for a scalar head.
        in_key (NestedKey): the logits. Defaults to ``"state_value_logits"``.
        out_key (NestedKey): the probability. Defaults to ``"state_value"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> head = ValueHead(num_bins=3)
        >>> td = head(TensorDict({"state_value_logits": torch.zeros(2, 3)}, [2]))
        >>> td["state_value"].squeeze(-1).tolist()
        [0.5, 0.5]
    """

    def __init__(
        self,
        *,
        num_bins: int | None = None,
        in_key: NestedKey = "state_value_logits",
        out_key: NestedKey = "state_value",
    ) -> None:
        super().__init__()
        self.num_bins = num_bins
        self.in_keys = [in_key]
        self.out_keys = [out_key]
        if num_bins is not None:
            self.register_buffer("support", value_support(num_bins))
        else:
            self.support = None

    def value_of(self, logits: torch.Tensor) -> torch.Tensor:
        """P(success) ``[..., 1]`` for logits ``[..., 1]`` or ``[..., m]``, on plain tensors."""
        if self.num_bins is None:
            return torch.sigmoid(logits)
        return (torch.softmax(logits, -1) * self.support).sum(-1, keepdim=True)

    def forward(self, tensordict):
        tensordict.set(self.out_keys[0], self.value_of(tensordict.get(self.in_keys[0])))
        return tensordict


class FlattenLast(nn.Module):
    """Flattens the last ``ndims`` dimensions (``[..., D, K]`` -> ``[..., D * K]``)."""

    def __init__(self, ndims: int) -> None:
        super().__init__()
        self.ndims = ndims

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.ndims <= 1:
            return x
        return x.flatten(-self.ndims)


def input_size(input_shape) -> tuple[int, int]:
    """``(flat size, number of dims)`` of a per-step input shape, validated."""
    if isinstance(input_shape, int):
        input_shape = (input_shape,)
    input_shape = tuple(input_shape)
    if not input_shape or any((not isinstance(s, int)) or s <= 0 for s in input_shape):
        raise ValueError(f"input_shape={input_shape!r}; expected a non-empty tuple of positive ints")
    size = 1
    for s in input_shape:
        size *= s
    return size, len(input_shape)


def projection(in_features: int, width: int, layers: int) -> list[nn.Module]:
    """``(Linear, LayerNorm, ReLU) x layers``, a ``torchrl.modules.MLP``: the recurrent predictor's input projection."""
    if layers == 0:
        return []
    return [MLP(in_features=in_features, out_features=width, num_cells=[width] * (layers - 1), activation_class=nn.ReLU,
                norm_class=nn.LayerNorm, norm_kwargs={"normalized_shape": width}, activate_last_layer=True)]
