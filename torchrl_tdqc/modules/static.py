"""Static uncertainty scores of the policy's tokens, mapped to P(success) by isotonic regression.

The five baselines of the paper (the docs' :ref:`methods` section), per step ``t`` with ``D`` action
dimensions, ``p_t^i`` the probability of the chosen token of dimension ``i`` and ``H_t^i``
its entropy:

=========================  ==============================================
kind                       uncertainty score
=========================  ==============================================
``"max_prob"``             ``max_i(-log p_t^i)``
``"avg_prob"``             ``mean_i(-log p_t^i)``
``"running_avg_prob"``     mean over ``j <= t`` (same episode) of ``avg_prob``
``"avg_entropy"``          ``mean_i H_t^i``
``"running_avg_entropy"``  mean over ``j <= t`` of ``avg_entropy``
=========================  ==============================================

They are uncertainty scores, not probabilities. :meth:`StaticSuccessScorer.fit` fits a
monotone map score -> P(success) by isotonic regression (``sklearn``, direction chosen
automatically) of the label on the score over every real step of the *training*
episodes; nothing about an evaluated episode's future enters its score (unlike the
authors' per-rollout min-max normalisation).
"""
from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_tdqc._segments import segment_mean

__all__ = ["STATIC_SCORES", "StaticSuccessScorer", "static_signal", "static_uncertainty"]

STATIC_SCORES = ("max_prob", "avg_prob", "running_avg_prob", "avg_entropy", "running_avg_entropy")
_EPS = 1e-6


def static_signal(kind: str) -> str:
    """The per-step signal a static score reads: the chosen tokens' probabilities for the
    ``*_prob`` kinds, the per-dimension token entropies for the ``*_entropy`` kinds.

    Examples:
        >>> static_signal("running_avg_prob"), static_signal("avg_entropy")
        ('chosen_token_probs', 'token_entropy')
    """
    if kind not in STATIC_SCORES:
        raise ValueError(f"static score kind={kind!r}; expected one of {STATIC_SCORES}")
    return "chosen_token_probs" if kind.endswith("prob") else "token_entropy"


def static_uncertainty(
    kind: str,
    *,
    chosen_token_probs: torch.Tensor | None = None,
    token_entropy: torch.Tensor | None = None,
    is_init: torch.Tensor | None = None,
) -> torch.Tensor:
    """The uncertainty score ``[...]`` of one of :data:`STATIC_SCORES`.

    Args:
        kind: one of :data:`STATIC_SCORES`.

    Keyword Args:
        chosen_token_probs: ``[..., D]`` probabilities of the chosen tokens (the ``*_prob`` kinds).
        token_entropy: ``[..., D]`` per-dimension entropies (the ``*_entropy`` kinds).
        is_init: ``[..., T]`` bool (time = last batch dim), required by the running kinds;
            the running mean restarts where it is True.
    """
    if kind not in STATIC_SCORES:
        raise ValueError(f"static_uncertainty: kind={kind!r}; expected one of {STATIC_SCORES}")
    if static_signal(kind) == "chosen_token_probs":
        if chosen_token_probs is None:
            raise ValueError(f"static_uncertainty: kind={kind!r} needs chosen_token_probs [..., D]")
        surprise = -torch.log(chosen_token_probs.clamp_min(_EPS))
        score = surprise.amax(-1) if kind == "max_prob" else surprise.mean(-1)
    else:
        if token_entropy is None:
            raise ValueError(f"static_uncertainty: kind={kind!r} needs token_entropy [..., D]")
        score = token_entropy.mean(-1)
    if kind.startswith("running"):
        if is_init is None or is_init.shape != score.shape:
            raise ValueError(
                f"static_uncertainty: kind={kind!r} needs is_init of shape {tuple(score.shape)} "
                f"(time = last batch dim), got {None if is_init is None else tuple(is_init.shape)}"
            )
        score = segment_mean(score, is_init)
    return score


