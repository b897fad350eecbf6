"""A banded primal-dual interior-point solver for the refiner's QP, compiled with numba.

The QP of `problem.RefineProblem`, per plan (x: the 2T control-point offsets; s: one slack per
limit family and knot; every limit row in one-sided form h . x[cols_k] - s <= b):

    min  1/2 x'Px + q'x + sum (w s + rho/2 s^2)
    s.t. G x - E s <= b,  s >= 0

Knot-major layout: knot k has 2F rows over the same eight columns cols[k] (four consecutive
control points, interleaved x, y): rows f < F are family f's upper rows, rows F + f its lower rows
(negated), and the pair shares slack (k, f). P is banded (half-bandwidth 6: the jerk stencil spans
four points), so the Newton system, with the row slacks z, the limit slacks and all multipliers
eliminated, is a banded SPD matrix of half-bandwidth KD = 7:

    M = P + sum_(k, f) [c (d1 g1 g1' + d2 g2 g2') + d1 d2 (g1 - g2)(g1 - g2)'] / (c + d1 + d2)

for the pair's rows g1, g2 (d = lambda / z, row multiplier over row slack; c = rho + mu / s of the
pair's slack). P is each plan's own (the tracking cost's frames follow its raw path), passed as its
lower band. Written that way every term is PSD: the textbook form (sum d g g' - u u' / D)
subtracts numbers of order d (1e12 near the end) and loses the digits that matter. Factor and
solves cost about n KD^2 flops; Mehrotra's predictor-corrector takes 5-15 iterations.

Why our own solver: OSQP (still a back end) needs a hundred or more ADMM iterations on this QP
when many limits are active, and piqp's sparse interior point factors a generic KKT system, each
several times slower than this banded one (`bench/refine.py` measures all three);
`../shared/reference/qp-solvers.md` puts the floating-point floor at tens of microseconds. numba compiles these loops to machine code (cached on
disk after the first use). The factor and the solves are chains of dependent multiply-adds, so their
speed is latency: fixed trip counts (unrolled), the newest unknown last in every sum, and a
right-looking factor, with two-sided rows computed once. Families far from their bounds are screened
out of the solve and put back if the answer breaks them (`solve_one`).

Statuses: SOLVED (1), MAX_ITER (7), NUMERICAL (10: the Newton matrix lost positive definiteness
in rounding, or an iterate went non-finite). The caller restarts failures with another solver.
Stopping rule: rows within tol_p (scaled units), dual residual within tol_d * min(max(1, |q|),
DUAL_SCALE_CAP), mean complementarity within tol_gap.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numba import njit

COLS = 8
"""Columns of a knot's rows: four consecutive control points, interleaved (x, y)."""
KD = 7
"""Half-bandwidth of the Newton matrix in the interleaved (x, y) per control point order."""
SOLVED, MAX_ITER, NUMERICAL = 1, 7, 10
LEFT_OUT, TWO_SIDED, ONE_SIDED = 0, 1, 2
"""A knot's family (a pair of rows with one slack): left out of the solve (far from its bounds), a
two-sided row (its lower row is its upper row negated: one product serves both), or two rows."""
PIVOT_FLOOR = 1e-13
"""Relative size below which a Cholesky pivot counts as lost to rounding."""
NEGLIGIBLE = 1e-10
"""Row weight lambda / z below which a limit pair is left out of the Newton matrix. The rows have unit
compliance (g' P^-1 g = 1), so such a term changes M by about 1e-10 of P: the step stays a Newton
step to rounding, and the residuals are always computed exactly."""
START_SLACK = 1e-2
"""Initial value of every limit slack (compliance-scaled units)."""
DUAL_SCALE_CAP = 3e4
"""The dual residual is measured against max(1, |q|) up to this: q is the cost's gradient at the warm
start (the raw positions), whose jitter sets it; a raw plan that zig-zags metres a step makes it
millions of times the forces at the answer, and a tolerance relative to that stopped centimetres
from the answer."""
FAST = {"nsz", "arcp", "contract", "reassoc"}
"""fastmath without 'nnan' / 'ninf': the solver's finiteness checks must survive."""


