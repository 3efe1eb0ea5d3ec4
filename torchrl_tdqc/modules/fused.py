"""Compiled one-step kernels for the online monitor: a GRU success predictor and a token head's signals.

At batch 1 a step of :class:`~torchrl_tdqc.modules.RecurrentSuccessPredictor` is a dozen ATen
calls on vectors of 64, each of which costs more in dispatch than in arithmetic: the network's
kernels alone, called from C++ with nothing between them, take about 2.2 times a bare GRU cell.
:class:`FusedGRUStep` runs the whole step (projection layers, GRU cell, head, sigmoid, and the
monitor's ``1 - value`` and band comparison) as one numba-compiled loop over the predictor's
weights, and :func:`fused_token_signals` does the same for :func:`~torchrl_tdqc.modules.vla.token_signals`
at one chunk step. Both compile on first use (a few seconds, then cached on disk by numba).

The arithmetic is the network's, in float32, summed in another order than MKL's kernels: the
numbers agree with the TensorDict path and the whole-episode pass to about 1e-7, not bit for bit.
"""
from __future__ import annotations

from operator import attrgetter
from typing import Any

import numpy as np
import torch
from torch import nn

__all__ = ["FusedGRUStep", "fused_token_signals", "fused_unsupported"]

# opcodes of a step's program: one row (opcode, a, b, c, d) per layer
LINEAR, LAYER_NORM, RELU, GRU = 0, 1, 2, 3

_KERNELS: dict[str, Any] = {}


def _kernels() -> dict[str, Any]:
    """The compiled kernels (numba compiles them at first use and caches them on disk)."""
    if not _KERNELS:
        from torchrl_tdqc.modules import _fused_kernels as kernels

        _KERNELS.update(network_step=kernels.network_step, token_signals=kernels.token_signals)
    return _KERNELS


def fused_unsupported(predictor: nn.Module) -> str | None:
    """Why :class:`FusedGRUStep` cannot run ``predictor`` (``None`` when it can).

    It runs a GRU :class:`~torchrl_tdqc.modules.RecurrentSuccessPredictor` with a sigmoid value
    head whose layers are ``Linear``, ``LayerNorm``, ``ReLU`` and flattening, in float32.
    """
    from torchrl_tdqc.modules.recurrent import RecurrentSuccessPredictor

    if not isinstance(predictor, RecurrentSuccessPredictor):
        return f"the predictor is a {type(predictor).__name__}, not a RecurrentSuccessPredictor"
    if predictor.rnn_type != "gru":
        return f"the predictor's recurrent module is an {predictor.rnn_type.upper()}, not a GRU"
    embed_layers, gru, cell_weights, head_layers, value_head = predictor._step_plan
    if cell_weights is None:
        return "the predictor's GRU is not a plain unidirectional torch.nn.GRU with biases"
    if value_head.num_bins is not None:
        return f"the predictor has a categorical value head ({value_head.num_bins} bins), not a sigmoid one"
    for kind, layer in (*embed_layers, *head_layers):
        if kind == "forward":
            return f"the predictor has a {type(layer).__name__} layer, which the fused step does not run"
    if any(p.dtype != torch.float32 or p.device.type != "cpu" for p in predictor.parameters()):
        return "the predictor's parameters are not float32 on the CPU"
    return None


