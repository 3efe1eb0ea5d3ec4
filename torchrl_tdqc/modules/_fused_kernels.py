"""The numba kernels of :mod:`torchrl_tdqc.modules.fused` (imported on first use: numba's import costs about a second)."""
from __future__ import annotations

import numba
import numpy as np

from torchrl_tdqc.modules.fused import GRU, LAYER_NORM, LINEAR, RELU  # the opcodes of the programs it builds

# The GIL stays held: the callers share their scratch buffers between calls.
_njit = numba.njit(cache=True, boundscheck=False)


@_njit
def affine(weights, w_offset, b_offset, x, size_in, size_out, out):
    """``out = W x + b`` for ``W^T`` ``[size_in, size_out]`` and ``b`` stored at the offsets of ``weights``."""
    # row views (not offset arithmetic on the flat buffer) let LLVM vectorise the loops
    bias = weights[b_offset:b_offset + size_out]
    for o in range(size_out):
        out[o] = bias[o]
    for i in range(size_in):
        xi = x[i]
        w = weights[w_offset + i * size_out:w_offset + (i + 1) * size_out]
        for o in range(size_out):
            out[o] += w[o] * xi


@_njit
def network_step(x, h, has_h, is_init, weights, program, eps, scratch, out_logit, out_h, band, out_value,
                 out_failure, out_stop):
    one = np.float32(1.0)
    finite = True
    rows, num_ops = x.shape[0], program.shape[0]
    for n in range(rows):
        cur, nxt = scratch[0], scratch[1]
        size = x.shape[1]
        for i in range(size):
            cur[i] = x[n, i]
        for k in range(num_ops):
            op, a, b, c, d = program[k, 0], program[k, 1], program[k, 2], program[k, 3], program[k, 4]
            if op == LINEAR:  # a: in, b: out, c: offset of W^T [in, out], d: offset of the bias
                affine(weights, c, d, cur, a, b, nxt)
                cur, nxt = nxt, cur
                size = b
            elif op == LAYER_NORM:  # a: size, c: offset of the weight, d: of the bias
                mean = np.float32(0.0)
                for i in range(a):
                    mean += cur[i]
                mean /= np.float32(a)
                var = np.float32(0.0)
                for i in range(a):
                    dev = cur[i] - mean
                    var += dev * dev
                var /= np.float32(a)
                rstd = one / np.sqrt(var + np.float32(eps[k]))
                for i in range(a):
                    cur[i] = (cur[i] - mean) * rstd * weights[c + i] + weights[d + i]
            elif op == RELU:
                for i in range(size):
                    if not cur[i] > 0:  # NaN propagates as in torch.relu
                        cur[i] = cur[i] if cur[i] != cur[i] else np.float32(0.0)
            elif op == GRU:  # a: in, b: hidden, c: offset of [W_ih^T, W_hh^T, b_ih, b_hh], d: layer
                gi, gh, hid = scratch[2], scratch[3], scratch[4]
                reset = is_init[n] or not has_h
                for i in range(b):
                    hid[i] = np.float32(0.0) if reset else h[n, d, i]
                three = 3 * b
                w_ih, w_hh = c, c + a * three
                b_ih, b_hh = w_hh + b * three, w_hh + b * three + three
                affine(weights, w_ih, b_ih, cur, a, three, gi)
                affine(weights, w_hh, b_hh, hid, b, three, gh)
                for i in range(b):  # torch.gru_cell: r, z, n gates; h' = n + z * (h - n)
                    r = one / (one + np.exp(-(gi[i] + gh[i])))
                    z = one / (one + np.exp(-(gi[b + i] + gh[b + i])))
                    new = np.tanh(gi[2 * b + i] + r * gh[2 * b + i])
                    nxt[i] = new + z * (hid[i] - new)
                    out_h[n, d, i] = nxt[i]
                cur, nxt = nxt, cur
                size = b
        logit = cur[0]
        out_logit[n, 0] = logit
        value = one / (one + np.exp(-logit))
        out_value[n, 0] = value
        failure = one - value
        out_failure[n, 0] = failure
        out_stop[n, 0] = failure > band[n]
        if not np.isfinite(failure):
            finite = False
    return finite

@_njit
def token_signals(logits, tokens, chunk, out_probs, out_entropy, out_chosen, work):
    # logits [N, H, D, V], tokens [N, H, D]: the summaries of chunk step ``chunk``
    rows, dims, vocab = logits.shape[0], logits.shape[2], logits.shape[3]
    top_k = out_probs.shape[2]
    for n in range(rows):
        for j in range(dims):
            row = logits[n, chunk, j]
            top = row[0]
            for v in range(1, vocab):
                if row[v] > top:
                    top = row[v]
            total = 0.0  # float64 sums: closer to the exact value than any float32 order
            for v in range(vocab):  # one exp per token: p = exp(l - max) / sum, the softmax
                e = np.exp(row[v] - top)
                work[v] = e
                total += e
            log_total = np.log(total)
            inverse = 1.0 / total
            best = out_probs[n, j]
            for k in range(top_k):
                best[k] = -np.float32(1.0)
            entropy = 0.0
            for v in range(vocab):
                p = work[v] * inverse
                entropy -= p * ((row[v] - top) - log_total)
                q = np.float32(p)
                if q > best[top_k - 1]:  # insert into the sorted top-k (descending)
                    k = top_k - 1
                    while k > 0 and best[k - 1] < q:
                        best[k] = best[k - 1]
                        k -= 1
                    best[k] = q
            out_entropy[n, j] = entropy
            out_chosen[n, j] = work[tokens[n, chunk, j]] * inverse