def band_of(P: np.ndarray, kd: int = KD) -> np.ndarray:
    """Symmetric P [n, n] -> its lower band [n, kd+1], band[i, d] = P[i, i-d]; raises if P is wider."""
    n = P.shape[0]
    i, j = np.nonzero(P)
    if len(i) and np.max(np.abs(i - j)) > kd:
        raise ValueError(f"P has half-bandwidth {np.max(np.abs(i - j))}, more than {kd}")
    band = np.zeros((n, kd + 1))
    for d in range(kd + 1):
        band[d:, d] = np.diagonal(P, -d)
    return band


@njit(cache=True, fastmath=FAST)
def _band_matvec(band: np.ndarray, x: np.ndarray, out: np.ndarray) -> None:
    """out = P x for the symmetric P whose lower band is `band`."""
    n, kd1 = band.shape
    for i in range(n):
        out[i] = band[i, 0] * x[i]
    for i in range(n):
        for d in range(1, min(kd1, i + 1)):
            out[i] += band[i, d] * x[i - d]
            out[i - d] += band[i, d] * x[i]


@njit(cache=True, fastmath=FAST)
def _cholesky(M: np.ndarray, inv_diag: np.ndarray) -> bool:
    """In place: lower band of SPD M -> its Cholesky factor's band (inv_diag [n] <- 1 / its diagonal).
    False if not positive definite.

    Right-looking: each column, once scaled, updates the entries below and right of it, so the next
    pivot waits on one product only (a left-looking dot product would make it wait on kd).
    A pivot lost to rounding (below PIVOT_FLOOR of its diagonal: near the end the row weights reach
    1e12 and more) is set huge, which drops that direction from the step (as PCx and LIPSOL do).
    """
    n, kd1 = M.shape
    for j in range(n):
        inv_diag[j] = M[j, 0]  # the pivot floors' scale, until overwritten below
    for j in range(n):
        acc = M[j, 0]
        floor = PIVOT_FLOOR * inv_diag[j]
        if not acc > floor:
            if not floor > 0.0:
                return False
            acc = 1e128
        ljj = np.sqrt(acc)
        M[j, 0] = ljj
        inv = 1.0 / ljj
        inv_diag[j] = inv
        if j + KD < n and kd1 == KD + 1:  # a full band: fixed trip counts, unrolled by the compiler
            for i in range(1, KD + 1):
                M[j + i, i] *= inv  # L[j + i, j]
            for i in range(1, KD + 1):
                lij = M[j + i, i]
                for m in range(1, i + 1):
                    M[j + i, i - m] -= lij * M[j + m, m]  # A[j+i, j+m] -= L[j+i, j] L[j+m, j]
            continue
        last = min(n, j + kd1)
        for i in range(j + 1, last):
            M[i, i - j] *= inv
        for i in range(j + 1, last):
            lij = M[i, i - j]
            for m in range(j + 1, i + 1):
                M[i, i - m] -= lij * M[m, m - j]
    return True


@njit(cache=True, fastmath=FAST)
def _cho_solve(L: np.ndarray, inv_diag: np.ndarray, r: np.ndarray) -> None:
    """In place: r <- (L L')^-1 r for the banded factor L (inv_diag: 1 / its diagonal)."""
    n, kd1 = L.shape
    # The newest unknown enters each sum last, so that the next one waits on one product, not kd.
    full = kd1 == KD + 1  # then the band's interior has fixed trip counts (unrolled by the compiler)
    for i in range(n):
        acc = r[i]
        if full and i >= KD:
            for d in range(KD, 0, -1):
                acc -= L[i, d] * r[i - d]
        else:
            for d in range(min(kd1, i + 1) - 1, 0, -1):
                acc -= L[i, d] * r[i - d]
        r[i] = acc * inv_diag[i]
    for i in range(n - 1, -1, -1):
        acc = r[i]
        if full and i + KD < n:
            for d in range(KD, 0, -1):
                acc -= L[i + d, d] * r[i + d]
        else:
            for d in range(min(kd1, n - i) - 1, 0, -1):
                acc -= L[i + d, d] * r[i + d]
        r[i] = acc * inv_diag[i]


