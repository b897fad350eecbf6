"""Open-loop evaluation of a trained network on cached samples: nuPlan's ADE, FDE, AHE, FHE, miss rate and
OLS, with each sample as one frame."""

from __future__ import annotations

import numpy as np
import torch

from boxplan.eval.metrics import open_loop_metrics
from boxplan.model import PlannerNet
from boxplan.model.train import Dataset


def predict(model: PlannerNet, dataset: Dataset, indices: np.ndarray, batch_size: int = 64) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(plans [S, T, 3], targets [S, T, 3], target masks [S, T]) of the samples at `indices`."""
    plans, targets, masks = [], [], []
    model.eval()
    with torch.inference_mode():
        for start in range(0, len(indices), batch_size):
            batch = dataset.get_batch(indices[start : start + batch_size])
            plans.append(model(batch).double().numpy())
            targets.append(batch.target.double().numpy())
            masks.append(batch.target_mask.numpy())
    return np.concatenate(plans), np.concatenate(targets), np.concatenate(masks)


def open_loop_scores(model: PlannerNet, dataset: Dataset, indices: np.ndarray, dt: float = 0.1) -> dict[str, float]:
    """Mean open-loop metrics over the samples at `indices` whose whole 8 s target is available."""
    plans, targets, masks = predict(model, dataset, np.asarray(indices, dtype=np.int64))
    full = masks.all(axis=1)
    if not full.any():
        raise ValueError("no sample with a complete target among the evaluated indices")
    r = open_loop_metrics(plans[full][:, None], targets[full][:, None], dt)
    return {
        "samples": int(full.sum()),
        "ade": float(r.ade_value.mean()),
        "fde": float(r.fde_value.mean()),
        "ahe": float(r.ahe_value.mean()),
        "fhe": float(r.fhe_value.mean()),
        "miss_rate": float(r.miss_rate.mean()),
        "ols": float(r.score.mean()),
    }
