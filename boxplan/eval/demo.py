"""`boxplan demo`: the whole pipeline on data it makes itself, nothing to download.

1. record highway-env expert driving (highway-env's IDM + MOBIL vehicle) and cache its features;
2. train a small planner with all four losses on CPU;
3. evaluate it open loop on the held-out scenarios and closed loop in highway-env on fresh episodes,
   with and without the refiner, beside the baselines (expert, IDM, constant velocity);
4. log replay on real logs (../shared/data, or --data) for the planner and the expert;
5. write the comfort and feasibility report and print where it is.
"""

from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from boxplan.eval.open_loop import open_loop_eval
from boxplan.eval.run_config import RunConfig
from boxplan.eval.runner import PolicySpec, run_simulations
from boxplan.eval.simulate import SimConfig
from boxplan.losses import LossWeights
from boxplan.model import ModelConfig, TrainConfig, train
from boxplan.model.train import split_indices
from boxplan.scene.cache import FeatureCache, build_cache, write_json_atomic
from boxplan.scene.features import FeatureConfig
from boxplan.scene.sources import load_scenarios

DEFAULT_LOGS = Path(__file__).resolve().parents[2].parent / "shared" / "data"


@dataclass(frozen=True)
class DemoPlan:
    """How much of everything the demo does."""

    train_sources: tuple[str, ...]
    eval_sources: tuple[str, ...]
    epochs: int
    log_scenarios: int
    duration_s: float
    model: ModelConfig
    window_stride: int


FULL = DemoPlan(
    train_sources=("highway-env:roundabout-v0:30:0", "highway-env:merge-v0:20:0"),
    eval_sources=("highway-env:roundabout-v0:5:1000", "highway-env:merge-v0:5:1000"),
    epochs=25,
    log_scenarios=12,
    duration_s=15.0,
    model=ModelConfig(hidden=96, context=64, heads=4, prior="route"),
    window_stride=2,
)
QUICK = DemoPlan(
    train_sources=("highway-env:roundabout-v0:3:0",),
    eval_sources=("highway-env:roundabout-v0:1:1000",),
    epochs=2,
    log_scenarios=1,
    duration_s=6.0,
    model=ModelConfig(hidden=32, context=32, heads=2, prior="route"),
    window_stride=4,
)
LOSSES = LossWeights(imitation=1.0, jerk=1e-5, curvature=1e-3, collision=0.5)
POLICIES = ("planner", "planner-raw", "expert", "idm", "constant-velocity")


def say(text: str) -> None:
    print(f"[demo] {text}", flush=True)


def run_demo(
    out: str | Path = "runs/demo", quick: bool = False, data: str | Path | None = None, progress: bool = True,
    run_config: RunConfig = RunConfig(),
) -> Path:
    """Run everything; returns the report's path."""
    plan = QUICK if quick else FULL
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    summary: dict = {"quick": quick}

    say(f"1/5 recording highway-env expert driving: {', '.join(plan.train_sources)}")
    scenarios = [s for source in plan.train_sources for s in load_scenarios(source, progress=progress)]
    # the recipe's levers (configs/train.toml): the route's lanes flagged and followed by the prior,
    # mirroring and history dropout
    features = FeatureConfig(route=True, sample=replace(FeatureConfig().sample, window_stride=plan.window_stride))
    cache_dir = out / "cache"
    cached = build_cache(scenarios, cache_dir, features, progress=progress)
    say(f"    {cached.samples} samples from {cached.scenarios} episodes -> {cache_dir}")
    cache = FeatureCache(cache_dir, expect=features)

    say(f"2/5 training a {plan.model.hidden}-wide planner for {plan.epochs} epochs (L1 + jerk + curvature + collision)")
    model_config = replace(plan.model, agent_features=features.agent_features, agent_repr=features.agent_repr,
                           map_features=features.map_features)
    config = TrainConfig(epochs=plan.epochs, batch_size=32, lr=2e-3, model=model_config, loss=LOSSES, device="cpu",
                         mirror=0.5, history_dropout=0.3)
    result = train(config, cache, out / "train", progress=progress, features=features.to_dict())
    checkpoint = result.checkpoint
    summary["train"] = {k: v for k, v in result.history[-1].items() if isinstance(v, float)}

    say("3/5 open loop on the held-out episodes")
    _, val = split_indices(cache, config.val_fraction, config.seed)
    summary["open_loop"] = open_loop_eval(result.model, cache, val, batch_size=64, dt=config.dt)
    ol = summary["open_loop"]
    say(f"    {ol['ol_frames']:.0f} frames: ADE@8s {ol.get('ol_ade_8s', np.nan):.2f} m, "
        f"FDE@8s {ol.get('ol_fde_8s', np.nan):.2f} m, OLS {ol.get('ol_ols', np.nan):.3f}")

    say(f"    closed loop in highway-env on fresh episodes: {', '.join(plan.eval_sources)}")
    sim = SimConfig(duration_s=plan.duration_s)
    runs: list[Path] = []
    summary["highway"] = {}
    for source in plan.eval_sources:
        env = source.split(":")[1]
        for policy in POLICIES:
            run_dir = out / "highway" / env / policy
            # highway-env drives its own car: the config's [vehicle] is for log replay
            rows, s = _simulate(policy, checkpoint, source, run_dir, sim, progress, replace(run_config, vehicle=None))
            summary["highway"][f"{env}/{policy}"] = _headline(s, ("crashed", "off_road", "progress_m", "ego_is_comfortable"))
            if policy in ("planner", "planner-raw"):
                runs.append(run_dir)

    logs = Path(data) if data is not None else DEFAULT_LOGS
    say(f"4/5 log replay on {logs}")
    if logs.exists():
        summary["log_replay"] = {}
        subset = _log_subset(logs, plan.log_scenarios, out / "logs")
        for policy in ("planner", "expert"):
            run_dir = out / "log_replay" / policy
            rows, s = _simulate(policy, checkpoint, str(subset), run_dir, sim, progress, run_config)
            summary["log_replay"][policy] = _headline(s, ("score", "no_ego_at_fault_collisions", "drivable_area_compliance", "ego_is_comfortable"))
            runs.append(run_dir)
    else:
        say(f"    no logs at {logs}: skipped (pass --data <ScenarioNet or Argoverse 2 folder>)")

    say("5/5 comfort and feasibility report")
    report = _report(runs, out / "report")
    summary["report"] = str(report)
    summary["seconds"] = time.perf_counter() - start
    write_json_atomic(out / "summary.json", summary)
    _print_summary(summary)
    say(f"report: {report}")
    return report


