"""What the collision term does in an ablation's runs: how often its margin is active, how its gradient
compares with the imitation term's, and what the closed-loop crashes look like.

    python -m boxplan.eval.ablation.probe runs/ablation-quick [--variants l1 l1+collision]

Per (variant, seed) it reads the run's history.json and last.pt, and its closed-loop rollouts:

- train: the collision term's share of pairs within the margin and its weighted value beside the imitation
  term, in the last epoch (what training logged);
- probe: on the run's training split, the share of samples whose plan comes within the margin of some
  agent's logged future, the same share for the logged expert's own future (the imitation target), and
  the norm of the weighted collision term's parameter gradient over the imitation term's (one batch of
  the samples where the term is active, both terms at the grid's weights);
- crashes: for every closed-loop crash, the ego's speed and where the other car was (ahead, beside,
  behind, in the ego's frame), and whether the plan driven 1 s before it came within the margin of the
  agents' boxes as they then moved (the reactive traffic the loss never saw in training); and the share
  of all closed-loop steps whose plan comes within the margin of the agents as they then moved.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import torch

from boxplan.losses import collision_loss, imitation_loss
from boxplan.losses.collision import circle_clearance
from boxplan.model.checkpoint import load_checkpoint
from boxplan.model.train import TrainConfig, split_indices
from boxplan.scene.cache import FeatureCache

BATCH = 64
LOOKBACK_S = 1.0


def _min_clearance(plan: torch.Tensor, agents: torch.Tensor, mask: torch.Tensor) -> np.ndarray:
    """Per sample, the smallest circle clearance (m) of the plan [B, T, 3] to the boxes [B, N, T, 5]."""
    if agents.shape[1] == 0:
        return np.full(plan.shape[0], math.inf)
    return circle_clearance(plan, agents, mask).flatten(1).amin(dim=1).numpy()


def _grad_norm(value: torch.Tensor, params: list[torch.nn.Parameter]) -> float:
    grads = torch.autograd.grad(value, params, allow_unused=True, retain_graph=True)
    return float(torch.sqrt(sum((g.double() ** 2).sum() for g in grads if g is not None)))


def training_probe(run_dir: Path, cache: FeatureCache, config: TrainConfig) -> dict[str, Any]:
    """Margin activity of plan and target on the training split, and the gradient ratio (see module)."""
    model, _ = load_checkpoint(run_dir / "last.pt")
    train_idx, _ = split_indices(cache, config.val_fraction, config.seed)
    margin = config.loss.collision_margin
    plan_clear, target_clear = [], []
    with torch.no_grad():
        for i in range(0, len(train_idx), BATCH):
            batch = cache.get_batch(train_idx[i : i + BATCH])
            plan_clear.append(_min_clearance(model(batch), batch.agents_future, batch.agents_future_mask))
            target_clear.append(_min_clearance(batch.target, batch.agents_future, batch.agents_future_mask))
    plan_c, target_c = np.concatenate(plan_clear), np.concatenate(target_clear)
    active = train_idx[plan_c < margin][:BATCH]
    out: dict[str, Any] = {
        "samples": len(train_idx),
        "plan_within_margin": float(np.mean(plan_c < margin)),
        "plan_overlapping": float(np.mean(plan_c < 0)),
        "target_within_margin": float(np.mean(target_c < margin)),
        "target_overlapping": float(np.mean(target_c < 0)),
    }
    if len(active):
        batch = cache.get_batch(active)
        params = [p for p in model.parameters() if p.requires_grad]
        plan = model(batch)
        imitation, _ = imitation_loss(plan, batch.target, batch.target_mask, config.loss.imitation_xy_weight,
                                      config.loss.imitation_yaw_weight, config.loss.time_decay, config.dt)  # fmt: skip
        weight = config.loss.collision or 0.5  # a run without the term: the recipe's weight
        collision, _ = collision_loss(plan, batch.agents_future, batch.agents_future_mask,
                                      margin=margin, penalty=config.loss.collision_penalty)  # fmt: skip
        out["active_batch"] = len(active)
        out["collision_value_active"] = float(collision.detach())
        out["imitation_value_active"] = float(imitation.detach())
        out["grad_ratio_active"] = _grad_norm(weight * collision, params) / max(_grad_norm(imitation, params), 1e-12)
    return out


def _plan_clearance(z: Any, step: int) -> float:
    """Smallest clearance (m) of the plan driven at `step` to the agents' boxes as they then moved
    (the rollout's agents over the plan's steps that the run reached); inf with none."""
    agents, valid, size = z["agents"], z["agents_valid"], z["agents_size"]
    plan = z["plans"][step]  # [T, 3] world frame, rollout steps step + 1 ...
    steps = min(len(plan), len(z["ego"]) - 1 - step)
    if steps < 1 or len(agents) == 0:
        return math.inf
    window = slice(step + 1, step + 1 + steps)
    boxes = np.concatenate([agents[:, window, :3], np.broadcast_to(size[:, None], (len(size), steps, 2))], -1)
    clear = circle_clearance(torch.as_tensor(plan[None, :steps]), torch.as_tensor(boxes[None]),
                             torch.as_tensor(valid[None, :, window]))  # fmt: skip
    return float(clear.min())


def _crash_row(npz: Path, row: dict[str, Any], margin: float) -> dict[str, Any]:
    """Speed, where the nearest other car was (ego frame) at the last step, and whether the plan driven
    LOOKBACK_S before it came within `margin` of the agents' boxes as they then moved."""
    z = np.load(npz)
    ego, agents, valid = z["ego"], z["agents"], z["agents_valid"]
    last = len(ego) - 1
    c, s = math.cos(ego[last, 2]), math.sin(ego[last, 2])
    d = agents[:, last, :2] - ego[last, :2]
    rel = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)  # [N, 2] ego frame
    dist = np.where(valid[:, last], np.hypot(*rel.T), np.inf)
    k = int(np.argmin(dist)) if len(dist) else -1
    out = {"scenario_id": row["scenario_id"], "speed": float(np.hypot(*ego[last, 3:5]))}
    if k >= 0 and np.isfinite(dist[k]):
        x, y = rel[k]
        out["other"] = "ahead" if x > abs(y) else "behind" if -x > abs(y) else "beside"
        out["other_xy"] = [float(x), float(y)]
    back = min(max(last - round(LOOKBACK_S / 0.1), 0), len(z["plans"]) - 1)
    out["plan_clearance_before"] = _plan_clearance(z, back)
    out["plan_saw_it"] = out["plan_clearance_before"] < margin
    return out