@njit(cache=True, fastmath=FAST)
def _rows(H: np.ndarray, cols: np.ndarray, kind: np.ndarray, x: np.ndarray, out: np.ndarray) -> None:
    """out[k, r] = H[k, r] . x[cols[k]] for the rows of `kind` [T, F] not LEFT_OUT (the others keep theirs)."""
    T, R, _ = H.shape
    F = R // 2
    xk = np.empty(COLS)
    for k in range(T):
        for c in range(COLS):
            xk[c] = x[cols[k, c]]
        for f in range(F):
            if kind[k, f] == LEFT_OUT:
                continue
            acc = 0.0
            for c in range(COLS):
                acc += H[k, f, c] * xk[c]
            out[k, f] = acc
            if kind[k, f] == TWO_SIDED:
                out[k, f + F] = -acc
            else:
                acc = 0.0
                for c in range(COLS):
                    acc += H[k, f + F, c] * xk[c]
                out[k, f + F] = acc


@njit(cache=True, fastmath=FAST)
def _rows_t(H: np.ndarray, cols: np.ndarray, kind: np.ndarray, v: np.ndarray, out: np.ndarray) -> None:
    """out += G' v, v [T, 2F], over the rows of `kind` [T, F] not LEFT_OUT."""
    T, R, _ = H.shape
    F = R // 2
    acc = np.empty(COLS)
    for k in range(T):
        acc[:] = 0.0
        for f in range(F):
            if kind[k, f] == LEFT_OUT:
                continue
            if kind[k, f] == TWO_SIDED:
                vr = v[k, f] - v[k, f + F]
                for c in range(COLS):
                    acc[c] += H[k, f, c] * vr
            else:
                v1, v2 = v[k, f], v[k, f + F]
                for c in range(COLS):
                    acc[c] += H[k, f, c] * v1 + H[k, f + F, c] * v2
        for c in range(COLS):
            out[cols[k, c]] += acc[c]


@njit(cache=True)
def _kinds(H: np.ndarray) -> np.ndarray:
    """[T, F] int8: TWO_SIDED where knot k's lower row of family f is its upper row negated, else ONE_SIDED."""
    T, R, C = H.shape
    F = R // 2
    out = np.full((T, F), TWO_SIDED, dtype=np.int8)
    for k in range(T):
        for f in range(F):
            for c in range(C):
                if H[k, f + F, c] != -H[k, f, c]:
                    out[k, f] = ONE_SIDED
                    break
    return out


@njit(cache=True)
def _max_step(v: np.ndarray, dv: np.ndarray, alpha: float) -> float:
    """The largest step <= alpha that keeps v + step * dv >= 0 (any shape)."""
    vf, df = v.ravel(), dv.ravel()
    for i in range(vf.shape[0]):
        if vf[i] + alpha * df[i] < 0.0:  # crosses zero before alpha (a test, not a division, per entry)
            alpha = -vf[i] / df[i]
    return alpha


