"""Open-loop evaluation of a trained network on cached samples: nuPlan's ADE, FDE, AHE, FHE and miss
rate per horizon, and the OLS per scenario (each sample is one frame of its scenario)."""

from __future__ import annotations

import numpy as np
import torch

from boxplan.eval.metrics.open_loop import HORIZONS, MISS_THRESHOLDS, SAMPLE_PERIOD, open_loop_metrics
from boxplan.model import PlannerNet
from boxplan.scene.cache import FeatureCache


def _horizon_name(h: float) -> str:
    return f"{h:g}s"


def open_loop_summary(
    plans: np.ndarray, targets: np.ndarray, masks: np.ndarray, groups: np.ndarray, dt: float
) -> dict[str, float]:
    """Open-loop metrics of plans against expert futures, nuPlan style (boxplan.eval.metrics.open_loop).

    plans, targets [S, T, 3]; masks [S, T] target availability; groups [S] scenario of each sample.
    Only horizons of HORIZONS that T steps reach are scored; samples whose target is missing at a
    scored 1 Hz step are left out. Returns ol_{ade,fde,ahe,fhe,miss_rate}_<h>s means over all frames
    (samples), ol_ols the mean over scenarios of their OLS, and ol_frames / ol_scenarios counts.
    """
    per = int(round(SAMPLE_PERIOD / dt))
    pairs = [(h, m) for h, m in zip(HORIZONS, MISS_THRESHOLDS) if int(round(h / SAMPLE_PERIOD)) * per <= plans.shape[1]]
    out: dict[str, float] = {"ol_frames": 0.0, "ol_scenarios": 0.0}
    if not pairs or len(plans) == 0:
        return out
    horizons, thresholds = tuple(h for h, _ in pairs), tuple(m for _, m in pairs)
    needed = np.arange(1, int(round(max(horizons) / SAMPLE_PERIOD)) + 1) * per - 1
    usable = masks[:, needed].all(axis=1)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("ade", "fde", "ahe", "fhe", "miss")}
    ols = []
    for g in np.unique(groups[usable]):
        sel = usable & (groups == g)
        r = open_loop_metrics(plans[sel], targets[sel], dt, horizons=horizons, miss_thresholds=thresholds)
        for k in ("ade", "fde", "ahe", "fhe"):
            parts[k].append(getattr(r, k))  # [F, H]
        parts["miss"].append(r.max_displacement > np.asarray(thresholds))
        ols.append(float(r.score))
    if not ols:
        return out
    for k, chunks in parts.items():
        values = np.concatenate(chunks).astype(np.float64).mean(axis=0)  # [H]
        name = "miss_rate" if k == "miss" else k
        for h, v in zip(horizons, values):
            out[f"ol_{name}_{_horizon_name(h)}"] = float(v)
    out["ol_ols"] = float(np.mean(ols))
    out["ol_frames"] = float(sum(len(c) for c in parts["ade"]))
    out["ol_scenarios"] = float(len(ols))
    return out


@torch.inference_mode()
def open_loop_eval(model: PlannerNet, cache: FeatureCache, indices: np.ndarray, batch_size: int, dt: float):
    """The network's raw plans on cache samples `indices` ([S]) scored by `open_loop_summary`."""
    model.eval()
    plans, targets, masks = [], [], []
    for i in range(0, len(indices), batch_size):
        batch = cache.get_batch(indices[i : i + batch_size])
        plans.append(model(batch).double().numpy())
        targets.append(batch.target.double().numpy())
        masks.append(batch.target_mask.numpy())
    if not plans:
        return open_loop_summary(np.zeros((0, 1, 3)), np.zeros((0, 1, 3)), np.zeros((0, 1), bool), np.zeros(0), dt)
    groups = cache.sample_keys()[indices, 0]
    return open_loop_summary(np.concatenate(plans), np.concatenate(targets), np.concatenate(masks), groups, dt)
