"""Predictor inputs from any token-head TorchRL VLA: top-k probabilities, entropy, chosen-token probabilities.

A token-head :class:`~torchrl.modules.vla.VLAWrapperBase` (``action_head="tokens"``)
writes its per-dimension token logits ``[..., H, D, V]`` under
``("vla_action", "logits")`` (with ``return_logits=True``) and the executed tokens
``[..., H, D]`` under ``("vla_action", "tokens")``. The black-box success predictors of
this library read three summaries of that distribution, one per action dimension, at
the chunk step that is executed now:

* ``"token_probs"`` ``[..., D, K]``: the ``K`` largest token probabilities, sorted descending;
* ``"token_entropy"`` ``[..., D]``: the entropy of each dimension's categorical (nats);
* ``"chosen_token_probs"`` ``[..., D]``: the probability of the executed token.

All three use the model's own distribution (``softmax(logits)``, temperature 1), whatever
temperature the actions were sampled at. :func:`token_signals` computes them from
tensors; :class:`VLATokenSignals` is the TensorDict module to put after the VLA.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.modules.vla import VLAWrapperBase

from torchrl_tdqc._keys import KeyedModuleMixin, direct_access, key_tuple, read_entry, write_entry

__all__ = ["TokenSignals", "token_signals", "VLATokenSignals", "check_token_vla"]


class TokenSignals(NamedTuple):
    """The per-step predictor inputs of a token head (see :func:`token_signals`)."""

    token_probs: torch.Tensor
    token_entropy: torch.Tensor
    chosen_token_probs: torch.Tensor | None
    chosen_token_log_probs: torch.Tensor | None


def token_signals(logits: torch.Tensor, tokens: torch.Tensor | None = None, *, top_k: int = 10) -> TokenSignals:
    """Top-k probabilities, entropy and chosen-token probabilities of per-dimension token logits.

    Args:
        logits: ``[..., D, V]`` unnormalised token logits, one categorical per action dimension.
        tokens: ``[..., D]`` int64 executed tokens, optional.

    Keyword Args:
        top_k (int): probabilities kept per dimension, ``1 <= top_k <= V``. Defaults to 10.

    Returns:
        :class:`TokenSignals` with ``token_probs`` ``[..., D, top_k]`` (sorted descending),
        ``token_entropy`` ``[..., D]``, ``chosen_token_probs`` and ``chosen_token_log_probs``
        ``[..., D]`` (``None`` without ``tokens``).

    Examples:
        >>> import torch
        >>> logits = torch.log(torch.tensor([[0.5, 0.3, 0.2]]))
        >>> out = token_signals(logits, torch.tensor([1]), top_k=2)
        >>> [round(p, 4) for p in out.token_probs[0].tolist()], round(float(out.chosen_token_probs), 4)
        ([0.5, 0.3], 0.3)
        >>> round(float(out.token_entropy), 4)  # -(0.5 ln 0.5 + 0.3 ln 0.3 + 0.2 ln 0.2)
        1.0297
    """
    if not isinstance(logits, torch.Tensor) or logits.dim() < 2:
        found = tuple(logits.shape) if isinstance(logits, torch.Tensor) else type(logits).__name__
        raise ValueError(f"token_signals: logits must be a tensor [..., D, V], got {found}")
    vocab = logits.shape[-1]
    if isinstance(top_k, bool) or not isinstance(top_k, int) or not 1 <= top_k <= vocab:
        raise ValueError(f"token_signals: top_k={top_k!r}; expected an int in [1, V={vocab}]")
    if tokens is not None and tuple(tokens.shape) != tuple(logits.shape[:-1]):
        raise ValueError(
            f"token_signals: tokens shape {tuple(tokens.shape)} does not match logits {tuple(logits.shape)} "
            f"(expected {tuple(logits.shape[:-1])})"
        )
    # One log-softmax serves all three summaries (and keeps them mutually consistent).
    log_probs = torch.log_softmax(logits, -1)
    probs = log_probs.exp()
    chosen_log = None if tokens is None else log_probs.gather(-1, tokens.long().unsqueeze(-1)).squeeze(-1)
    chosen = None if chosen_log is None else chosen_log.exp()  # the same numbers as gathering probs
    return TokenSignals(probs.topk(top_k, dim=-1).values, -(probs * log_probs).sum(-1), chosen, chosen_log)


def _step_signals(
    logits: torch.Tensor, tokens: torch.Tensor, chunk_step: int, top_k: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`token_signals`' ``token_probs``, ``token_entropy`` and ``chosen_token_probs`` at one chunk
    step of ``[..., H, D, V]`` logits and ``[..., H, D]`` tokens (checked by the caller), with its ops
    in its order: the same numbers."""
    log_probs = torch.log_softmax(logits.select(-3, chunk_step), -1)
    probs = log_probs.exp()
    chosen = log_probs.gather(-1, tokens.select(-2, chunk_step).long().unsqueeze(-1)).squeeze(-1).exp()
    return probs.topk(top_k, dim=-1).values, -(probs * log_probs).sum(-1), chosen


