"""The refiner's cost: its weights, and each plan's Hessian band and gradient for the tracking of the
raw plan along and across its own path (`problem.py`'s docstring; `path.py` for the frames).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numba import njit


@dataclass(frozen=True)
class RefineWeights:
    """Cost weights of the refiner's QP (SI units; each multiplies a squared residual)."""

    position: float = 1.0
    """Per m^2 of distance from the raw path (across it) at the first knot."""
    position_end: float = 4.0
    """Position weight at the last knot, as a multiple of `position` (linear ramp in between)."""
    along: float = 0.3
    """Weight of the errors along the raw path (progress, speed) as a fraction of those across it:
    small, so that a raw plan the car cannot meet in time is followed later (or earlier) on its path
    rather than beside it."""
    progress: float = 0.005
    """Weight of the progress error along the raw path (being behind or ahead of it) as a fraction of
    the cross-track weight (`along` weighs the speed along it)."""
    along_huber: float = 2.0
    """m. Beyond this lead or lag the progress error weighs as its distance, not its square (Huber; as
    a square reweighted by along_huber / |lead| at each pass's linearisation): a raw plan far out of
    reach pulls with a bounded force, which a shorter line inside a curve cannot buy much of."""
    accel: float = 0.02
    """Per (m/s^2)^2 of acceleration."""
    jerk: float = 0.01
    """Per (m/s^3)^2 of jerk."""
    heading: float = 1.0
    """Per (m/s)^2 of velocity across the raw path (along it: times `along`, from the raw plan's speed)."""
    slack: float = 1e4
    """Per unit of limit violation, in compliance-scaled row units (L1: exact above the multipliers).
    1e3 lost to the position cost on hard braking (a plan braking at 6 m/s^2 came back at -6.3 m/s^2
    although braking within the limit was feasible); 1e4 holds it at the same speed on the benchmark,
    1e5 too but the interior point then needs more iterations."""
    slack_quadratic: float = 1.0
    """Per unit^2 of violation (scaled units): keeps the slack columns well conditioned."""

    def __post_init__(self) -> None:
        for name in ("position", "position_end", "along", "progress", "along_huber", "accel", "jerk", "heading", "slack", "slack_quadratic"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"RefineWeights.{name} must be finite and >= 0, got {value!r}")
        if self.position <= 0.0:
            raise ValueError(f"RefineWeights.position must be > 0 (the plan must be tracked), got {self.position}")
        if not self.along_huber > 0.0:
            raise ValueError(f"RefineWeights.along_huber must be > 0 m, got {self.along_huber}")
        if not 0.0 < self.along <= 1.0:
            raise ValueError(f"RefineWeights.along must be in (0, 1] (a fraction of the cross-track weights), got {self.along}")
        if self.slack_quadratic <= 0.0:
            raise ValueError(f"RefineWeights.slack_quadratic must be > 0, got {self.slack_quadratic}")


class TrackingArrays(NamedTuple):
    """What `_cost` tracks (`path.Tracking` as contiguous float64 arrays): target [B, T, 2], heading,
    speed and lead [B, T]."""

    target: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    lead: np.ndarray


class CostNumbers(NamedTuple):
    """The weights as `_cost` takes them: w_pos [T] the cross-track position weight per knot, then
    `RefineWeights`' progress, along, along_huber, accel, jerk and heading, and dt (s)."""

    w_pos: np.ndarray
    progress: float
    along: float
    huber: float
    accel: float
    jerk: float
    heading: float
    dt: float