class StaticSuccessScorer(TensorDictModuleBase):
    """A static token score, mapped monotonically to P(success), as a TensorDict module.

    Call :meth:`fit` on the padded training episodes first; the module then writes
    ``"state_value"`` ``[B, T, 1]`` (clipped to ``[1e-6, 1 - 1e-6]``) and the raw
    ``"uncertainty_score"`` ``[B, T]``. The running kinds need ``[B, T]`` batches (time =
    last batch dim) with ``"is_init"``.

    Keyword Args:
        kind (str): one of :data:`STATIC_SCORES`.
        chosen_probs_key (NestedKey): ``[..., D]`` chosen-token probabilities. Defaults to
            ``"chosen_token_probs"``.
        entropy_key (NestedKey): ``[..., D]`` entropies. Defaults to ``"token_entropy"``.
        mask_key (NestedKey): real steps, used by :meth:`fit`. Defaults to ``"mask"``.
        label_key (NestedKey): the episode label, used by :meth:`fit`. Defaults to ``"success"``.
        out_key (NestedKey): Defaults to ``"state_value"``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> p = torch.tensor([[[0.9], [0.8]], [[0.3], [0.2]]])
        >>> td = TensorDict({"chosen_token_probs": p, "is_init": torch.tensor([[[True], [False]]] * 2),
        ...                  "mask": torch.ones(2, 2, dtype=torch.bool),
        ...                  "success": torch.tensor([[[1.0], [1.0]], [[0.0], [0.0]]])}, [2, 2])
        >>> scorer = StaticSuccessScorer(kind="avg_prob").fit(td)
        >>> scorer(td)["state_value"].squeeze(-1).round(decimals=3).tolist()
        [[1.0, 1.0], [0.0, 0.0]]
    """

    def __init__(
        self,
        *,
        kind: Literal["max_prob", "avg_prob", "running_avg_prob", "avg_entropy", "running_avg_entropy"],
        chosen_probs_key: NestedKey = "chosen_token_probs",
        entropy_key: NestedKey = "token_entropy",
        mask_key: NestedKey = "mask",
        label_key: NestedKey = "success",
        out_key: NestedKey = "state_value",
    ) -> None:
        super().__init__()
        if kind not in STATIC_SCORES:
            raise ValueError(f"StaticSuccessScorer: kind={kind!r}; expected one of {STATIC_SCORES}")
        self.kind = kind
        self.signal_key = chosen_probs_key if static_signal(kind) == "chosen_token_probs" else entropy_key
        self.mask_key = mask_key
        self.label_key = label_key
        self.in_keys = [self.signal_key] + (["is_init"] if kind.startswith("running") else [])
        self.out_keys = [out_key, "uncertainty_score"]
        self.register_buffer("thresholds_x", torch.zeros(0))
        self.register_buffer("thresholds_y", torch.zeros(0))

    @property
    def fitted(self) -> bool:
        return self.thresholds_x.numel() > 0

    def uncertainty(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The raw uncertainty score, shape ``tensordict.batch_size``."""
        if self.signal_key not in tensordict.keys(include_nested=True):
            raise ValueError(f"StaticSuccessScorer({self.kind}): key {self.signal_key!r} not in the input")
        signal = tensordict.get(self.signal_key)
        is_init = None
        if self.kind.startswith("running"):
            if "is_init" not in tensordict.keys():
                raise ValueError(f"StaticSuccessScorer({self.kind}): key 'is_init' not in the input")
            is_init = tensordict.get("is_init").reshape(tensordict.batch_size)
        return static_uncertainty(self.kind, **{static_signal(self.kind): signal}, is_init=is_init)

    def fit(self, padded: TensorDictBase) -> "StaticSuccessScorer":
        """Fits the isotonic map on every real step of ``[B, T]`` training episodes; returns ``self``."""
        from sklearn.isotonic import IsotonicRegression

        if padded.batch_dims != 2:
            raise ValueError(
                f"StaticSuccessScorer.fit: expected [B, T] padded episodes, got batch_size {tuple(padded.batch_size)}"
            )
        for key in (self.mask_key, self.label_key):
            if key not in padded.keys(include_nested=True):
                raise ValueError(f"StaticSuccessScorer.fit: key {key!r} not in the training episodes")
        mask = padded.get(self.mask_key).reshape(padded.batch_size)
        score = self.uncertainty(padded)[mask].double().numpy()
        label = padded.get(self.label_key).reshape(padded.batch_size)[mask].double().numpy()
        iso = IsotonicRegression(increasing="auto", out_of_bounds="clip", y_min=0.0, y_max=1.0)
        iso.fit(score, label)
        self.thresholds_x = torch.as_tensor(np.asarray(iso.X_thresholds_), dtype=torch.float64)
        self.thresholds_y = torch.as_tensor(np.asarray(iso.y_thresholds_), dtype=torch.float64)
        return self

    def _map(self, score: torch.Tensor) -> torch.Tensor:
        x, y = self.thresholds_x, self.thresholds_y
        s = score.double().clamp(x[0], x[-1])
        if len(x) == 1:
            return y.expand_as(s).clone()
        right = torch.searchsorted(x, s.contiguous(), right=True).clamp(1, len(x) - 1)
        left = right - 1
        span = (x[right] - x[left]).clamp_min(1e-300)
        frac = ((s - x[left]) / span).clamp(0, 1)
        return y[left] + frac * (y[right] - y[left])

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if not self.fitted:
            raise RuntimeError(f"StaticSuccessScorer({self.kind}): call fit(train_padded) before scoring")
        score = self.uncertainty(tensordict)
        value = self._map(score).clamp(_EPS, 1 - _EPS).to(torch.float32).unsqueeze(-1)
        tensordict.set(self.out_keys[0], value)
        tensordict.set(self.out_keys[1], score)
        return tensordict