_SCRIPTED: list = []
_FUSED: list = []


def _load_fused():
    """:func:`~torchrl_tdqc.modules.fused.fused_token_signals`, imported once (numba loads at first use)."""
    from torchrl_tdqc.modules.fused import fused_token_signals

    _FUSED.append(fused_token_signals)
    return fused_token_signals


def _signals_step():
    """:func:`_step_signals` under TorchScript (compiled at first use), or itself without TorchScript.

    A monitor's step calls it once per env step on ``[1, 4, 256]`` logits, where each of its ten
    ops costs more in Python dispatch than in arithmetic; TorchScript's interpreter calls the same
    kernels in the same order with less overhead each.
    """
    if not _SCRIPTED:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit is deprecated, not gone
                _SCRIPTED.append(torch.jit.script(_step_signals))
        except Exception:  # noqa: BLE001 - a torch without TorchScript: the Python function, same numbers
            _SCRIPTED.append(_step_signals)
    return _SCRIPTED[0]


def check_token_vla(
    policy: object, owner: str, *, chunk_size_one: bool = True, need_tokenizer: bool = True
) -> VLAWrapperBase:
    """``policy`` if it is a token-head VLA (with a tokenizer, chunk size 1, as asked), else a clear error."""
    if not isinstance(policy, VLAWrapperBase):
        raise TypeError(
            f"{owner}: policy must be a torchrl.modules.vla.VLAWrapperBase with a token head "
            f"(e.g. TinyVLA(action_head='tokens', ...)); got {type(policy).__name__}"
        )
    if policy.action_head != "tokens":
        raise ValueError(f"{owner}: the VLA's action_head is {policy.action_head!r}; a token head ('tokens') is needed")
    if need_tokenizer and policy.action_tokenizer is None:
        raise ValueError(
            f"{owner}: the VLA has no action_tokenizer to decode tokens into actions; build it with "
            "action_tokenizer=UniformActionTokenizer(...) (torchrl.data.vla)"
        )
    if chunk_size_one and policy.chunk_size != 1:
        raise ValueError(
            f"{owner}: the VLA's chunk_size is {policy.chunk_size}; this module re-plans at every step and "
            "needs chunk_size=1"
        )
    return policy