@njit(cache=True, fastmath=FAST)
def _newton_matrix(band: np.ndarray, H: np.ndarray, cols: np.ndarray, kind: np.ndarray, d: np.ndarray, c: np.ndarray, inv_D: np.ndarray, M: np.ndarray) -> None:
    """M <- lower band of P plus the eliminated rows and slacks (module docstring).

    A pair whose lower row is its upper row negated (g2 = -g1: every family but the lateral lines)
    is one rank-1 term, (c (d1 + d2) + 4 d1 d2) / D g1 g1'.
    """
    T, R, C = H.shape
    F = R // 2
    M[:, :] = band
    block = np.empty((C, C))
    for k in range(T):
        block[:, :] = 0.0
        for f in range(F):
            d1, d2, cf = d[k, f], d[k, f + F], c[k, f]
            if kind[k, f] == LEFT_OUT or d1 + d2 < NEGLIGIBLE:
                continue  # far from its bounds: its term is below rounding next to P's (unit-compliance rows)
            if kind[k, f] == TWO_SIDED:
                w = (cf * (d1 + d2) + 4.0 * d1 * d2) * inv_D[k, f]
                for a in range(C):
                    ga = w * H[k, f, a]
                    for b in range(C):
                        block[a, b] += ga * H[k, f, b]
            else:
                w1, w2, w12 = cf * d1 * inv_D[k, f], cf * d2 * inv_D[k, f], d1 * d2 * inv_D[k, f]
                for a in range(C):
                    g1a, g2a = H[k, f, a], H[k, f + F, a]
                    ha, g1a, g2a = w12 * (g1a - g2a), w1 * g1a, w2 * g2a
                    for b in range(C):
                        g1b, g2b = H[k, f, b], H[k, f + F, b]
                        block[a, b] += g1a * g1b + g2a * g2b + ha * (g1b - g2b)
        c0 = cols[k, 0]
        if cols[k, C - 1] - c0 == C - 1:  # consecutive columns (every knot past the fixed points)
            for a in range(C):
                for b in range(a + 1):
                    M[c0 + a, a - b] += block[a, b]
            continue
        for a in range(C):
            ra = cols[k, a]
            for b in range(a + 1):
                rb = cols[k, b]
                if rb <= ra:
                    M[ra, ra - rb] += block[a, b]
                else:
                    M[rb, rb - ra] += block[a, b]


@njit(cache=True, fastmath=FAST)
def _direction(L, inv_diag, H, cols, kind, x_res, s_res, p_res, lam, mu, rc, rcs, d, inv_z, inv_s, inv_D, dx, ds, dz, dlam, dmu, e, f, gdx) -> None:  # noqa: ANN001
    """One Newton direction for complementarity right-hand sides rc [T, 2F] (rows) and rcs [T, F].
    Families LEFT_OUT keep their (zero) entries of ds, dz, dlam, dmu and gdx."""
    T, R = lam.shape
    F = R // 2
    # (P + G'dG - sum u u'/D) dx = -r_d - G'e + sum u f / D, u = d1 g1 + d2 g2 per pair,
    # that is -r_d - G'(e - d * (f / D) per row); gdx holds that row vector for the moment.
    for k in range(T):
        for j in range(F):
            if kind[k, j] == LEFT_OUT:
                continue
            for r in (j, j + F):
                e[k, r] = (rc[k, r] + lam[k, r] * p_res[k, r]) * inv_z[k, r]
            f[k, j] = -s_res[k, j] + e[k, j] + e[k, j + F] + rcs[k, j] * inv_s[k, j]
            fD = f[k, j] * inv_D[k, j]
            gdx[k, j] = e[k, j] - d[k, j] * fD
            gdx[k, j + F] = e[k, j + F] - d[k, j + F] * fD
    dx[:] = 0.0
    _rows_t(H, cols, kind, gdx, dx)
    for i in range(dx.shape[0]):
        dx[i] = -x_res[i] - dx[i]
    _cho_solve(L, inv_diag, dx)
    _rows(H, cols, kind, dx, gdx)
    for k in range(T):
        for j in range(F):
            if kind[k, j] == LEFT_OUT:
                continue
            ds[k, j] = (f[k, j] + d[k, j] * gdx[k, j] + d[k, j + F] * gdx[k, j + F]) * inv_D[k, j]
            dmu[k, j] = (rcs[k, j] - mu[k, j] * ds[k, j]) * inv_s[k, j]
            for r in (j, j + F):
                dlam[k, r] = e[k, r] + d[k, r] * (gdx[k, r] - ds[k, j])
                dz[k, r] = -p_res[k, r] - gdx[k, r] + ds[k, j]