class FusedGRUStep:
    """One step of a GRU success predictor and the monitor's band check, as one compiled call.

    The predictor's weights are copied once, transposed into one float32 buffer, and copied
    again when any parameter changes in place (each parameter's version counter is read at
    every call, so an optimizer step or ``load_state_dict`` on the predictor is seen at the
    next step). A parameter *replaced* by another tensor (``param.data = ...``) is not seen:
    build the step again.

    Args:
        predictor: a :class:`~torchrl_tdqc.modules.RecurrentSuccessPredictor` that
            :func:`fused_unsupported` accepts (else a ``ValueError`` names what it lacks).

    Calling it with ``inputs`` ``[N, *input_shape]`` float32 (any batch shape, read as its ``N``
    rows), ``hidden`` ``[N, L, H]`` or ``None`` (zeros), ``is_init`` ``[N, 1]`` bool and ``band`` ``[N]`` float32 (tensor or array) returns
    ``(logits [N, 1], state_value [N, 1], next_hidden [N, L, H], failure_score [N, 1],
    stop [N, 1] bool, finite)``, ``finite`` False when a failure score is NaN or infinite.

    Examples:
        >>> import torch
        >>> from torchrl_tdqc.modules import RecurrentSuccessPredictor
        >>> net = RecurrentSuccessPredictor("features", (5,), hidden_size=8).eval()
        >>> step = FusedGRUStep(net)
        >>> x, init = torch.randn(2, 5), torch.ones(2, 1, dtype=torch.bool)
        >>> logits, value, h, failure, stop, finite = step(x, None, init, torch.full((2,), 0.5))
        >>> torch.allclose(value, net.step(x, None, init)[1], atol=1e-6), h.shape, finite
        (True, torch.Size([2, 1, 8]), True)
    """

    def __init__(self, predictor: nn.Module) -> None:
        reason = fused_unsupported(predictor)
        if reason is not None:
            raise ValueError(f"FusedGRUStep: {reason}")
        embed_layers, gru, cell_weights, head_layers, _ = predictor._step_plan
        self._layers = (embed_layers, gru, cell_weights, head_layers)
        self._params = tuple(predictor.parameters())
        self._flat_in = int(np.prod(predictor.input_shape))
        self.num_layers, self.hidden_size = gru.num_layers, gru.hidden_size
        self._no_hidden = np.zeros((1, 1, 1), dtype=np.float32)
        self._signature = None
        self._pack()
        self._kernel = _kernels()["network_step"]

    def _versions(self) -> tuple:
        return tuple(map(_VERSION, self._params))

    def _pack(self) -> None:
        """Lays the weights out as the program reads them (each matrix transposed: contiguous per input)."""
        embed_layers, gru, cell_weights, head_layers = self._layers
        chunks, program, eps, offset = [], [], [], 0

        def put(tensor: torch.Tensor) -> int:
            nonlocal offset
            start = offset
            chunks.append(tensor.detach().reshape(-1).numpy().astype(np.float32, copy=True))
            offset += tensor.numel()
            return start

        width = self._flat_in

        def run(calls) -> None:
            nonlocal width
            for kind, layer in calls:
                if kind == "linear":
                    weight, bias = layer._parameters["weight"], layer._parameters["bias"]
                    out = weight.shape[0]
                    program.append((LINEAR, width, out, put(weight.t().contiguous()), put(bias)))
                    eps.append(0.0)
                    width = out
                elif kind == "layer_norm":
                    program.append((LAYER_NORM, width, 0, put(layer.weight), put(layer.bias)))
                    eps.append(float(layer.eps))
                elif kind == "relu":
                    program.append((RELU, width, 0, 0, 0))
                    eps.append(0.0)

        run(embed_layers)
        params = gru._parameters
        for layer, (w_ih, w_hh, b_ih, b_hh) in enumerate(cell_weights):
            start = put(params[w_ih].t().contiguous())
            put(params[w_hh].t().contiguous())
            put(params[b_ih])
            put(params[b_hh])
            program.append((GRU, width, gru.hidden_size, start, layer))
            eps.append(0.0)
            width = gru.hidden_size
        run(head_layers)
        self._weights = np.concatenate(chunks)
        self._program = np.asarray(program, dtype=np.int64).reshape(-1, 5)
        self._eps = np.asarray(eps, dtype=np.float64)
        widest = max([self._flat_in] + [int(row[2]) for row in program if row[0] == LINEAR] + [gru.hidden_size])
        # rows: the layer input and output, the GRU's input and hidden gates (3 H each), its state
        self._scratch = np.zeros((5, 3 * widest), dtype=np.float32)
        self._signature = self._versions()

    def __call__(
        self, inputs: torch.Tensor, hidden: torch.Tensor | None, is_init: torch.Tensor, band: np.ndarray | torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, bool]:
        # At batch 1 each torch op here costs about a microsecond, as much as a layer of the
        # kernel: the tensors cross as NumPy views, and the outputs are NumPy arrays handed to torch.
        if self._versions() != self._signature:
            self._pack()
        rows = inputs.numel() // self._flat_in  # [*batch, *input_shape]: the rows of any batch shape
        x = _as_numpy(inputs).reshape(rows, self._flat_in)
        if x.dtype != np.float32:
            raise TypeError(f"FusedGRUStep: inputs must be float32, got {inputs.dtype}")
        layers, size = self.num_layers, self.hidden_size
        has_h = hidden is not None
        h = _as_numpy(hidden).reshape(rows, layers, size) if has_h else self._no_hidden
        logits = np.empty((rows, 1), dtype=np.float32)
        value = np.empty((rows, 1), dtype=np.float32)
        failure = np.empty((rows, 1), dtype=np.float32)
        stop = np.empty((rows, 1), dtype=np.bool_)
        next_hidden = np.empty((rows, layers, size), dtype=np.float32)
        band = band if isinstance(band, np.ndarray) else _as_numpy(band)
        finite = self._kernel(
            x, h, has_h, is_init.numpy().reshape(rows), self._weights, self._program, self._eps, self._scratch,
            logits, next_hidden, band.reshape(rows), value, failure, stop,
        )
        tensor = torch.from_numpy
        return tensor(logits), tensor(value), tensor(next_hidden), tensor(failure), tensor(stop), finite


