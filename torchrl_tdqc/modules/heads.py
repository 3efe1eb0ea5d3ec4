"""Value heads: from a network's raw output to ``"state_value"`` = P(success) in (0, 1)."""
from __future__ import annotations

import math

import torch
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP

from torchrl_tdqc.objectives.hl_gauss import hl_gauss_projection

__all__ = ["ValueHead", "value_support", "start_head_at"]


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


def start_head_at(predictor: nn.Module, value: float, *, sigma_ratio: float = 0.75) -> nn.Module:
    """Makes a success predictor output P(success) ~= ``value`` for every input, in place.

    The last ``nn.Linear`` before the :class:`ValueHead` gets zero weights and the bias of
    the constant answer: ``logit(value)`` for a scalar head; for a categorical head the log
    of the HL-Gauss projection of ``value`` (floored at 1e-6), the distribution the
    categorical loss pulls towards with the same ``sigma_ratio``. Training then starts from
    the constant predictor instead of a near-uniform distribution over the bins, whose mean
    (0.5) a categorical head moves only slowly: Adam moves each logit by about the learning
    rate per step, and a peaked distribution needs large logit changes to shift its mean.

    Args:
        predictor: a module holding one :class:`ValueHead` after its output layer, e.g.
            :class:`~torchrl_tdqc.modules.RecurrentSuccessPredictor` or
            :class:`~torchrl_tdqc.modules.MLPSuccessPredictor`.
        value: the starting P(success), in (0, 1) (e.g. the training success rate).

    Keyword Args:
        sigma_ratio (float): HL-Gauss ``sigma / bin width`` of a categorical head (use the
            loss's). Defaults to 0.75.

    Raises:
        ValueError: ``value`` outside (0, 1), or a predictor without one ``ValueHead`` after a
            linear layer of the head's width.

    Returns:
        the predictor.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_tdqc.modules import MLPSuccessPredictor
        >>> net = start_head_at(MLPSuccessPredictor("features", 3, num_bins=21), 0.7)
        >>> out = net(TensorDict({"features": torch.randn(4, 3)}, [4]))
        >>> [round(v, 4) for v in out["state_value"].squeeze(-1).tolist()]
        [0.7, 0.7, 0.7, 0.7]
    """
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 < float(value) < 1.0:
        raise ValueError(f"start_head_at: value={value!r}; expected a float in (0, 1)")
    heads = [m for m in predictor.modules() if isinstance(m, ValueHead)]
    linears = [m for m in predictor.modules() if isinstance(m, nn.Linear)]
    width = None if len(heads) != 1 else (1 if heads[0].num_bins is None else heads[0].num_bins)
    if width is None or not linears or linears[-1].out_features != width:
        raise ValueError(
            f"start_head_at: {type(predictor).__name__} must hold one ValueHead after a linear output layer of "
            f"its width; found {len(heads)} ValueHead(s) and {len(linears)} nn.Linear layer(s)"
        )
    head, last = heads[0], linears[-1]
    value = float(value)
    with torch.no_grad():
        if head.num_bins is None:
            bias = torch.full((1,), math.log(value / (1.0 - value)))
        else:
            probs = hl_gauss_projection(torch.tensor([value]), head.support, sigma_ratio=sigma_ratio)
            bias = probs.reshape(-1).clamp_min(1e-6).log()
        last.weight.zero_()
        last.bias.copy_(bias.to(last.bias))
    return predictor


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
    """``(Linear, LayerNorm, ReLU) x layers``, a ``torchrl.modules.MLP``: the recurrent predictor's input projection.

    Raises:
        ValueError: ``layers`` (the ``projection_layers`` knob) is not an int >= 0.
    """
    if isinstance(layers, bool) or not isinstance(layers, int) or layers < 0:
        # a negative count built a projection whose width the recurrent cell did not expect,
        # failing only at the first forward pass
        raise ValueError(f"projection_layers={layers!r}; expected an int >= 0 (0 feeds the input to the cell)")
    if layers == 0:
        return []
    return [MLP(in_features=in_features, out_features=width, num_cells=[width] * (layers - 1), activation_class=nn.ReLU,
                norm_class=nn.LayerNorm, norm_kwargs={"normalized_shape": width}, activate_last_layer=True)]
