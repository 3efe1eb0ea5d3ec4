"""Action-conditioned success predictor Q(h_t, a) = P(success | history, take ``a`` now)."""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential, dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP, GRUModule, LSTMModule

from torchrl_tdqc._keys import KeyedModuleMixin
from torchrl_tdqc.modules.heads import ValueHead
from torchrl_tdqc.modules.recurrent import recurrent_trunk, warn_outside_recurrent_mode

__all__ = ["RecurrentQGuide"]


class _ActionEncoder(nn.Module):
    """Candidate actions ``[..., *action_shape]`` -> ``[..., out_features]``.

    Token ids get one embedding table per flattened action position (a token id means
    a different bin in each dimension); continuous actions a ``Linear, ReLU`` layer.
    """

    def __init__(self, action_shape: tuple[int, ...], num_tokens: int | None, embed_size: int) -> None:
        super().__init__()
        self.ndims = len(action_shape)
        flat = math.prod(action_shape)
        self.num_tokens = num_tokens
        if num_tokens is None:
            self.layer = nn.Sequential(nn.Linear(flat, embed_size), nn.ReLU())
            self.out_features = embed_size
        else:
            # one table of flat * num_tokens rows: position d's token v is row d * num_tokens + v
            self.embedding = nn.Embedding(flat * num_tokens, embed_size)
            self.register_buffer("offsets", torch.arange(flat) * num_tokens, persistent=False)
            self.out_features = flat * embed_size

    def forward(self, action: torch.Tensor) -> torch.Tensor:
        action = action.flatten(-self.ndims) if self.ndims > 1 else action
        if self.num_tokens is None:
            return self.layer(action)
        return self.embedding(action + self.offsets).flatten(-2)


