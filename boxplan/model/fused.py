"""One compiled pass for the tail of a local GNN layer at inference: add, LayerNorm, ReLU, pool.

In eager torch, the tail of each GNN layer on [B, E, L, W] (a bias term, LayerNorm, ReLU, the pooling
matmul) is four passes over a tensor of a few MB, and at batch 1 those passes, not the matmuls, were
most of the network's time (LayerNorm alone about 0.4 ms a layer on 2 cores). This kernel does the
same arithmetic row by row while each point's W values sit in L1 cache, elements split over as many
threads as torch is set to use (on one, a serial copy that never starts numba's threading layer). It also skips invalid points (their nodes are set to 0): they never
reach a valid output, since pooling masks them and every later layer is per point until the next
pooling.

It runs only where no gradient is recorded (numba has no autograd); training uses the torch path,
and the tests hold the two to float32 rounding.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import numba
import numpy as np
import torch
from numba import njit, prange
from torch import Tensor

READOUT_CODES = {"sum": 0, "max": 1, "mean": 2}


def fused_available(z: Tensor) -> bool:
    """True when the compiled tail can stand in for the torch one: float32 on the CPU, no gradient."""
    return not torch.is_grad_enabled() and z.dtype == torch.float32 and z.device.type == "cpu"


def norm_relu_pool(
    z: Tensor,
    mask: Tensor,
    norm: torch.nn.LayerNorm,
    readout: str,
    element_term: Tensor | None = None,
    point_term: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """h = ReLU(LayerNorm(z + element_term + point_term)) at valid points (0 elsewhere), and its pool.

    z [B, E, L, W] float32 (overwritten with h), mask [B, E, L], element_term [B, E, W] or None,
    point_term [L, W] or None -> h [B, E, L, W], aggregate [B, E, W] (sum, max or mean over each
    element's valid points; 0 for an element without any).
    """
    b, e, length, width = z.shape
    z = z.contiguous()
    rows = z.view(b * e, length, width).numpy()
    valid = mask.reshape(b * e, length).contiguous().numpy()
    elem = _rows_or_zeros(element_term, (b * e, width))
    point = _rows_or_zeros(point_term, (length, width))
    agg = np.empty((b * e, width), dtype=np.float32)
    gamma, beta = norm.weight.detach().numpy(), norm.bias.detach().numpy()
    args = (rows, valid, elem, point, gamma, beta, np.float32(norm.eps), READOUT_CODES[readout], agg)
    threads = torch.get_num_threads()  # torch's knob, for this call only
    if threads == 1:
        _norm_relu_pool_serial(*args)
    else:
        with numba_threads(threads):
            _norm_relu_pool(*args)
    return z, torch.from_numpy(agg).view(b, e, width)


@contextlib.contextmanager
def numba_threads(count: int) -> Iterator[None]:
    """numba's thread count set to `count` (at most its pool) inside the block, and put back after it, so
    the caller's own numba setting is left as it was."""
    before = numba.get_num_threads()
    numba.set_num_threads(max(1, min(int(count), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(before)


def _rows_or_zeros(term: Tensor | None, shape: tuple[int, int]) -> np.ndarray:
    if term is None:
        return np.zeros(shape, dtype=np.float32)
    return np.ascontiguousarray(term.reshape(shape).numpy())


@njit(cache=True, fastmath=True)
def _norm_relu_pool_row(x, valid, e, point, gamma, beta, eps, readout, out):
    """One element in place: x [L, W] (its points), valid [L], e [W] added to every point, point [L, W];
    out [W] its pool. fastmath lets the row sums vectorise (in another order, within float32 rounding:
    the tests compare with the torch path)."""
    length, width = x.shape
    inv_width = np.float32(1.0 / width)
    zero = np.float32(0.0)
    out[:] = zero
    count = 0
    for i in range(length):
        row = x[i]
        if not valid[i]:
            row[:] = zero
            continue
        count += 1
        p = point[i]
        total = zero
        for w in range(width):
            v = row[w] + e[w] + p[w]
            row[w] = v
            total += v
        mean = total * inv_width
        spread = zero
        for w in range(width):
            d = row[w] - mean
            spread += d * d
        rstd = np.float32(1.0) / np.sqrt(spread * inv_width + eps)
        for w in range(width):
            row[w] = max((row[w] - mean) * rstd * gamma[w] + beta[w], zero)
        if readout == 1:
            for w in range(width):
                out[w] = max(out[w], row[w])
        else:
            for w in range(width):
                out[w] += row[w]
    if readout == 2 and count > 0:
        for w in range(width):
            out[w] /= count


@njit(cache=True, fastmath=True, parallel=True)
def _norm_relu_pool(z, valid, elem, point, gamma, beta, eps, readout, agg):
    """In place on z [R, L, W]; elem [R, W] and point [L, W] added (zeros where the caller has none);
    agg [R, W] out. Elements split over numba's threads."""
    for r in prange(z.shape[0]):
        _norm_relu_pool_row(z[r], valid[r], elem[r], point, gamma, beta, eps, readout, agg[r])


@njit(cache=True, fastmath=True)
def _norm_relu_pool_serial(z, valid, elem, point, gamma, beta, eps, readout, agg):
    """`_norm_relu_pool` on the calling thread: it never starts numba's threading layer, whose OpenMP
    workers keep spinning after a parallel call and slow the torch work beside them."""
    for r in range(z.shape[0]):
        _norm_relu_pool_row(z[r], valid[r], elem[r], point, gamma, beta, eps, readout, agg[r])