@njit(cache=True, fastmath=FAST)
def _residuals(band, q, H, cols, kind, b, w, rho, x, s, z, lam, mu, x_res, s_res, p_res, gx, count) -> tuple[float, float, float]:  # noqa: ANN001
    """Fill the three residuals of the families not LEFT_OUT (gx = G x, kept up to date by the caller).
    -> (largest row residual, largest dual residual, mean complementarity over `count` products)."""
    T, R = z.shape
    F = R // 2
    _band_matvec(band, x, x_res)
    for i in range(x.shape[0]):
        x_res[i] += q[i]
    _rows_t(H, cols, kind, lam, x_res)
    worst_p, worst_d, gap = 0.0, 0.0, 0.0
    for i in range(x.shape[0]):
        worst_d = max(worst_d, abs(x_res[i]))
    for k in range(T):
        for j in range(F):
            if kind[k, j] == LEFT_OUT:
                continue
            for r in (j, j + F):
                p_res[k, r] = gx[k, r] - s[k, j] + z[k, r] - b[k, r]
                worst_p = max(worst_p, abs(p_res[k, r]))
                gap += z[k, r] * lam[k, r]
            s_res[k, j] = w + rho * s[k, j] - lam[k, j] - lam[k, j + F] - mu[k, j]
            worst_d = max(worst_d, abs(s_res[k, j]))
            gap += s[k, j] * mu[k, j]
    return worst_p, worst_d, gap / count


@njit(cache=True, fastmath=FAST)
def _scalings(kind, z, lam, s, mu, rho, inv_z, inv_s, d, c, inv_D) -> None:  # noqa: ANN001
    """The Newton system's diagonal scalings, in one sweep (no temporaries), over the families kept."""
    T, R = z.shape
    F = R // 2
    for k in range(T):
        for j in range(F):
            if kind[k, j] == LEFT_OUT:
                continue
            for r in (j, j + F):
                inv_z[k, r] = 1.0 / z[k, r]
                d[k, r] = lam[k, r] * inv_z[k, r]
            inv_s[k, j] = 1.0 / s[k, j]
            c[k, j] = rho + mu[k, j] * inv_s[k, j]
            inv_D[k, j] = 1.0 / (c[k, j] + d[k, j] + d[k, j + F])


@njit(cache=True, fastmath=FAST)
def _complementarity(z, lam, s, mu, target, dz, dlam, ds, dmu, rc, rcs) -> None:  # noqa: ANN001
    """rc = target - z lam (- dz dlam, the corrector's second-order term when dz is given); rcs likewise."""
    zf, lf, rf = z.ravel(), lam.ravel(), rc.ravel()
    sf, mf, rsf = s.ravel(), mu.ravel(), rcs.ravel()
    if dz is None:
        for i in range(zf.shape[0]):
            rf[i] = target - zf[i] * lf[i]
        for i in range(sf.shape[0]):
            rsf[i] = target - sf[i] * mf[i]
    else:
        dzf, dlf, dsf, dmf = dz.ravel(), dlam.ravel(), ds.ravel(), dmu.ravel()
        for i in range(zf.shape[0]):
            rf[i] = target - zf[i] * lf[i] - dzf[i] * dlf[i]
        for i in range(sf.shape[0]):
            rsf[i] = target - sf[i] * mf[i] - dsf[i] * dmf[i]


@njit(cache=True, fastmath=FAST)
def _axpy(alpha: float, dv: np.ndarray, v: np.ndarray) -> None:
    """v += alpha dv (1-d views)."""
    for i in range(v.shape[0]):
        v[i] += alpha * dv[i]