class VLATokenSignals(KeyedModuleMixin, TensorDictModuleBase):
    """Writes the predictors' per-step inputs from a token-head VLA's logits and tokens.

    Put it after any token-head :class:`~torchrl.modules.vla.VLAWrapperBase` built with
    ``return_logits=True`` (``TensorDictSequential(vla, VLATokenSignals.from_vla(vla))``):
    the black-box predictors (``"token_probs"``, ``"token_entropy"``, ``"chosen_token_probs"``)
    then work for that VLA as for any other. With ``write_action=True`` it also writes the
    executed chunk step of ``("vla_action", "chunk")`` under ``"action"`` (``[..., A]``),
    which is what a TorchRL env steps with.

    Keyword Args:
        top_k (int): probabilities kept per dimension. Defaults to 10.
        chunk_step (int): the chunk position summarised (the executed one). Defaults to 0.
        write_action (bool): also write ``"action"`` from the chunk. Defaults to ``False``.
        fused (bool): compute the three signals in one compiled call
            (:func:`~torchrl_tdqc.modules.fused.fused_token_signals`, numba) on float32 CPU logits,
            a fraction of the eager ops' time at batch 1; the same numbers to about 1e-7, not bit
            for bit (what :class:`~torchrl_tdqc.conformal.EarlyStoppingMonitor`'s ``fused=True``
            pairs with). Defaults to ``False``.

    Reads ``("vla_action", "logits")`` ``[..., H, D, V]`` and ``("vla_action", "tokens")``
    ``[..., H, D]`` (and ``("vla_action", "chunk")`` ``[..., H, A]`` with ``write_action``);
    writes ``"token_probs"`` ``[..., D, K]``, ``"token_entropy"`` ``[..., D]``,
    ``"chosen_token_probs"`` ``[..., D]`` (and ``"action"`` ``[..., A]``). Keys are set with
    :meth:`set_keys` or taken from a VLA by :meth:`from_vla`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> logits = torch.randn(3, 1, 4, 256)
        >>> td = TensorDict({("vla_action", "logits"): logits,
        ...                  ("vla_action", "tokens"): logits.argmax(-1)}, [3])
        >>> out = VLATokenSignals(top_k=10)(td)
        >>> out["token_probs"].shape, out["token_entropy"].shape, out["chosen_token_probs"].shape
        (torch.Size([3, 4, 10]), torch.Size([3, 4]), torch.Size([3, 4]))
        >>> bool((out["chosen_token_probs"] == out["token_probs"][..., 0]).all())  # greedy tokens
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read and written (see the class docstring)."""

        action_logits: NestedKey = ("vla_action", "logits")
        action_tokens: NestedKey = ("vla_action", "tokens")
        action_chunk: NestedKey = ("vla_action", "chunk")
        action: NestedKey = "action"
        token_probs: NestedKey = "token_probs"
        token_entropy: NestedKey = "token_entropy"
        chosen_token_probs: NestedKey = "chosen_token_probs"

    default_keys = _AcceptedKeys

    def __init__(self, *, top_k: int = 10, chunk_step: int = 0, write_action: bool = False, fused: bool = False) -> None:
        super().__init__()
        if isinstance(top_k, bool) or not isinstance(top_k, int) or top_k < 1:
            raise ValueError(f"VLATokenSignals: top_k={top_k!r}; expected an int >= 1")
        if isinstance(chunk_step, bool) or not isinstance(chunk_step, int) or chunk_step < 0:
            raise ValueError(f"VLATokenSignals: chunk_step={chunk_step!r}; expected an int >= 0")
        self.top_k = top_k
        self.chunk_step = chunk_step
        self.write_action = bool(write_action)
        self.fused = bool(fused)
        self._tensor_keys = self._AcceptedKeys()
        self._update_keys()

    @classmethod
    def from_vla(cls, vla: VLAWrapperBase, **kwargs) -> "VLATokenSignals":
        """A module reading the logits, tokens and chunk keys that ``vla`` writes."""
        vla = check_token_vla(vla, "VLATokenSignals.from_vla", chunk_size_one=False, need_tokenizer=False)
        if not vla.return_logits:
            raise ValueError(
                "VLATokenSignals.from_vla: the VLA does not write its logits; build it with return_logits=True "
                "or use vla.get_new_version(return_logits=True)"
            )
        keys = vla.tensor_keys
        return cls(**kwargs).set_keys(
            action_logits=keys.action_logits,
            action_tokens=keys.action_tokens,
            action_chunk=keys.action_chunk,
            action=keys.action,
        )

    def _update_keys(self) -> None:
        keys = self._tensor_keys
        self.in_keys = [keys.action_logits, keys.action_tokens] + ([keys.action_chunk] if self.write_action else [])
        self.out_keys = [keys.token_probs, keys.token_entropy, keys.chosen_token_probs] + (
            [keys.action] if self.write_action else []
        )
        # Unravelled once: a monitor's step reads and writes these tuples as they are.
        self._step_keys = {name: key_tuple(getattr(keys, name)) for name in keys.__dataclass_fields__}

    def _fused_signals(self, logits: torch.Tensor, tokens: torch.Tensor) -> tuple[torch.Tensor, ...]:
        fused = _FUSED[0] if _FUSED else _load_fused()
        batch = logits.shape[:-3]
        if len(batch) == 1:  # [N, H, D, V] as it is: no reshape at all
            return fused(logits, tokens, self.top_k, chunk_step=self.chunk_step)
        horizon, dims, vocab = logits.shape[-3:]
        probs, entropy, chosen = fused(
            logits.reshape(-1, horizon, dims, vocab), tokens.reshape(-1, horizon, dims), self.top_k,
            chunk_step=self.chunk_step,
        )
        return probs.reshape(*batch, dims, self.top_k), entropy.reshape(*batch, dims), chosen.reshape(*batch, dims)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys, step_keys = self._tensor_keys, self._step_keys
        # a plain TensorDict's entry read directly: the public get parses the key (about 1.5 us a call)
        logits = read_entry(tensordict, step_keys["action_logits"], type(tensordict) is TensorDict)
        if logits is None:
            raise KeyError(
                f"VLATokenSignals: no logits at {keys.action_logits!r}; build the VLA with return_logits=True"
            )
        if logits.dim() < 3 or logits.shape[-3] <= self.chunk_step:
            raise ValueError(
                f"VLATokenSignals: logits {tuple(logits.shape)} are not [..., H, D, V] with H > chunk_step={self.chunk_step}"
            )
        # the signals are [*batch, D, ...] slices of the tensordict's own entries
        direct = direct_access(tensordict, logits.device)
        tokens = read_entry(tensordict, step_keys["action_tokens"], direct)
        if tokens is None:
            raise KeyError(f"VLATokenSignals: no executed tokens at {keys.action_tokens!r}")
        # token_signals' checks, before the scripted step, on the whole [..., H, D] tokens and
        # [..., H, D, V] logits
        if not self.top_k <= logits.shape[-1]:
            raise ValueError(f"VLATokenSignals: top_k={self.top_k!r}; expected an int in [1, V={logits.shape[-1]}]")
        if tokens.shape != logits.shape[:-1]:
            raise ValueError(
                f"VLATokenSignals: tokens shape {tuple(tokens.shape)} does not match logits {tuple(logits.shape)} "
                f"(expected {tuple(logits.shape[:-1])}: [..., H, D])"
            )
        if self.fused and logits.dtype == torch.float32 and logits.device.type == "cpu":
            probs, entropy, chosen = self._fused_signals(logits, tokens)
        else:
            probs, entropy, chosen = _signals_step()(logits, tokens, self.chunk_step, self.top_k)
        write_entry(tensordict, step_keys["token_probs"], probs, direct)
        write_entry(tensordict, step_keys["token_entropy"], entropy, direct)
        write_entry(tensordict, step_keys["chosen_token_probs"], chosen, direct)
        if self.write_action:
            chunk = tensordict.get(keys.action_chunk, None)
            if chunk is None:
                raise KeyError(
                    f"VLATokenSignals(write_action=True): no action chunk at {keys.action_chunk!r}; build the VLA "
                    "with output_mode='both' and an action_tokenizer"
                )
            tensordict.set(keys.action, chunk[..., self.chunk_step, :])
        return tensordict