def closed_loop_activity(folder: Path, margin: float) -> float | None:
    """Share of the closed-loop steps (all rollouts under `folder`) whose driven plan comes within
    `margin` of the agents as they then moved: how often the collision term would act there."""
    active = []
    for npz in sorted((folder / "rollouts").glob("*.npz")):
        z = np.load(npz)
        active += [_plan_clearance(z, step) < margin for step in range(len(z["plans"]))]
    return float(np.mean(active)) if active else None


def crashes(run_dir: Path, margin: float) -> dict[str, dict[str, Any]]:
    """Per drive mode, a _crash_row for every crashed closed-loop row, and closed_loop_activity."""
    root = run_dir / "closed_loop"
    modes = [p for p in (root / "raw", root / "refined") if p.is_dir()] or [root]
    out = {}
    for folder in modes:
        rows = json.loads((folder / "results.json").read_text())
        found = []
        for row in rows:
            if row.get("status") == "ok" and row.get("crashed"):
                npz = sorted((folder / "rollouts").glob(f"{row['index']:04d}_*.npz"))
                found.append(_crash_row(npz[0], row, margin) if npz else {"scenario_id": row["scenario_id"]})
        out[folder.name] = {"crashes": found, "steps_within_margin": closed_loop_activity(folder, margin)}
    return out


def probe_run(run_dir: Path, data: Path) -> dict[str, Any]:
    """The findings of one finished run (metrics.json, history.json, last.pt, closed_loop/) trained on
    the cache `data`."""
    record = json.loads((run_dir / "metrics.json").read_text())
    config = TrainConfig.from_dict(record["config"]["train"])
    last = json.loads((run_dir / "history.json").read_text())[-1]["train_parts"]
    w = config.loss
    logged = {"imitation": last.get("imitation"), "collision": last.get("collision"),
              "collision_weighted": (last.get("collision") or 0.0) * w.collision,
              "active_fraction": last.get("collision/active_fraction"),
              "overlap_fraction": last.get("collision/overlap_fraction")}  # fmt: skip
    return {"variant": record["variant"], "seed": record["seed"], "train": logged,
            "probe": training_probe(run_dir, FeatureCache(data), config),
            "crashes": crashes(run_dir, w.collision_margin)}  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the ablation's --out folder")
    parser.add_argument("--data", type=Path, required=True, help="the cache the ablation trained on (--data)")
    parser.add_argument("--variants", nargs="*", default=["l1", "l1+collision", "all"])
    parser.add_argument("--json", type=Path, help="write the findings here as JSON")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    found = []
    for variant in args.variants:
        for run_dir in sorted((args.out / "runs" / variant).glob("seed*")):
            if (run_dir / "metrics.json").is_file():
                record = probe_run(run_dir, args.data)
                found.append(record)
                print(json.dumps(record))
    if args.json:
        args.json.write_text(json.dumps(found, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
