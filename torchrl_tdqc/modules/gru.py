"""A ``torch.nn.GRU`` whose training pass skips autograd's per-step graph, with the same numbers."""
from __future__ import annotations

import warnings
from typing import Callable, List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["BPTTGRU"]


def _forward_steps(
    input_gates: torch.Tensor, h0: torch.Tensor, weight_hh: torch.Tensor, bias_hh: torch.Tensor
) -> Tuple[torch.Tensor, List[torch.Tensor]]:
    """The recurrence over ``[T, B, 3H]`` input gates: outputs ``[T, B, H]`` and six saved tensors a step."""
    hidden = h0
    outputs: List[torch.Tensor] = []
    saved: List[torch.Tensor] = []
    # every step's three input-gate chunks as views, cut once rather than once a step
    ig = input_gates.unsafe_chunk(3, 2)
    ig_r, ig_z, ig_n = ig[0].unbind(0), ig[1].unbind(0), ig[2].unbind(0)
    for t in range(len(ig_r)):
        # at::native GRUCell, pre-computed input gates: the same ops in the same order
        hidden_gates = F.linear(hidden, weight_hh, bias_hh)
        hg = hidden_gates.unsafe_chunk(3, 1)
        reset = hg[0].add_(ig_r[t]).sigmoid_()
        update = hg[1].add_(ig_z[t]).sigmoid_()
        hg_n = hg[2]
        new = ig_n[t].add(hg_n * reset).tanh_()
        delta = hidden - new
        next_hidden = delta.mul(update).add_(new)
        saved += [hidden, reset, update, hg_n, new, delta]
        outputs.append(next_hidden)
        hidden = next_hidden
    return torch.stack(outputs, 0), saved


def _backward_steps(
    saved: List[torch.Tensor],
    weight_hh: torch.Tensor,
    grad_output: Optional[torch.Tensor],
    grad_last: Optional[torch.Tensor],
) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Backpropagation through the saved steps: gradients of the input gates ``[T, B, 3H]``, of
    the initial state, of ``weight_hh`` and of ``bias_hh`` (``[1, 3H]``)."""
    steps = len(saved) // 6
    grad_resets: List[torch.Tensor] = []  # the input gates' gradients, stacked at the end
    grad_updates: List[torch.Tensor] = []
    grad_news: List[torch.Tensor] = []
    grad_weight = torch.empty(0)
    grad_bias = torch.empty(0)
    from_sub = torch.empty(0)  # the next step's two gradients into this step's hidden state
    from_mm = torch.empty(0)
    grad_outputs = grad_output.unbind(0) if grad_output is not None else []
    for k in range(steps):
        t = steps - 1 - k
        hidden = saved[6 * t]
        reset = saved[6 * t + 1]
        update = saved[6 * t + 2]
        hg_n = saved[6 * t + 3]
        new = saved[6 * t + 4]
        delta = saved[6 * t + 5]
        # autograd's accumulation order at h_t: the output stack, then h_{t+1}'s (h - n), then
        # h_{t+1}'s hidden-gate matmul; for the last step the final-hidden stack
        grad = torch.empty(0)
        have = False
        if len(grad_outputs) > 0:
            grad = grad_outputs[t]
            have = True
        if k == 0 and grad_last is not None:
            grad = grad + grad_last[0] if have else grad_last[0]
            have = True
        if k > 0:
            grad = grad + from_sub if have else from_sub
            grad = grad + from_mm
            have = True
        if not have:
            grad = torch.zeros_like(hidden)
        grad_delta = grad * update
        grad_update = grad * delta
        grad_new = torch.ops.aten.tanh_backward(grad - grad_delta, new)
        grad_hg_n = grad_new * reset
        grad_reset = torch.ops.aten.sigmoid_backward(grad_new * hg_n, reset)
        grad_update = torch.ops.aten.sigmoid_backward(grad_update, update)
        grad_hidden_gates = torch.cat([grad_reset, grad_update, grad_hg_n], 1)
        grad_resets.append(grad_reset)
        grad_updates.append(grad_update)
        grad_news.append(grad_new)
        from_sub = grad_delta
        from_mm = grad_hidden_gates.mm(weight_hh)
        step_weight = grad_hidden_gates.t().mm(hidden)
        step_bias = grad_hidden_gates.sum([0], keepdim=True)
        grad_weight = step_weight if k == 0 else grad_weight + step_weight
        grad_bias = step_bias if k == 0 else grad_bias + step_bias
    grad_resets.reverse()
    grad_updates.reverse()
    grad_news.reverse()
    grad_input_gates = torch.cat(
        [torch.stack(grad_resets, 0), torch.stack(grad_updates, 0), torch.stack(grad_news, 0)], 2
    )
    return grad_input_gates, from_sub + from_mm, grad_weight, grad_bias


def _compiled(fn: Callable) -> Callable:
    """``fn`` under TorchScript, whose interpreter calls the same ATen kernels with about half the
    per-operation overhead of Python's (the loops run one small op at a time); ``fn`` itself
    where TorchScript is unavailable. Both give the same numbers."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # torch.jit is deprecated, not gone
            scripted = torch.jit.script(fn)
    except Exception:  # noqa: BLE001 - a torch without TorchScript: the Python loop, same numbers
        return fn

    def run(*args):
        # the plain interpreter (as fast here): no optimisation pass, so no fuser (one a user
        # switched on included) can merge the kernels and round differently
        with torch.jit.optimized_execution(False):
            return scripted(*args)

    run.scripted = scripted
    return run