def _spec(policy: str, checkpoint: Path) -> PolicySpec:
    if policy == "planner":
        return PolicySpec(str(checkpoint), refine=True)
    if policy == "planner-raw":
        return PolicySpec(str(checkpoint), refine=False)
    return PolicySpec(policy)


def _simulate(
    policy: str, checkpoint: Path, source: str, run_dir: Path, sim: SimConfig, progress: bool, run_config: RunConfig
) -> tuple[list, dict]:
    """A simulate run that replaces the demo's own earlier one in `run_dir` (which `simulate` refuses
    when it ran on other scenarios: --quick and full demos drive different episodes)."""
    if (run_dir / "run.json").is_file():
        shutil.rmtree(run_dir)
    return run_simulations(_spec(policy, checkpoint), source, run_dir, sim, progress=progress, run_config=run_config)


def _headline(summary: dict, keys: tuple[str, ...]) -> dict:
    return {k: summary[k] for k in ("ok", "failed", *keys) if k in summary}


def _log_subset(logs: Path, count: int, folder: Path) -> Path:
    """A folder holding copies of the first `count` log files, so the run stays short (copies, not
    links: the readers refuse links that lead out of a log folder)."""
    from boxplan.scene.readers import read_scenarios

    if count >= 12:
        return logs
    folder.mkdir(parents=True, exist_ok=True)
    first = sorted(p for p in logs.rglob("*.pkl") if p.name not in ("dataset_summary.pkl", "dataset_mapping.pkl"))
    for old in folder.glob("*.pkl"):
        old.unlink()
    for i, path in enumerate(first[:count]):
        shutil.copyfile(path, folder / f"{i}_{path.name}")
    if not first:
        read_scenarios(logs)  # no pickles: let the reader say what it found
        return logs
    return folder


def _report(runs: list[Path], out: Path) -> Path:
    from boxplan.eval.report import build_report

    return build_report(runs, out).html


def _print_summary(summary: dict) -> None:
    print()
    print("boxplan demo summary")
    ol = summary["open_loop"]
    print(f"  open loop (held-out, 8 s): ADE {ol.get('ol_ade_8s', np.nan):.2f} m, FDE {ol.get('ol_fde_8s', np.nan):.2f} m, "
          f"miss rate {ol.get('ol_miss_rate_8s', np.nan):.2f}, OLS {ol.get('ol_ols', np.nan):.3f}")
    print(f"  {'highway-env closed loop':<34}{'crashed':>9}{'off road':>10}{'progress m':>12}{'comfort':>9}")
    for name, s in summary["highway"].items():
        print(f"  {name:<34}{s.get('crashed', np.nan):9.2f}{s.get('off_road', np.nan):10.2f}{s.get('progress_m', np.nan):12.1f}{s.get('ego_is_comfortable', np.nan):9.2f}")
    for name, s in summary.get("log_replay", {}).items():
        print(f"  log replay {name:<23} CLS {s.get('score', np.nan):.3f} (collisions {s.get('no_ego_at_fault_collisions', np.nan):.2f}, "
              f"drivable {s.get('drivable_area_compliance', np.nan):.2f}, comfort {s.get('ego_is_comfortable', np.nan):.2f})")
    print(f"  wall time {summary['seconds']:.0f} s")
