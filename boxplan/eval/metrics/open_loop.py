"""Open-loop metrics: planned against expert centre poses at 1 Hz, horizons 3, 5 and 8 s (nuPlan OLS).

A plan and its expert future are [T, 3] (x, y, yaw) at step dt, pose i at t0 + (i + 1) dt (the
current pose excluded), as the raw plans of this project are. They are sampled every `sample_period`
(1 s: poses at 1, 2, ..., 8 s, i.e. indices round(k / dt) - 1); plans at dt = 0.1 s land exactly on
the expert's timestamps, so nuPlan's interpolation is the identity here.

Per frame (one plan) and horizon h: ADE = mean displacement over the samples up to h, FDE = the
displacement at h, AHE / FHE the same for |wrapped heading difference|, and the maximum
displacement up to h. A scenario has F frames (plans made along it; nuPlan plans every 1 s):
each of ADE, FDE, AHE, FHE is averaged over frames and horizons and scored max(0, 1 - value / thr)
(thr 8 m for ADE / FDE, 0.8 rad for AHE / FHE). Miss: per horizon, the share of frames whose
maximum displacement exceeds 6 / 8 / 16 m; the miss score is 1 only if that share is <= 0.3 at every
horizon. OLS = miss * (ADE_s + 2 AHE_s + FDE_s + 2 FHE_s) / 6.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from boxplan.eval.metrics._inputs import check_dt
from boxplan.scene.frames import wrap_angle

HORIZONS = (3.0, 5.0, 8.0)
MISS_THRESHOLDS = (6.0, 8.0, 16.0)
MAX_MISS_RATE = 0.3
DISPLACEMENT_THRESHOLD = 8.0
HEADING_THRESHOLD = 0.8
SAMPLE_PERIOD = 1.0


@dataclass
class OpenLoopResult:
    """Open-loop errors and scores for scenarios [...] of F frames each.

    displacement, heading: [..., F, K] errors at the K 1 Hz samples (m, rad);
    ade, fde, ahe, fhe, max_displacement: [..., F, H] per frame and horizon;
    ade_value, fde_value, ahe_value, fhe_value: [...] averaged over frames and horizons;
    ade_score, fde_score, ahe_score, fhe_score: [...] in [0, 1]; miss_rate: [..., H];
    miss_score: [...] 1.0 / 0.0; score: [...] the OLS.
    """

    horizons: tuple[float, ...]
    displacement: np.ndarray
    heading: np.ndarray
    ade: np.ndarray
    fde: np.ndarray
    ahe: np.ndarray
    fhe: np.ndarray
    max_displacement: np.ndarray
    ade_value: np.ndarray
    fde_value: np.ndarray
    ahe_value: np.ndarray
    fhe_value: np.ndarray
    ade_score: np.ndarray
    fde_score: np.ndarray
    ahe_score: np.ndarray
    fhe_score: np.ndarray
    miss_rate: np.ndarray
    miss_score: np.ndarray
    score: np.ndarray


def _frames(x: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim == 2:
        a = a[None]
    if a.ndim < 3 or a.shape[-1] != 3:
        raise ValueError(f"{name} must have shape [..., F, T, 3] or [T, 3] (x, y, yaw), got {np.shape(x)}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite (NaN or inf found)")
    return a


def open_loop_metrics(
    plans: np.ndarray,
    expert: np.ndarray,
    dt: float = 0.1,
    *,
    horizons: tuple[float, ...] = HORIZONS,
    miss_thresholds: tuple[float, ...] = MISS_THRESHOLDS,
    sample_period: float = SAMPLE_PERIOD,
    max_miss_rate: float = MAX_MISS_RATE,
    displacement_threshold: float = DISPLACEMENT_THRESHOLD,
    heading_threshold: float = HEADING_THRESHOLD,
) -> OpenLoopResult:
    """plans, expert: [..., F, T, 3] centre poses (a single [T, 3] is one frame), T * dt >= max horizon."""
    dt = check_dt(dt)
    plans, expert = _frames(plans, "plans"), _frames(expert, "expert")
    if plans.shape != expert.shape:
        raise ValueError(f"plans {plans.shape} and expert {expert.shape} must have the same shape [..., F, T, 3]")
    if len(miss_thresholds) != len(horizons):
        raise ValueError(f"miss_thresholds {miss_thresholds} need one value per horizon {horizons}")
    per_sample = sample_period / dt
    if abs(per_sample - round(per_sample)) > 1e-6:
        raise ValueError(f"sample_period {sample_period} s must be a multiple of dt {dt} s")
    samples = int(round(max(horizons) / sample_period))
    index = np.arange(1, samples + 1) * int(round(per_sample)) - 1
    if index[-1] >= plans.shape[-2]:
        raise ValueError(
            f"plans need {index[-1] + 1} steps of {dt} s for a {max(horizons)} s horizon, got {plans.shape[-2]}"
        )
    p, e = plans[..., index, :], expert[..., index, :]
    displacement = np.hypot(p[..., 0] - e[..., 0], p[..., 1] - e[..., 1])  # [..., F, K]
    heading = np.abs(wrap_angle(p[..., 2] - e[..., 2]))
    upto = [int(round(h / sample_period)) for h in horizons]
    ade = np.stack([displacement[..., :k].mean(-1) for k in upto], axis=-1)  # [..., F, H]
    fde = np.stack([displacement[..., k - 1] for k in upto], axis=-1)
    ahe = np.stack([heading[..., :k].mean(-1) for k in upto], axis=-1)
    fhe = np.stack([heading[..., k - 1] for k in upto], axis=-1)
    max_disp = np.stack([displacement[..., :k].max(-1) for k in upto], axis=-1)
    values = {name: v.mean(axis=(-2, -1)) for name, v in (("ade", ade), ("fde", fde), ("ahe", ahe), ("fhe", fhe))}
    scores = {
        name: np.maximum(0.0, 1.0 - v / (heading_threshold if name in ("ahe", "fhe") else displacement_threshold))
        for name, v in values.items()
    }
    miss_rate = (max_disp > np.asarray(miss_thresholds)).mean(axis=-2)  # [..., H]
    miss_score = np.all(miss_rate <= max_miss_rate, axis=-1).astype(np.float64)
    score = miss_score * (scores["ade"] + 2 * scores["ahe"] + scores["fde"] + 2 * scores["fhe"]) / 6.0
    return OpenLoopResult(
        horizons=tuple(horizons),
        displacement=displacement,
        heading=heading,
        ade=ade,
        fde=fde,
        ahe=ahe,
        fhe=fhe,
        max_displacement=max_disp,
        ade_value=values["ade"],
        fde_value=values["fde"],
        ahe_value=values["ahe"],
        fhe_value=values["fhe"],
        ade_score=scores["ade"],
        fde_score=scores["fde"],
        ahe_score=scores["ahe"],
        fhe_score=scores["fhe"],
        miss_rate=miss_rate,
        miss_score=miss_score,
        score=score,
    )
