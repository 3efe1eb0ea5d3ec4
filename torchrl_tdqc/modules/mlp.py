"""Per-step success predictor (the network of SAFE-MLP)."""
from __future__ import annotations

from typing import Sequence

from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP

from torchrl_tdqc.modules.heads import FlattenLast, ValueHead, input_size

__all__ = ["MLPSuccessPredictor"]


class MLPSuccessPredictor(TensorDictSequential):
    """P(success) from the current step's signal alone: ``MLP(in_key) -> "state_value"``.

    Each step is scored independently, so the module works on any batch shape ``[...]``
    and needs no recurrent state. With :class:`~torchrl_tdqc.objectives.SafeCumulativeLoss`
    it is SAFE-MLP; with :class:`~torchrl_tdqc.objectives.TDQCLoss` SAFE-MLP-BCE/-TDQC.

    Args:
        in_key (NestedKey): the per-step input, e.g. ``"features"`` ``[..., F]``.
        input_shape (int or sequence of int): its per-step shape.

    Keyword Args:
        hidden_size (int): width of the hidden layers. Defaults to 64 (the paper: 256).
        num_layers (int): number of hidden layers. Defaults to 2.
        num_bins (int, optional): categorical head over ``linspace(0, 1, m)``; ``None``
            (default) for a sigmoid head.
        out_key (NestedKey): where P(success) ``[..., 1]`` goes. Defaults to ``"state_value"``.

    Writes:
        ``"state_value_logits"`` ``[..., 1]`` or ``[..., m]`` and ``"state_value"`` ``[..., 1]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> net = MLPSuccessPredictor("features", 5, hidden_size=8)
        >>> net(TensorDict({"features": torch.randn(2, 3, 5)}, [2, 3]))["state_value"].shape
        torch.Size([2, 3, 1])
    """

    def __init__(
        self,
        in_key: NestedKey,
        input_shape: int | Sequence[int],
        *,
        hidden_size: int = 64,
        num_layers: int = 2,
        num_bins: int | None = None,
        out_key: NestedKey = "state_value",
    ) -> None:
        if not isinstance(hidden_size, int) or hidden_size <= 0:
            raise ValueError(f"MLPSuccessPredictor: hidden_size={hidden_size!r}; expected a positive int")
        if num_bins is not None and (not isinstance(num_bins, int) or num_bins < 2):
            raise ValueError(f"MLPSuccessPredictor: num_bins={num_bins!r}; expected None or an int >= 2")
        flat, ndims = input_size(input_shape)
        mlp = MLP(in_features=flat, out_features=1 if num_bins is None else num_bins,
                  num_cells=[hidden_size] * num_layers, activation_class=nn.ReLU)
        super().__init__(
            TensorDictModule(nn.Sequential(FlattenLast(ndims), mlp), in_keys=[in_key], out_keys=["state_value_logits"]),
            ValueHead(num_bins=num_bins, out_key=out_key),
        )
        self.num_bins = num_bins
        self.input_shape = (flat,) if isinstance(input_shape, int) else tuple(int(d) for d in input_shape)

    @property
    def support(self):
        return self.module[-1].support