@njit(cache=True)
def _affine_gap(z, lam, s, mu, dz, dlam, ds, dmu, alpha, count) -> float:  # noqa: ANN001
    """Mean complementarity after a step alpha, over `count` products (a family left out adds 0)."""
    total = 0.0
    zf, lf, dzf, dlf = z.ravel(), lam.ravel(), dz.ravel(), dlam.ravel()
    for i in range(zf.shape[0]):
        total += (zf[i] + alpha * dzf[i]) * (lf[i] + alpha * dlf[i])
    sf, mf, dsf, dmf = s.ravel(), mu.ravel(), ds.ravel(), dmu.ravel()
    for i in range(sf.shape[0]):
        total += (sf[i] + alpha * dsf[i]) * (mf[i] + alpha * dmf[i])
    return total / count


@njit(cache=True)
def solve_one(band, q, H, cols, b, w, rho, x, s, max_iter, tol_p, tol_d, tol_gap, margin):  # noqa: ANN001
    """Solve one plan's QP in place: x [n] holds the start (any point; its row values seed the row
    slacks) and comes back as the solution, s [T, F] the slacks.

    band [n, KD+1] lower band of P; q [n]; H [T, 2F, 8] knot-major row forms over cols [T, 8];
    b [T, 2F]; w, rho: the slacks' linear and quadratic weights. -> (status, iterations).

    Screening: a family whose rows both have more than `margin` (scaled units) to spare at the start
    is left out. The solution of the rest is the whole QP's when it holds the rows left out (they
    relax it, and its slacks there are 0); the ones it breaks are put back and the solve goes on from
    it, so the answer is the whole QP's whatever the margin (inf: no screening).
    """
    T, R = b.shape
    F = R // 2
    if H.shape[2] != COLS or band.shape[1] != KD + 1:
        raise ValueError("interior.solve_one: H must have 8 columns per row and band KD + 1")
    every = _kinds(H)
    gx = np.empty((T, R))
    _rows(H, cols, every, x, gx)
    kind = every.copy()
    for k in range(T):
        for j in range(F):
            if b[k, j] - gx[k, j] > margin and b[k, j + F] - gx[k, j + F] > margin:
                kind[k, j] = LEFT_OUT
    total = 0
    while True:
        status, iters = _solve_kept(band, q, H, cols, kind, b, w, rho, x, s, gx, max_iter - total, tol_p, tol_d, tol_gap)
        total += iters
        if status != SOLVED:
            return status, total
        _rows(H, cols, every, x, gx)
        broken = False
        for k in range(T):
            for j in range(F):
                if kind[k, j] == LEFT_OUT:
                    s[k, j] = 0.0
                    broken |= gx[k, j] > b[k, j] + tol_p or gx[k, j + F] > b[k, j + F] + tol_p
        if not broken:
            return SOLVED, total
        for k in range(T):  # put back what broke, and what is now within the margin
            for j in range(F):
                if kind[k, j] == LEFT_OUT and (b[k, j] - gx[k, j] <= margin or b[k, j + F] - gx[k, j + F] <= margin):
                    kind[k, j] = every[k, j]


