"""The plan's uniform cubic B-spline: the stencils from control points to knot signals (position,
velocity, acceleration, jerk), the fixed points set by the initial state, the warm-start points of a
raw plan, and the banded operators that apply them to a batch (`problem.py`'s docstring derives them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numba import njit


@dataclass(frozen=True)
class Stencils:
    """Weights over the control points (c_{k-2}, c_{k-1}, c_k, c_{k+1}) of knot k."""

    pos: np.ndarray
    vel: np.ndarray
    acc: np.ndarray
    acc_prev: np.ndarray
    jerk: np.ndarray

    @classmethod
    def of(cls, dt: float) -> Stencils:
        acc = np.array([0.0, 1.0, -2.0, 1.0]) / dt**2
        acc_prev = np.array([1.0, -2.0, 1.0, 0.0]) / dt**2
        return cls(
            pos=np.array([0.0, 1.0, 4.0, 1.0]) / 6.0,
            vel=np.array([0.0, -1.0, 0.0, 1.0]) / (2.0 * dt),
            acc=acc,
            acc_prev=acc_prev,
            jerk=(acc - acc_prev) / dt,
        )


def knot_matrix(stencil: np.ndarray, knots: np.ndarray, n_points: int) -> np.ndarray:
    """Rows `stencil` at each knot over all control points (array index j + 1 holds c_j).

    stencil [4] over c_{k-2..k+1}; knots [K] -> [K, n_points]. A knot-0 stencil may not use c_{-2}.
    """
    out = np.zeros((len(knots), n_points))
    for row, k in enumerate(knots):
        for j, w in enumerate(stencil):
            if w != 0.0:
                out[row, k - 1 + j] = w
    return out


def initial_points(x0: np.ndarray, dt: float) -> np.ndarray:
    """(p_0, v_0, a_0) [B, 6] -> the fixed control points c_{-1}, c_0, c_1 [B, 3, 2]."""
    x0 = np.ascontiguousarray(x0, dtype=np.float64)
    out = np.empty((len(x0), 3, 2))
    for p in range(len(x0)):
        _fixed_points(x0[p], dt, out[p])
    return out


@njit(cache=True)
def _fixed_points(x0, dt, out) -> None:  # noqa: ANN001
    """out [3, 2] <- c_{-1}, c_0, c_1 of one plan's (p_0, v_0, a_0) x0 [6]."""
    for d in range(2):
        p0, v0, a0 = x0[d], x0[2 + d], x0[4 + d]
        c0 = p0 - a0 * (dt * dt / 6.0)
        out[1, d] = c0
        out[2, d] = c0 + dt * v0 + a0 * (dt * dt / 2.0)
        out[0, d] = c0 - dt * v0 + a0 * (dt * dt / 2.0)


@njit(cache=True)
def _base_points(raw_xy, x0, dt, out) -> None:  # noqa: ANN001
    """out [B, T+3, 2] <- `RefineProblem.base_points` of raw_xy [B, T, 2] and x0 [B, 6]."""
    B, T, _ = raw_xy.shape
    for p in range(B):
        _fixed_points(x0[p], dt, out[p, 0:3])
        for k in range(1, T):
            out[p, k + 2, 0], out[p, k + 2, 1] = raw_xy[p, k, 0], raw_xy[p, k, 1]
        for d in range(2):
            out[p, T + 2, d] = 2.0 * raw_xy[p, T - 1, d] - raw_xy[p, T - 2, d]


@dataclass(frozen=True)
class SparseRows:
    """A fixed sparse matrix [M, N] in compressed rows, applied to batches of 2D points [B, N, 2]."""

    indptr: np.ndarray
    indices: np.ndarray
    data: np.ndarray

    @classmethod
    def of(cls, dense: np.ndarray) -> SparseRows:
        m = sp.csr_matrix(dense)
        m.sort_indices()
        return cls(m.indptr.astype(np.int64), m.indices.astype(np.int64), m.data.astype(np.float64))

    def apply(self, X: np.ndarray) -> np.ndarray:
        """[B, N, 2] -> [B, M, 2]."""
        out = np.empty((X.shape[0], len(self.indptr) - 1, 2))
        _sparse_rows(self.indptr, self.indices, self.data, np.ascontiguousarray(X, dtype=np.float64), out)
        return out


@njit(cache=True)
def _sparse_rows(indptr, indices, data, X, out) -> None:  # noqa: ANN001
    """out[p, i] = sum_e data[e] X[p, indices[e]] over row i's entries (`SparseRows.apply`)."""
    for p in range(X.shape[0]):
        for i in range(indptr.shape[0] - 1):
            ax, ay = 0.0, 0.0
            for e in range(indptr[i], indptr[i + 1]):
                j, w = indices[e], data[e]
                ax += w * X[p, j, 0]
                ay += w * X[p, j, 1]
            out[p, i, 0], out[p, i, 1] = ax, ay
