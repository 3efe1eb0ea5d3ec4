"""A ``torch.nn.GRU`` whose training pass skips autograd's per-step graph, with the same numbers."""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["BPTTGRU"]

_tanh_backward = torch.ops.aten.tanh_backward
_sigmoid_backward = torch.ops.aten.sigmoid_backward


class _GRULayer(torch.autograd.Function):
    """One GRU layer over ``[T, B, 3H]`` precomputed input gates, ATen's CPU cell step by step."""

    @staticmethod
    def forward(ctx, input_gates, h0, weight_hh, bias_hh):
        ctx.set_materialize_grads(False)
        hidden, outputs, saved = h0, [], []  # saved: six tensors per step
        for step_gates in input_gates.unbind(0):
            # at::native GRUCell, pre-computed input gates: the same ops in the same order
            ig_r, ig_z, ig_n = step_gates.unsafe_chunk(3, 1)
            hidden_gates = F.linear(hidden, weight_hh, bias_hh)
            hg_r, hg_z, hg_n = hidden_gates.unsafe_chunk(3, 1)
            reset = hg_r.add_(ig_r).sigmoid_()
            update = hg_z.add_(ig_z).sigmoid_()
            new = ig_n.add(hg_n * reset).tanh_()
            delta = hidden - new
            next_hidden = delta.mul(update).add_(new)
            saved += (hidden, reset, update, hg_n, new, delta)
            outputs.append(next_hidden)
            hidden = next_hidden
        # through save_for_backward, so that an in-place change of a saved tensor raises
        ctx.save_for_backward(weight_hh, *saved)
        ctx.h0_requires_grad = h0.requires_grad
        return torch.stack(outputs, 0), torch.stack([hidden], 0)

    @staticmethod
    def backward(ctx, grad_output, grad_last):
        weight_hh, *saved = ctx.saved_tensors
        steps = len(saved) // 6
        grad_input_gates = [None] * steps
        grad_weight = grad_bias = None
        from_sub = from_mm = None  # the next step's two gradients into this step's hidden state
        for t in range(steps - 1, -1, -1):
            hidden, reset, update, hg_n, new, delta = saved[6 * t : 6 * t + 6]
            # autograd's accumulation order at h_t: the output stack, then h_{t+1}'s (h - n), then
            # h_{t+1}'s hidden-gate matmul; for the last step the final-hidden stack
            grad = None
            parts = (
                None if grad_output is None else grad_output[t],
                grad_last[0] if t == steps - 1 and grad_last is not None else None,
                from_sub,
                from_mm,
            )
            for part in parts:
                if part is not None:
                    grad = part if grad is None else grad + part
            if grad is None:
                grad = torch.zeros_like(hidden)
            grad_delta = grad * update
            grad_update = grad * delta
            grad_new = _tanh_backward(grad - grad_delta, new)
            grad_hg_n = grad_new * reset
            grad_reset = _sigmoid_backward(grad_new * hg_n, reset)
            grad_update = _sigmoid_backward(grad_update, update)
            grad_hidden_gates = torch.cat([grad_reset, grad_update, grad_hg_n], 1)
            grad_input_gates[t] = torch.cat([grad_reset, grad_update, grad_new], 1)
            from_sub, from_mm = grad_delta, grad_hidden_gates.mm(weight_hh)
            step_weight = grad_hidden_gates.t().mm(hidden)
            step_bias = grad_hidden_gates.sum([0], keepdim=True)
            grad_weight = step_weight if grad_weight is None else grad_weight + step_weight
            grad_bias = step_bias if grad_bias is None else grad_bias + step_bias
        grad_h0 = from_sub + from_mm if ctx.h0_requires_grad else None
        return torch.stack(grad_input_gates, 0), grad_h0, grad_weight, grad_bias.view(-1)


class BPTTGRU(nn.GRU):
    """``torch.nn.GRU`` with a hand-written backward through time (same outputs and gradients).

    On the CPU, ``torch.nn.GRU`` runs the recurrence as a C++ loop of small ATen ops, and
    autograd records about a dozen nodes per time step; on the success predictors' shapes (16
    episodes of 500 steps, hidden 32) the backward pass through those nodes is two thirds of a
    gradient step's GRU time. This module runs the same forward ops under ``no_grad`` and
    backpropagates through time by hand, calling, in autograd's order, the kernels autograd
    would call (``tanh_backward``, ``sigmoid_backward``, the matmuls of ``addmm``'s backward, the
    per-step accumulation of the weight gradients). Its outputs and gradients are therefore
    ``torch.nn.GRU``'s bit for bit (``tests/test_modules.py`` checks several shapes and dtypes),
    and a forward + backward pass is about 1.4x faster at those shapes.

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