@njit(cache=True)
def _cost(points, tracking, numbers, common, band, q) -> None:  # noqa: ANN001
    """band [B, 2T, KD+1], q [B, 2T] <- each plan's cost Hessian band and gradient at its warm-start
    points [B, T+3, 2] (module docstring: the tracking cost in the frames tracking.heading toward the
    targets at the speeds, the along-track position weight reweighted by the lead; `TrackingArrays`)
    with the weights `numbers` (`CostNumbers`); common [2T, KD+1] is the acceleration and jerk part of
    the band.

    Knot k (1..T) reads c_{k-1}, c_k, c_{k+1} (array indices k .. k+2) for position, velocity and
    acceleration, and c_{k-2} too for jerk; array index i >= 3 is free point i - 3.
    """
    target, heading, speed, lead = tracking
    w_pos, progress, along, huber, w_acc, w_jerk, w_head, dt = numbers
    B, T, _ = target.shape
    sp_ = (1.0 / 6.0, 4.0 / 6.0, 1.0 / 6.0)
    sv = (-0.5 / dt, 0.0, 0.5 / dt)
    sa = (1.0 / dt**2, -2.0 / dt**2, 1.0 / dt**2)
    sj = (-1.0 / dt**3, 3.0 / dt**3, -3.0 / dt**3, 1.0 / dt**3)
    for p in range(B):
        band[p] = common
        q[p] = 0.0
        for i in range(T):
            c, s = np.cos(heading[p, i]), np.sin(heading[p, i])
            along_p = progress * min(1.0, huber / max(abs(lead[p, i]), 1e-12))  # Huber, as a reweighted square
            # the knot's 2x2 weights a t t' + n n' (t = (c, s), n = (-s, c)) for position and velocity
            pxx, pxy, pyy = along_p * c * c + s * s, (along_p - 1.0) * c * s, along_p * s * s + c * c
            vxx, vxy, vyy = along * c * c + s * s, (along - 1.0) * c * s, along * s * s + c * c
            p0 = p1 = v0 = v1 = a0 = a1 = j0 = j1 = 0.0
            for a in range(3):
                x, y = points[p, i + 1 + a, 0], points[p, i + 1 + a, 1]
                p0, p1 = p0 + sp_[a] * x, p1 + sp_[a] * y
                v0, v1 = v0 + sv[a] * x, v1 + sv[a] * y
                a0, a1 = a0 + sa[a] * x, a1 + sa[a] * y
            for a in range(4):
                j0, j1 = j0 + sj[a] * points[p, i + a, 0], j1 + sj[a] * points[p, i + a, 1]
            rp0, rp1 = p0 - target[p, i, 0], p1 - target[p, i, 1]
            rv0, rv1 = v0 - speed[p, i] * c, v1 - speed[p, i] * s
            wp0, wp1 = w_pos[i] * (pxx * rp0 + pxy * rp1), w_pos[i] * (pxy * rp0 + pyy * rp1)
            wv0, wv1 = w_head * (vxx * rv0 + vxy * rv1), w_head * (vxy * rv0 + vyy * rv1)
            for a in range(3):
                v = i + 1 + a - 3
                if v < 0:
                    continue
                q[p, 2 * v] += 2.0 * (sp_[a] * wp0 + sv[a] * wv0 + w_acc * sa[a] * a0)
                q[p, 2 * v + 1] += 2.0 * (sp_[a] * wp1 + sv[a] * wv1 + w_acc * sa[a] * a1)
                for b in range(a + 1):  # the knot's blocks over points (v, u), lower triangle
                    u = i + 1 + b - 3
                    if u < 0:
                        continue
                    wp, wv = 2.0 * w_pos[i] * sp_[a] * sp_[b], 2.0 * w_head * sv[a] * sv[b]
                    # band[i, d] = P[i, i - d]: (x_v, x_u), (y_v, y_u), (y_v, x_u), and (x_v, y_u) below the diagonal
                    band[p, 2 * v, 2 * (v - u)] += wp * pxx + wv * vxx
                    band[p, 2 * v + 1, 2 * (v - u)] += wp * pyy + wv * vyy
                    band[p, 2 * v + 1, 2 * (v - u) + 1] += wp * pxy + wv * vxy
                    if v != u:
                        band[p, 2 * v, 2 * (v - u) - 1] += wp * pxy + wv * vxy
            for a in range(4):
                v = i + a - 3
                if v >= 0:
                    q[p, 2 * v] += 2.0 * w_jerk * sj[a] * j0
                    q[p, 2 * v + 1] += 2.0 * w_jerk * sj[a] * j1
