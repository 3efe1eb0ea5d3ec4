"""Several per-step signals side by side, as one predictor input."""
from __future__ import annotations

import math
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

__all__ = ["JoinedInputs", "check_scales", "join_signals"]


def check_scales(scales: Sequence[float] | None, num_signals: int, where: str) -> tuple[float, ...] | None:
    """``scales`` as a tuple of finite positive floats, one per signal (``None`` stays ``None``); a
    ``ValueError`` naming ``where`` otherwise."""
    if scales is None:
        return None
    scales = tuple(scales)
    if len(scales) != num_signals or any(
        isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) or x <= 0 for x in scales
    ):
        raise ValueError(f"{where}: scales={list(scales)}; expected {num_signals} finite numbers > 0, one per signal")
    return tuple(float(x) for x in scales)


def join_signals(tensors: Sequence[torch.Tensor], event_dims: Sequence[int],
                 scales: Sequence[float] | None = None) -> torch.Tensor:
    """Each tensor's last ``event_dims[i]`` dims flattened (times ``scales[i]`` if given), then all
    concatenated in order: ``[..., F]``.

    The leading (batch) dims must agree. The result's dtype is float32 or wider; an integer signal
    (a step count) is converted before it is scaled.

    Examples:
        >>> join_signals([torch.ones(2, 4, 10), torch.zeros(2, 4)], [2, 1]).shape
        torch.Size([2, 44])
        >>> join_signals([torch.ones(2, 3), torch.tensor([[0], [250]])], [1, 1], scales=[1.0, 1 / 500])[:, -1]
        tensor([0.0000, 0.5000])
    """
    if len(tensors) != len(event_dims) or not tensors:
        raise ValueError(f"join_signals: {len(tensors)} tensors for {len(event_dims)} event_dims; expected as many, "
                         "at least one")
    scales = check_scales(scales, len(tensors), "join_signals")
    flat = [x.flatten(x.dim() - d) if d > 1 else (x.unsqueeze(-1) if d == 0 else x)
            for x, d in zip(tensors, event_dims)]
    batch = {tuple(x.shape[:-1]) for x in flat}
    if len(batch) != 1:
        raise ValueError(f"join_signals: the signals' leading dims differ ({sorted(batch)}); check event_dims "
                         f"{list(event_dims)} against the shapes {[tuple(x.shape) for x in tensors]}")
    dtype = torch.promote_types(torch.float32, flat[0].dtype)
    flat = [x.to(dtype) for x in flat]
    if scales is not None:
        flat = [x * scale if scale != 1.0 else x for x, scale in zip(flat, scales)]
    return torch.cat(flat, dim=-1)


class JoinedInputs(TensorDictModuleBase):
    """Writes ``out_key`` ``[*batch, F]``: the ``in_keys`` signals, each flattened over its per-step dims,
    side by side (:func:`join_signals`).

    What a predictor trained on a joined input (``torchrl_tdqc.experiment.methods.JoinedInputsSpec``)
    reads online: the signals are the policy's per-step outputs, not the env's, so this module goes
    after the policy, e.g. ``TensorDictSequential(policy, JoinedInputs(...), monitor)``, or before the
    predictor over recorded episodes.

    Args:
        in_keys: the signals, in the order the predictor was trained on.
        event_dims: each signal's number of per-step dims (``"token_probs"`` ``[D, K]``: 2;
            ``"token_disagreement"`` ``[D]``: 1).
        out_key: the joined input's key.

    Keyword Args:
        scales: one factor per signal (``None``: all 1), e.g. ``1 / 500`` for ``"step_count"``, the
            elapsed time as a fraction of a 500-step budget.

    Examples:
        >>> from tensordict import TensorDict
        >>> join = JoinedInputs(["token_probs", "token_disagreement"], [2, 1], "token_probs_disagreement")
        >>> td = TensorDict({"token_probs": torch.rand(3, 4, 10), "token_disagreement": torch.rand(3, 4)}, [3])
        >>> join(td)["token_probs_disagreement"].shape
        torch.Size([3, 44])
    """

    def __init__(self, in_keys: Sequence[NestedKey], event_dims: Sequence[int], out_key: NestedKey, *,
                 scales: Sequence[float] | None = None) -> None:
        super().__init__()
        if len(in_keys) != len(event_dims) or len(in_keys) < 2:
            raise ValueError(f"JoinedInputs: in_keys={list(in_keys)}, event_dims={list(event_dims)}; expected at least "
                             "two keys and one event_dims entry per key")
        if any(isinstance(d, bool) or not isinstance(d, int) or d < 0 for d in event_dims):
            raise ValueError(f"JoinedInputs: event_dims={list(event_dims)}; expected ints >= 0")
        self.in_keys, self.out_keys = list(in_keys), [out_key]
        self.event_dims = tuple(event_dims)
        self.scales = check_scales(scales, len(self.in_keys), "JoinedInputs")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        signals = [tensordict.get(key, None) for key in self.in_keys]
        missing = [key for key, signal in zip(self.in_keys, signals) if signal is None]
        if missing:
            raise KeyError(f"JoinedInputs: the tensordict lacks {missing}; it has "
                           f"{sorted(map(str, tensordict.keys(True, True)))} (put this module after the policy "
                           "that writes them, in an env whose transforms write the others, e.g. StepCounter's "
                           "'step_count')")
        tensordict.set(self.out_keys[0], join_signals(signals, self.event_dims, self.scales))
        return tensordict