@njit(cache=True)
def _solve_kept(band, q, H, cols, kind, b, w, rho, x, s, gx_start, max_iter, tol_p, tol_d, tol_gap):  # noqa: ANN001
    """`solve_one` over the families of `kind` [T, F] not LEFT_OUT (their slacks and multipliers are
    held at 1 and 0, which keeps them out of every product and step), from x with rows G x = gx_start."""
    n = x.shape[0]
    T, R = b.shape
    F = R // 2
    gx = gx_start.copy()  # solve_one has just computed every row at x
    # Start: slacks small with their bound's multiplier at the slack weight (its value wherever the
    # limit can be met), rows at unit slack and multiplier (they are compliance-scaled). Measured on
    # the harsh benchmark plans: 7 iterations median against 11 from unit slacks.
    z, lam, mu = np.ones((T, R)), np.zeros((T, R)), np.zeros((T, F))
    s[:, :] = 1.0
    kept = 0
    for k in range(T):
        for j in range(F):
            if kind[k, j] == LEFT_OUT:
                continue
            kept += 1
            s[k, j], mu[k, j] = START_SLACK, w
            for r in (j, j + F):
                z[k, r], lam[k, r] = max(b[k, r] - gx[k, r] + START_SLACK, 1.0), 1.0
    count = max(3 * kept, 1)
    x_res, s_res, p_res = np.empty(n), np.zeros((T, F)), np.zeros((T, R))
    rc, rcs, d, c = np.empty((T, R)), np.empty((T, F)), np.zeros((T, R)), np.full((T, F), rho)
    inv_z, inv_s, inv_D = np.ones((T, R)), np.ones((T, F)), np.full((T, F), 1.0 / rho)
    dx, ds, dz, dlam, dmu = np.zeros(n), np.zeros((T, F)), np.zeros((T, R)), np.zeros((T, R)), np.zeros((T, F))
    ax, as_, az, alam, amu = np.zeros(n), np.zeros((T, F)), np.zeros((T, R)), np.zeros((T, R)), np.zeros((T, F))
    e, f, gdx = np.zeros((T, R)), np.zeros((T, F)), np.zeros((T, R))
    M, inv_diag = np.empty_like(band), np.empty(n)
    q_scale = min(max(1.0, np.max(np.abs(q))), DUAL_SCALE_CAP)
    status, iters = MAX_ITER, max_iter
    for it in range(max_iter):
        worst_p, worst_d, gap = _residuals(band, q, H, cols, kind, b, w, rho, x, s, z, lam, mu, x_res, s_res, p_res, gx, count)
        if worst_p <= tol_p and worst_d <= tol_d * q_scale and gap <= tol_gap:
            status, iters = SOLVED, it
            break
        if not (np.isfinite(gap) and np.isfinite(worst_p) and np.isfinite(worst_d)):
            status, iters = NUMERICAL, it
            break
        _scalings(kind, z, lam, s, mu, rho, inv_z, inv_s, d, c, inv_D)
        _newton_matrix(band, H, cols, kind, d, c, inv_D, M)
        if not _cholesky(M, inv_diag):
            status, iters = NUMERICAL, it
            break
        # Predictor (affine scaling): complementarity driven to zero.
        _complementarity(z, lam, s, mu, 0.0, None, None, None, None, rc, rcs)
        _direction(M, inv_diag, H, cols, kind, x_res, s_res, p_res, lam, mu, rc, rcs, d, inv_z, inv_s, inv_D, ax, as_, az, alam, amu, e, f, gdx)
        alpha = _max_step(mu, amu, _max_step(s, as_, _max_step(lam, alam, _max_step(z, az, 1.0))))
        sigma = (_affine_gap(z, lam, s, mu, az, alam, as_, amu, alpha, count) / gap) ** 3 if gap > 0.0 else 0.0
        # Corrector: centring plus the predictor's second-order term.
        _complementarity(z, lam, s, mu, sigma * gap, az, alam, as_, amu, rc, rcs)
        _direction(M, inv_diag, H, cols, kind, x_res, s_res, p_res, lam, mu, rc, rcs, d, inv_z, inv_s, inv_D, dx, ds, dz, dlam, dmu, e, f, gdx)
        alpha = _max_step(mu, dmu, _max_step(s, ds, _max_step(lam, dlam, _max_step(z, dz, 1.0 / 0.99))))
        alpha = min(0.99 * alpha, 1.0)
        for v, dv in ((z, dz), (lam, dlam), (s, ds), (mu, dmu)):
            _axpy(alpha, dv.ravel(), v.ravel())
        _axpy(alpha, dx, x)
        _axpy(alpha, gdx.ravel(), gx.ravel())  # G x, updated: gdx holds G dx of the step taken
    return status, iters