def _as_numpy(tensor: torch.Tensor) -> np.ndarray:
    """A NumPy view of a CPU tensor (detached first only when it needs it)."""
    return (tensor.detach() if tensor.requires_grad else tensor).numpy()


_VERSION = attrgetter("_version")


def fused_token_signals(
    logits: torch.Tensor | np.ndarray, tokens: torch.Tensor | np.ndarray, top_k: int, *, chunk_step: int = 0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`~torchrl_tdqc.modules.vla.token_signals`' three summaries at one chunk step, as one
    compiled call.

    Args:
        logits: ``[N, H, D, V]`` float32 token logits (tensor or NumPy array).
        tokens: ``[N, H, D]`` integer executed tokens.
        top_k: probabilities kept per dimension.

    Keyword Args:
        chunk_step (int): the chunk position summarised. Defaults to 0.

    Returns:
        ``token_probs`` ``[N, D, top_k]`` (descending), ``token_entropy`` ``[N, D]`` and
        ``chosen_token_probs`` ``[N, D]``, float32. The probabilities are ``exp(l - max) / sum``
        with float64 sums (torch's ``exp(log_softmax)`` to about 1e-7).

    Examples:
        >>> import torch
        >>> logits = torch.log(torch.tensor([[[[0.5, 0.3, 0.2]]]]))
        >>> probs, entropy, chosen = fused_token_signals(logits, torch.tensor([[[1]]]), 2)
        >>> [round(p, 4) for p in probs[0, 0].tolist()], round(float(entropy), 4), round(float(chosen), 4)
        ([0.5, 0.3], 1.0297, 0.3)
    """
    if isinstance(logits, torch.Tensor):
        logits = _as_numpy(logits)
    if isinstance(tokens, torch.Tensor):
        tokens = _as_numpy(tokens)
    rows, _, dims, vocab = logits.shape
    if logits.dtype != np.float32:
        raise TypeError(f"fused_token_signals: logits must be float32, got {logits.dtype}")
    probs = np.empty((rows, dims, top_k), dtype=np.float32)
    entropy = np.empty((rows, dims), dtype=np.float32)
    chosen = np.empty((rows, dims), dtype=np.float32)
    work = _WORK.get(vocab)
    if work is None:
        work = _WORK[vocab] = np.empty(vocab, dtype=np.float32)
    (_KERNELS or _kernels())["token_signals"](logits, tokens, chunk_step, probs, entropy, chosen, work)
    return torch.from_numpy(probs), torch.from_numpy(entropy), torch.from_numpy(chosen)


_WORK: dict[int, np.ndarray] = {}
