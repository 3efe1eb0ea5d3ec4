"""Recurrent success predictor: input projection, TorchRL GRU/LSTM module, MLP head."""
from __future__ import annotations

import warnings
from typing import Any, Literal, Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential, dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP, GRUModule, LSTMModule

from torchrl_tdqc.modules.gru import BPTTGRU
from torchrl_tdqc.modules.heads import FlattenLast, ValueHead, input_size, projection

__all__ = ["RecurrentSuccessPredictor"]


class RecurrentSuccessPredictor(TensorDictSequential):
    """P(success | history) from a recurrent network over an episode's per-step signal.

    ``in_key`` -> flatten -> ``(Linear, LayerNorm, ReLU) x projection_layers`` ->
    :class:`~torchrl.modules.GRUModule` / :class:`~torchrl.modules.LSTMModule` ->
    ``Linear, ReLU, Linear`` -> ``"state_value_logits"`` -> ``"state_value"``.

    The same module runs two ways with the same outputs:

    - over ``[B, T]`` whole episodes inside ``torchrl.modules.set_recurrent_mode(True)``
      (training, packed evaluation); the hidden state starts from zero (or from the
      recurrent-state key at the first step, if present) and resets where ``"is_init"`` is
      True. Outside recurrent mode a ``[B, T]`` batch is treated as ``B * T`` single steps,
      and a call on one that looks like whole episodes (its last dim named ``"time"``, or no
      recurrent state in it) warns (``UserWarning``): its numbers differ from the episode pass;
    - step by step in ``env.rollout`` or a collector, with the recurrent state carried in
      ``("next", recurrent_state_key)``: add :meth:`make_tensordict_primer` and an
      ``InitTracker`` to the environment.

    The module writes intermediate entries (``"tdqc_embedding"``, ``"tdqc_rnn_output"``)
    into its input; call it on a ``select(...)`` copy when that matters. :meth:`step` is the
    same computation for one step on plain tensors, without the TensorDict plumbing (the
    online monitor's lean path).

    Args:
        in_key (NestedKey): the per-step input, e.g. ``"token_probs"`` ``[..., D, K]`` or
            ``"features"`` ``[..., F]``.
        input_shape (int or sequence of int): the per-step shape of ``in_key``
            (``(D, K)`` or ``(F,)``).

    Keyword Args:
        hidden_size (int): recurrent hidden size. Defaults to 64 (the paper uses 256; 64 is
            about 7x cheaper on CPU).
        rnn (str): ``"gru"`` (default, the black-box RNN) or ``"lstm"`` (SAFE-LSTM).
        num_layers (int): recurrent layers. Defaults to 1.
        projection_size (int, optional): width of the input projection. Defaults to
            ``hidden_size``.
        projection_layers (int): number of ``(Linear, LayerNorm, ReLU)`` blocks; 0 feeds the
            input straight to the RNN (SAFE-LSTM). Defaults to 2.
        head_hidden (int, optional): hidden width of the MLP head; 0 makes it linear.
            Defaults to ``hidden_size``.
        num_bins (int, optional): ``m`` value bins on ``linspace(0, 1, m)`` (categorical TD);
            ``None`` (default) for a sigmoid head.
        recurrent_state_key (str): prefix of the recurrent-state keys (``"<prefix>"`` for
            a GRU, ``"<prefix>_h"``/``"<prefix>_c"`` for an LSTM). Defaults to ``"recurrent_state"``.
        out_key (NestedKey): where P(success) ``[..., 1]`` goes. Defaults to ``"state_value"``.

    Writes:
        ``"state_value_logits"`` ``[..., 1]`` or ``[..., m]``, ``"state_value"`` ``[..., 1]``,
        ``("next", recurrent_state_key...)`` ``[..., num_layers, hidden_size]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.modules import set_recurrent_mode
        >>> net = RecurrentSuccessPredictor("features", (5,), hidden_size=8)
        >>> is_init = torch.zeros(2, 7, 1, dtype=torch.bool); is_init[:, 0] = True
        >>> td = TensorDict({"features": torch.randn(2, 7, 5), "is_init": is_init}, [2, 7])
        >>> with set_recurrent_mode(True):
        ...     out = net(td)
        >>> out["state_value"].shape
        torch.Size([2, 7, 1])
    """

    def __init__(
        self,
        in_key: NestedKey,
        input_shape: int | Sequence[int],
        *,
        hidden_size: int = 64,
        rnn: Literal["gru", "lstm"] = "gru",
        num_layers: int = 1,
        projection_size: int | None = None,
        projection_layers: int = 2,
        head_hidden: int | None = None,
        num_bins: int | None = None,
        recurrent_state_key: str = "recurrent_state",
        out_key: NestedKey = "state_value",
    ) -> None:
        if rnn not in ("gru", "lstm"):
            raise ValueError(f"RecurrentSuccessPredictor: rnn={rnn!r}; expected 'gru' or 'lstm'")
        if not isinstance(hidden_size, int) or hidden_size <= 0:
            raise ValueError(f"RecurrentSuccessPredictor: hidden_size={hidden_size!r}; expected a positive int")
        if num_bins is not None and (not isinstance(num_bins, int) or num_bins < 2):
            raise ValueError(f"RecurrentSuccessPredictor: num_bins={num_bins!r}; expected None or an int >= 2")
        flat, embed, rnn_module, state_keys = recurrent_trunk(
            input_shape, hidden_size=hidden_size, projection_size=projection_size,
            projection_layers=projection_layers, rnn=rnn, num_layers=num_layers,
            recurrent_state_key=recurrent_state_key, prefix="tdqc",
        )
        head_hidden = hidden_size if head_hidden is None else head_hidden
        out_dim = 1 if num_bins is None else num_bins
        if head_hidden:
            head = MLP(in_features=hidden_size, out_features=out_dim, num_cells=[head_hidden], activation_class=nn.ReLU)
        else:
            head = nn.Linear(hidden_size, out_dim)
        super().__init__(
            TensorDictModule(embed, in_keys=[in_key], out_keys=["tdqc_embedding"]),
            rnn_module,
            TensorDictModule(head, in_keys=["tdqc_rnn_output"], out_keys=["state_value_logits"]),
            ValueHead(num_bins=num_bins, out_key=out_key),
        )
        self.num_bins = num_bins
        self.input_shape = (flat,) if isinstance(input_shape, int) else tuple(int(d) for d in input_shape)
        self.rnn_type = rnn
        self.hidden_size = hidden_size
        self.recurrent_state_keys = state_keys

    @dispatch(auto_batch_size=False)
    def forward(
        self, tensordict: TensorDictBase, tensordict_out: TensorDictBase | None = None, **kwargs: Any
    ) -> TensorDictBase:
        inputs = tensordict.get(self.in_key, None)
        if inputs is not None:
            self._check_input_shape(inputs.shape)
        warn_outside_recurrent_mode(self, tensordict, hint=" (what predict_padded does)")
        return super().forward(tensordict, tensordict_out, **kwargs)

    def _check_input_shape(self, shape: torch.Size) -> None:
        # Otherwise a wrong per-step shape surfaces as a matmul error deep in the projection.
        ndims = len(self.input_shape)
        if len(shape) < ndims or tuple(shape[len(shape) - ndims:]) != self.input_shape:
            raise ValueError(
                f"RecurrentSuccessPredictor({self.in_key!r}, input_shape={self.input_shape}): {self.in_key!r} "
                f"has shape {tuple(shape)}; expected [..., {', '.join(map(str, self.input_shape))}]"
            )

    @property
    def rnn_module(self) -> GRUModule | LSTMModule:
        return self.module[1]

    @property
    def in_key(self):
        """The per-step input key."""
        return self.module[0].in_keys[0]

    def step(
        self, inputs: torch.Tensor, hidden: torch.Tensor | None, is_init: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One step of a GRU predictor on plain tensors (the numbers of the TensorDict path).

        Args:
            inputs: ``[N, *input_shape]`` the per-step input.
            hidden: ``[N, num_layers, hidden_size]`` the carried state, or ``None`` (zeros).
            is_init: ``[N, 1]`` bool; where True the state restarts from zero.

        Returns:
            ``(logits [N, 1 or m], state_value [N, 1], next_hidden [N, num_layers, hidden_size])``.

        Examples:
            >>> import torch
            >>> net = RecurrentSuccessPredictor("features", (5,), hidden_size=8)
            >>> logits, value, h = net.step(torch.randn(3, 5), None, torch.ones(3, 1, dtype=torch.bool))
            >>> value.shape, h.shape
            (torch.Size([3, 1]), torch.Size([3, 1, 8]))
        """
        if self.rnn_type != "gru":
            raise NotImplementedError("RecurrentSuccessPredictor.step: only the GRU predictor has a tensor step")
        embed_layers, gru, cell_weights, head_layers, value_head = self._step_plan
        if inputs.shape[1:] != self.input_shape:
            self._check_input_shape(inputs.shape)
            raise ValueError(
                f"RecurrentSuccessPredictor.step: inputs has shape {tuple(inputs.shape)}; expected "
                f"[N, {', '.join(map(str, self.input_shape))}]"
            )
        # One step is a handful of ops on [N, 64] tensors, each costing about as much in
        # Python dispatch as in arithmetic: the layers run as their ATen calls on the
        # modules' own parameters (read at each call, so training or loading weights
        # later is seen), without nn.Module.__call__ (module hooks do not run here).
        x = _run_layers(embed_layers, inputs)
        if hidden is None or (is_init.item() if is_init.numel() == 1 else False):
            hidden = x.new_zeros(x.shape[0], gru.num_layers, gru.hidden_size)
        elif is_init.numel() > 1:  # one env's step decides in Python: no masking op for one row
            hidden = hidden.masked_fill(is_init.reshape(-1, 1, 1), 0)
        if cell_weights is not None and (gru.dropout == 0 or not gru.training):
            # torch.nn.GRU's own cell, one layer after the other, without its sequence wrapper.
            params = gru._parameters
            states = []
            for layer, (w_ih, w_hh, b_ih, b_hh) in enumerate(cell_weights):
                x = torch.gru_cell(x, hidden.select(1, layer), params[w_ih], params[w_hh], params[b_ih], params[b_hh])
                states.append(x)
            next_hidden = x.unsqueeze(1) if len(states) == 1 else torch.stack(states, 1)
        else:  # as GRUModule does for one step: time dim 1, layers first in the state
            out, next_hidden = gru(x.unsqueeze(1), hidden.transpose(0, 1).contiguous())
            x, next_hidden = out.squeeze(1), next_hidden.transpose(0, 1)
        logits = _run_layers(head_layers, x)
        return logits, value_head.value_of(logits), next_hidden

    @property
    def _step_plan(self) -> tuple:
        # Looked up once: TensorDictModule attribute access is slow next to a GRU step.
        plan = self.__dict__.get("_step_plan_cache")
        if plan is None:
            embed, rnn, head, value_head = self.module
            gru = rnn.gru
            cell_weights = None
            if isinstance(gru, nn.GRU) and gru.bias and not gru.bidirectional:
                cell_weights = tuple(
                    (f"weight_ih_l{k}", f"weight_hh_l{k}", f"bias_ih_l{k}", f"bias_hh_l{k}")
                    for k in range(gru.num_layers)
                )
            plan = (_layer_calls(embed.module), gru, cell_weights, _layer_calls(head.module), value_head)
            self.__dict__["_step_plan_cache"] = plan
        return plan

    @property
    def support(self):
        return self.module[-1].support

    def make_tensordict_primer(self):
        """The environment transform that creates the recurrent-state entries at reset."""
        return self.rnn_module.make_tensordict_primer()


def warn_outside_recurrent_mode(module: nn.Module, tensordict: TensorDictBase, *, hint: str = "") -> None:
    """Warns when ``[B, T]`` episodes reach a recurrent ``module`` outside recurrent mode.

    There the recurrent module runs every entry as a single step from the state it is given
    (or from zeros): numbers, but not the episode pass. ``module`` has ``rnn_module`` and
    ``recurrent_state_keys``; ``hint`` ends the message.
    """
    if tensordict.batch_dims < 2 or module.rnn_module.recurrent_mode:
        return
    if tensordict.names[-1] == "time" or any(tensordict.get(k, None) is None for k in module.recurrent_state_keys):
        warnings.warn(
            f"{type(module).__name__}: a {list(tensordict.batch_size)} call outside recurrent mode runs "
            "every entry as a single step, not whole episodes; wrap it in "
            f"torchrl.modules.set_recurrent_mode(True) for the episode pass{hint}",
            UserWarning,
            stacklevel=3,
        )


def recurrent_trunk(
    input_shape: int | Sequence[int],
    *,
    hidden_size: int,
    projection_size: int | None,
    projection_layers: int,
    rnn: Literal["gru", "lstm"],
    num_layers: int,
    recurrent_state_key: str,
    prefix: str,
) -> tuple[int, nn.Module, TensorDictModuleBase, list[str]]:
    """The input embedding and the recurrent module a recurrent predictor runs first.

    Shared by :class:`RecurrentSuccessPredictor` and the Q-guide
    (:class:`~torchrl_tdqc.modules.q_guide.RecurrentQGuide`), built in this order (so a seed
    gives the same initial weights). The embedding reads ``[..., *input_shape]`` and its
    ``[..., projection_size]`` output goes to ``f"{prefix}_embedding"``; the recurrent module
    writes ``f"{prefix}_rnn_output"`` ``[..., hidden_size]`` and its next state.

    Returns:
        ``(flat input size, embedding, recurrent TensorDict module, recurrent state keys)``.
    """
    flat, ndims = input_size(input_shape)
    projection_size = hidden_size if projection_size is None else projection_size
    embed = nn.Sequential(FlattenLast(ndims), *projection(flat, projection_size, projection_layers))
    rnn_input = projection_size if projection_layers > 0 else flat
    in_keys, out_key = [f"{prefix}_embedding"], f"{prefix}_rnn_output"
    if rnn == "gru":
        state_keys = [recurrent_state_key]
        rnn_module = GRUModule(
            # torch.nn.GRU's numbers, its training pass without autograd's per-step graph
            gru=BPTTGRU(input_size=rnn_input, hidden_size=hidden_size, num_layers=num_layers, batch_first=True),
            in_keys=[*in_keys, *state_keys],
            out_keys=[out_key, *[("next", k) for k in state_keys]],
        )
    else:
        state_keys = [f"{recurrent_state_key}_h", f"{recurrent_state_key}_c"]
        rnn_module = LSTMModule(
            input_size=rnn_input,
            hidden_size=hidden_size,
            num_layers=num_layers,
            in_keys=[*in_keys, *state_keys],
            out_keys=[out_key, *[("next", k) for k in state_keys]],
        )
    return flat, embed, rnn_module, state_keys


def _leaves(module: nn.Module) -> tuple[nn.Module, ...]:
    """The layers of nested ``nn.Sequential`` containers (torchrl's ``MLP`` is one), in call order.

    The plain-tensor step calls these through ``.forward``: a container's own forward would
    call its children through ``nn.Module.__call__`` again, with its hook dispatch per layer.
    A torchrl ``MLP`` is a plain chain of its layers unless it reshapes its output.
    """
    chain = type(module).forward is nn.Sequential.forward or (isinstance(module, MLP) and not module._reshape_out)
    if isinstance(module, nn.Sequential) and chain:
        return tuple(leaf for child in module for leaf in _leaves(child))
    return (module,)


def _layer_calls(module: nn.Module) -> tuple[tuple[str, nn.Module], ...]:
    """``(kind, layer)`` for each of :func:`_leaves`, ``kind`` naming the ATen call :func:`_run_layers`
    makes for it (``"forward"``: the layer's own ``forward``, for any layer not listed)."""
    calls = []
    for layer in _leaves(module):
        kind = "forward"
        # exact types with their own weight and bias entries: a parametrized or weight-normed
        # layer (another class, or a weight computed by a hook) keeps its forward
        own = "weight" in layer._parameters and "bias" in layer._parameters
        if type(layer) is nn.Linear and own:
            kind = "linear"
        elif type(layer) is nn.LayerNorm and own:
            kind = "layer_norm"
        elif type(layer) is nn.ReLU:
            kind = "relu"
        elif type(layer) is FlattenLast:
            kind = "flatten" if layer.ndims > 1 else "identity"
        elif type(layer) is nn.Identity:
            kind = "identity"
        calls.append((kind, layer))
    return tuple(calls)


def _run_layers(calls: tuple[tuple[str, nn.Module], ...], x: torch.Tensor) -> torch.Tensor:
    """``x`` through the layers of :func:`_layer_calls`: the numbers of their ``forward``."""
    for kind, layer in calls:
        if kind == "linear":
            params = layer._parameters
            x = torch._C._nn.linear(x, params["weight"], params["bias"])
        elif kind == "layer_norm":
            params = layer._parameters
            x = torch.layer_norm(x, layer.normalized_shape, params["weight"], params["bias"], layer.eps)
        elif kind == "relu":
            x = torch.relu(x)
        elif kind == "flatten":
            x = x.flatten(-layer.ndims)
        elif kind == "forward":
            x = layer.forward(x)
    return x