@njit(cache=True)
def rows_hold(H: np.ndarray, cols: np.ndarray, b: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Per plan p: do all rows H[p] . x[p] <= b[p] hold?  H [P, T, 2F, 8], b [P, T, 2F], x [P, n] -> [P]."""
    out = np.empty(H.shape[0], dtype=np.bool_)
    gx = np.empty(b.shape[1:])
    for p in range(H.shape[0]):
        _rows(H[p], cols, _kinds(H[p]), x[p], gx)
        out[p] = np.all(gx <= b[p])
    return out


@njit(cache=True)
def solve_banded(band: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """x [P, n] with P_p x_p = rhs_p for SPD matrices given by their lower bands [P, n, kd+1] (NaN
    where a matrix is not positive definite)."""
    out = np.empty_like(rhs)
    M, inv_diag = np.empty(band.shape[1:]), np.empty(band.shape[1])
    for p in range(band.shape[0]):
        M[:, :] = band[p]
        out[p] = rhs[p]
        if not _cholesky(M, inv_diag):
            out[p] = np.nan
            continue
        _cho_solve(M, inv_diag, out[p])
    return out


NOT_CALLED = 0
"""Status of a plan whose unconstrained optimum held every row (`solve_plans`: no iteration)."""


class Settings(NamedTuple):
    """How `solve_plans` solves: the slacks' linear and quadratic weights (w, rho), the iteration cap,
    the stopping rule (`solve_one`) and the screening margin."""

    w: float
    rho: float
    max_iter: int
    tol_p: float
    tol_d: float
    tol_gap: float
    margin: float


@njit(cache=True)
def solve_plans(band, q, H, cols, b, gradient_scale, settings, start, warm, x_out, status, iters):  # noqa: ANN001
    """The refiner's solve of a batch of plans in one call, the fast exit included.

    band [P, n, KD+1], q [P, m] (solver-scaled: the offsets' gradient is q[:, :n] / gradient_scale),
    H [P, T, 2F, 8], cols [T, 8], b [P, T, 2F]; settings (`Settings`); start [P, n] and warm [P]:
    where warm, the solve starts from start (a previous pass's solution), else from the
    unconstrained optimum.
    Per plan: the unconstrained optimum of the cost (one banded solve); if it holds every row it is
    the solution (status NOT_CALLED, no iteration); else `solve_one`. Out: x_out [P, n + F T]
    (offsets, then slacks family-major: n + f T + k), status [P] and iters [P].
    """
    P, n = band.shape[0], band.shape[1]
    T, R = b.shape[1], b.shape[2]
    F = R // 2
    M, inv_diag = np.empty(band.shape[1:]), np.empty(n)
    gx, s, x, qp = np.empty((T, R)), np.zeros((T, F)), np.empty(n), np.empty(n)
    for p in range(P):
        for i in range(n):
            x[i] = q[p, i] * (-1.0 / gradient_scale)  # as RefineProblem.unconstrained
            qp[i] = q[p, i] / gradient_scale
        M[:, :] = band[p]
        if _cholesky(M, inv_diag):
            _cho_solve(M, inv_diag, x)
        else:
            x[:] = np.nan
        _rows(H[p], cols, _kinds(H[p]), x, gx)
        holds = True
        for k in range(T):
            for r in range(R):
                if not gx[k, r] <= b[p, k, r]:  # NaN never holds
                    holds = False
        s[:, :] = 0.0
        if holds:
            status[p], iters[p] = NOT_CALLED, 0
        else:
            if warm[p]:
                x[:] = start[p]
            status[p], iters[p] = solve_one(
                band[p], qp, H[p], cols, b[p], settings.w, settings.rho, x, s, settings.max_iter,
                settings.tol_p, settings.tol_d, settings.tol_gap, settings.margin,
            )
        x_out[p, :n] = x
        for f in range(F):
            for k in range(T):
                x_out[p, n + f * T + k] = s[k, f]