class _JointHead(nn.Module):
    """The value head on the history's recurrent output and the action's embedding, concatenated."""

    def __init__(self, head: nn.Module) -> None:
        super().__init__()
        self.head = head

    def forward(self, history: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.head(torch.cat([history, action.to(history.dtype)], -1))


class RecurrentQGuide(KeyedModuleMixin, TensorDictSequential):
    """Q(h_t, a) = P(success | history h_t, take ``a`` at step t): an action-conditioned success predictor.

    ``history`` -> flatten -> ``(Linear, LayerNorm, ReLU) x projection_layers`` -> GRU/LSTM
    (as :class:`~torchrl_tdqc.modules.RecurrentSuccessPredictor`) gives the summary of
    ``h_t``; the candidate ``action`` is embedded (token ids: one embedding table per action
    position; continuous: ``Linear, ReLU``) and ``[summary, embedding]`` goes through a
    ``Linear, ReLU, Linear`` head -> ``"state_action_value_logits"`` -> ``"state_action_value"``.

    The recurrent state reads the history only, never the action: the ``M`` candidates of a
    searched step are scored from one summary of ``h_t`` (a batch ``[M]`` of the same
    history with ``M`` actions), and the executed action does not enter the state (the
    next step's history signals show what it did). The history signals must therefore be
    the action-independent ones (``"token_probs"``, ``"token_entropy"``, ``"features"``),
    not ``"chosen_token_probs"``.

    Trained with :class:`~torchrl_tdqc.objectives.TDQCLoss` on rollouts whose steps hold
    the executed action (``loss.set_keys(value="state_action_value",
    value_logits="state_action_value_logits")``): the loss runs the network over each
    episode with the action taken at every step, so the TD(0) target of step ``t`` is
    ``r_t + Q_target(h_{t+1}, a_{t+1})`` -- SARSA, bootstrapping through the action actually
    taken at ``t + 1`` -- and the success label at the terminal step. Its fixed point is
    the value of the rollouts' behaviour policy: train on rollouts with off-greedy actions
    (``envs.diversity.ActionDiversity``) so the candidates a search asks about were seen.

    Runs over ``[B, T]`` episodes in ``torchrl.modules.set_recurrent_mode(True)`` and step
    by step with the state carried in ``("next", recurrent_state_key)`` (add
    :meth:`make_tensordict_primer` and an ``InitTracker`` to the env), as the recurrent
    success predictor does.

    Keyword Args:
        history_shape (int or sequence of int): per-step shape of the history signal,
            e.g. ``(D, K)`` for ``"token_probs"`` or ``(F,)`` for ``"features"``.
        action_shape (int or sequence of int): per-step shape of the action, e.g. ``(1, D)``
            for a VLA's ``("vla_action", "tokens")`` (chunk of 1), ``(D,)`` for
            ``"action_tokens"``, ``(A,)`` for a continuous ``"action"``.
        num_tokens (int, optional): vocabulary size ``V`` of token-id actions (int64 in
            ``[0, V)``); ``None`` (default) for continuous (floating) actions.
        action_embed_size (int): embedding width per action position. Defaults to 16.
        hidden_size, rnn, num_layers, projection_size, projection_layers, head_hidden,
        num_bins, recurrent_state_key: as :class:`~torchrl_tdqc.modules.RecurrentSuccessPredictor`
            (``recurrent_state_key`` defaults to ``"q_recurrent_state"``, so a Q-guide and a
            state-value predictor can ride in the same rollout).

    Keys (:meth:`set_keys`, fields of ``_AcceptedKeys``): ``history`` (default
    ``"token_probs"``), ``action`` (default ``("vla_action", "tokens")``), ``value``
    (default ``"state_action_value"``), ``value_logits`` (default
    ``"state_action_value_logits"``).

    Reads ``history`` ``[*batch, *history_shape]``, ``action`` ``[*batch, *action_shape]``,
    ``"is_init"`` ``[*batch, 1]`` and the recurrent state; writes ``value_logits``
    ``[*batch, 1]`` (or ``[*batch, num_bins]``), ``value`` ``[*batch, 1]`` and
    ``("next", recurrent_state_key)``.

    Raises:
        ValueError: a missing history or action key, or one of the wrong per-step shape (the
            error names the key, the shape found and the one expected), or a token id
            outside ``[0, num_tokens)``.
        TypeError: token ids that are not an integer tensor, or continuous actions that are
            not floating point.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.modules import set_recurrent_mode
        >>> q = RecurrentQGuide(history_shape=(3, 5), action_shape=(3,), num_tokens=16, hidden_size=8)
        >>> q = q.set_keys(action="action_tokens")
        >>> is_init = torch.zeros(2, 7, 1, dtype=torch.bool); is_init[:, 0] = True
        >>> td = TensorDict({"token_probs": torch.rand(2, 7, 3, 5), "is_init": is_init,
        ...                  "action_tokens": torch.randint(16, (2, 7, 3))}, [2, 7])
        >>> with set_recurrent_mode(True):
        ...     out = q(td)
        >>> out["state_action_value"].shape
        torch.Size([2, 7, 1])
    """

    @dataclass
    class _AcceptedKeys:
        """Keys read and written.

        Attributes:
            history (NestedKey): the per-step history signal. Defaults to ``"token_probs"``.
            action (NestedKey): the action taken (or the candidate). Defaults to ``("vla_action", "tokens")``.
            value (NestedKey): Q ``[*batch, 1]``. Defaults to ``"state_action_value"``.
            value_logits (NestedKey): its logits. Defaults to ``"state_action_value_logits"``.
        """

        history: NestedKey = "token_probs"
        action: NestedKey = ("vla_action", "tokens")
        value: NestedKey = "state_action_value"
        value_logits: NestedKey = "state_action_value_logits"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        *,
        history_shape: int | Sequence[int],
        action_shape: int | Sequence[int],
        num_tokens: int | None = None,
        action_embed_size: int = 16,
        hidden_size: int = 64,
        rnn: Literal["gru", "lstm"] = "gru",
        num_layers: int = 1,
        projection_size: int | None = None,
        projection_layers: int = 2,
        head_hidden: int | None = None,
        num_bins: int | None = None,
        recurrent_state_key: str = "q_recurrent_state",
    ) -> None:
        name = type(self).__name__
        if rnn not in ("gru", "lstm"):
            raise ValueError(f"{name}: rnn={rnn!r}; expected 'gru' or 'lstm'")
        for arg, value in (("hidden_size", hidden_size), ("action_embed_size", action_embed_size)):
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"{name}: {arg}={value!r}; expected a positive int")
        if num_bins is not None and (isinstance(num_bins, bool) or not isinstance(num_bins, int) or num_bins < 2):
            raise ValueError(f"{name}: num_bins={num_bins!r}; expected None or an int >= 2")
        if num_tokens is not None and (isinstance(num_tokens, bool) or not isinstance(num_tokens, int) or num_tokens < 1):
            raise ValueError(f"{name}: num_tokens={num_tokens!r}; expected None (continuous actions) or an int >= 1")
        action_shape = (int(action_shape),) if isinstance(action_shape, int) else tuple(int(d) for d in action_shape)
        if not action_shape or min(action_shape) < 1:
            raise ValueError(f"{name}: action_shape={action_shape}; expected positive dimensions")
        flat, embed, rnn_module, state_keys = recurrent_trunk(
            history_shape, hidden_size=hidden_size, projection_size=projection_size,
            projection_layers=projection_layers, rnn=rnn, num_layers=num_layers,
            recurrent_state_key=recurrent_state_key, prefix="tdqc_q",
        )
        head_hidden = hidden_size if head_hidden is None else head_hidden
        encoder = _ActionEncoder(action_shape, num_tokens, action_embed_size)
        out_dim = 1 if num_bins is None else num_bins
        joint = hidden_size + encoder.out_features
        if head_hidden:
            head = MLP(in_features=joint, out_features=out_dim, num_cells=[head_hidden], activation_class=nn.ReLU)
        else:
            head = nn.Linear(joint, out_dim)
        keys = self._AcceptedKeys()
        super().__init__(
            TensorDictModule(embed, in_keys=[keys.history], out_keys=["tdqc_q_embedding"]),
            rnn_module,
            TensorDictModule(encoder, in_keys=[keys.action], out_keys=["tdqc_q_action_embedding"]),
            TensorDictModule(
                _JointHead(head), in_keys=["tdqc_q_rnn_output", "tdqc_q_action_embedding"], out_keys=[keys.value_logits]
            ),
            ValueHead(num_bins=num_bins, in_key=keys.value_logits, out_key=keys.value),
        )
        self._tensor_keys = keys
        self.num_bins = num_bins
        self.num_tokens = num_tokens
        self.history_shape = (flat,) if isinstance(history_shape, int) else tuple(int(d) for d in history_shape)
        self.action_shape = action_shape
        self.rnn_type = rnn
        self.hidden_size = hidden_size
        self.recurrent_state_keys = state_keys

    def _update_keys(self) -> None:
        keys = self._tensor_keys
        embed, _, encoder, head, value_head = self.module
        embed.in_keys = [keys.history]
        encoder.in_keys = [keys.action]
        head.out_keys = [keys.value_logits]
        value_head.in_keys = [keys.value_logits]
        value_head.out_keys = [keys.value]
        # the sequence's own key lists, as TensorDictSequential computes them at construction
        self.in_keys, self.out_keys = self._compute_in_and_out_keys(list(self.module))
        self._complete_out_keys = list(self.out_keys)

    @property
    def rnn_module(self) -> GRUModule | LSTMModule:
        return self.module[1]

    @property
    def support(self):
        return self.module[-1].support

    def make_tensordict_primer(self):
        """The environment transform that creates the recurrent-state entries at reset."""
        return self.rnn_module.make_tensordict_primer()

    @dispatch(auto_batch_size=False)
    def forward(
        self, tensordict: TensorDictBase, tensordict_out: TensorDictBase | None = None, **kwargs: Any
    ) -> TensorDictBase:
        self.check_inputs(tensordict)
        warn_outside_recurrent_mode(self, tensordict)
        return super().forward(tensordict, tensordict_out, **kwargs)

    def check_inputs(self, tensordict: TensorDictBase) -> None:
        """Refuses a missing, misshaped or mistyped history or action entry, naming the key and shape.

        Otherwise a wrong action surfaces as an embedding index error or a matmul error deep
        in the network, or -- for a float action given to a token guide -- not at all.
        """
        name = type(self).__name__
        batch = tuple(tensordict.batch_size)
        for field, shape in (("history", self.history_shape), ("action", self.action_shape)):
            key = getattr(self._tensor_keys, field)
            value = tensordict.get(key, None)
            expected = f"[*batch, {', '.join(map(str, shape))}] = {list(batch + shape)}"
            if value is None:
                raise ValueError(
                    f"{name}: {field} key {key!r} not found in the tensordict (keys: "
                    f"{sorted(map(str, tensordict.keys(True, True)))}); expected a {expected} entry (see set_keys)"
                )
            if tuple(value.shape) != batch + shape:
                raise ValueError(f"{name}: {field} key {key!r} has shape {tuple(value.shape)}; expected {expected}")
        action_key = self._tensor_keys.action
        action = tensordict.get(action_key)
        if self.num_tokens is not None:
            if action.is_floating_point() or action.is_complex() or action.dtype == torch.bool:
                raise TypeError(
                    f"{name}: action key {action_key!r} has dtype {action.dtype} (shape {tuple(action.shape)}); "
                    f"expected integer token ids in [0, {self.num_tokens}) (num_tokens={self.num_tokens})"
                )
            if action.numel() and (int(action.min()) < 0 or int(action.max()) >= self.num_tokens):
                raise ValueError(
                    f"{name}: action key {action_key!r} (shape {tuple(action.shape)}) holds token ids in "
                    f"[{int(action.min())}, {int(action.max())}]; expected [0, {self.num_tokens})"
                )
        elif not action.is_floating_point():
            raise TypeError(
                f"{name}: action key {action_key!r} has dtype {action.dtype} (shape {tuple(action.shape)}); this "
                "guide takes continuous (floating) actions: build it with num_tokens=V for token ids"
            )