_PYTHON_LOOPS: dict[str, Callable] = {"forward": _forward_steps, "backward": _backward_steps}
_LOOPS: dict[str, Callable] = {}  # the loops as they run: compiled versions of _PYTHON_LOOPS


def _loop(name: str) -> Callable:
    # compiled at first use, not at import: importing the library stays fast
    if name not in _LOOPS:
        _LOOPS[name] = _compiled(_PYTHON_LOOPS[name])
    return _LOOPS[name]


class _GRULayer(torch.autograd.Function):
    """One GRU layer over ``[T, B, 3H]`` precomputed input gates, ATen's CPU cell step by step."""

    @staticmethod
    def forward(ctx, input_gates, h0, weight_hh, bias_hh):
        ctx.set_materialize_grads(False)
        outputs, saved = _loop("forward")(input_gates, h0, weight_hh, bias_hh)
        # through save_for_backward, so that an in-place change of a saved tensor raises
        ctx.save_for_backward(weight_hh, *saved)
        ctx.h0_requires_grad = h0.requires_grad
        return outputs, outputs[-1:].clone()

    @staticmethod
    def backward(ctx, grad_output, grad_last):
        weight_hh, *saved = ctx.saved_tensors
        grad_input_gates, grad_h0, grad_weight, grad_bias = _loop("backward")(saved, weight_hh, grad_output, grad_last)
        return grad_input_gates, grad_h0 if ctx.h0_requires_grad else None, grad_weight, grad_bias.view(-1)


class BPTTGRU(nn.GRU):
    """``torch.nn.GRU`` with a hand-written backward through time (same outputs and gradients).

    On the CPU, ``torch.nn.GRU`` runs the recurrence as a C++ loop of small ATen ops, and
    autograd records about a dozen nodes per time step; on the success predictors' shapes (16
    episodes of 500 steps, hidden 32) the backward pass through those nodes is two thirds of a
    gradient step's GRU time. This module runs the same forward ops under ``no_grad`` and
    backpropagates through time by hand, calling, in autograd's order, the kernels autograd
    would call (``tanh_backward``, ``sigmoid_backward``, the matmuls of ``addmm``'s backward, the
    per-step accumulation of the weight gradients). Its outputs and gradients are therefore
    ``torch.nn.GRU``'s bit for bit (``tests/test_modules.py`` checks several shapes and dtypes).
    Both time loops run under TorchScript, whose interpreter dispatches the same kernels with
    less overhead per call than Python's (the loops are thousands of calls on ``[B, H]``
    tensors); where TorchScript is unavailable they run in Python, with the same numbers.
    ``benchmarks/bench_training.py`` measures TD(0) gradient steps against ``torch.nn.GRU``
    and against the Python loops.

    A drop-in replacement: same constructor, parameters, ``state_dict`` and forward signature.
    The hand-written pass runs for a single-layer, unidirectional GRU with biases, on CPU
    float tensors, when a gradient is needed; every other call is ``torch.nn.GRU``'s own.
    :class:`~torchrl_tdqc.modules.RecurrentSuccessPredictor` builds its ``GRUModule`` on it.

    Examples:
        >>> import torch
        >>> _ = torch.manual_seed(0)
        >>> gru = BPTTGRU(3, 4, batch_first=True)
        >>> _ = torch.manual_seed(0)
        >>> ref = torch.nn.GRU(3, 4, batch_first=True)
        >>> x = torch.randn(2, 5, 3)
        >>> torch.equal(gru(x)[0], ref(x)[0])
        True
    """

    def _uses_bptt(self, input) -> bool:
        return (
            torch.is_grad_enabled()
            and isinstance(input, torch.Tensor)
            and input.dim() == 3
            and input.device.type == "cpu"
            and input.dtype in (torch.float32, torch.float64)
            and self.num_layers == 1
            and not self.bidirectional
            and self.bias
            and self.proj_size == 0
            and (input.requires_grad or any(p.requires_grad for p in self.parameters()))
        )

    def forward(self, input, hx=None):
        if not self._uses_bptt(input):
            return super().forward(input, hx)
        time_major = input.transpose(0, 1) if self.batch_first else input
        if hx is None:
            hx = time_major.new_zeros(1, time_major.shape[1], self.hidden_size)
        # nn.GRU's CPU path: the input gates of every step in one linear, then the recurrence
        input_gates = F.linear(time_major, self.weight_ih_l0, self.bias_ih_l0)
        output, last = _GRULayer.apply(input_gates, hx[0], self.weight_hh_l0, self.bias_hh_l0)
        return (output.transpose(0, 1) if self.batch_first else output), last
