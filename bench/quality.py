"""Does the planner drive? Open loop and log replay on whole logs held out from training, and highway-env
episodes on seeds never recorded for training, beside constant velocity and the expert.

    python bench/quality.py [--checkpoint runs/x/last.pt] [--config configs/train.toml] [--data ../shared/data]
                            [--highway-episodes N] [--out runs/quality]

Without --checkpoint it trains the recipe (`--config`, its [features] for the cache) on the training
logs under --data (with `--highway-episodes N`, also on N highway-env expert episodes per env, seeds 0
up, as one data set) and keeps it under --out (runs/quality/). The held-out logs (HELD_OUT, whole scenes) are never
cached for training; a --checkpoint must likewise have been trained without them. Log replay and
highway-env drive the refined plan with the yield guard, as deployed. highway-env episodes use seeds from HIGHWAY_SEED on, past
any `boxplan data cache` recording of this project (seeds 0 up); highway-env attributes no fault, so every
ego crash there counts as at fault. Each env's table has the planner beside highway-env's expert, constant
velocity and IDM on the same seeds, scored by `boxplan.eval.metrics.highway_score` (nuPlan's arithmetic
on a crash, leaving the road, progress against the expert's on the seed, comfort). The last line:

    quality: open-loop ADE@8s <m> m (<r>x constant velocity), log replay <s> (<q>x expert), highway-env at-fault <n> of <N> episodes
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
HELD_OUT = ("scenarionet/nuscenes_4", "av2/sensor_logs/7fab2350-7eaf-3b7e-a39d-6937a4c1bede")
"""Whole logs held out from training: nuScenes scene-1094 (a drive with a right turn) and scene-1100
(the ego stands), and one Argoverse 2 sensor log."""
TRAINING = ("scenarionet/nuscenes_0", "scenarionet/nuscenes_1", "scenarionet/nuscenes_2",
            "av2/sensor_logs/3b3570b4-7b0b-3268-a571-b0889dbf40b6",
            "av2/sensor_logs/3bffdcff-c3a7-38b6-a0f2-64196d130958",
            "av2/motion_forecasting/0a1e6f0a-1817-4a98-b02e-db8c9327d151")  # fmt: skip
HIGHWAY = ("highway-v0", "merge-v0", "roundabout-v0", "intersection-v0")
HIGHWAY_SEED = 5000
BASELINES = (("expert", "expert"), ("constant velocity", "constant-velocity"), ("idm", "idm"))
"""What the planner is measured beside, in log replay and in highway-env (the same seeds)."""
HIGHWAY_TRAINING = 0
"""highway-env expert episodes per env recorded for training (seeds 0 up) and trained on with the logs
(`--highway-episodes`); the recipe trains on the logs alone."""


def logs(data: Path, parts: tuple[str, ...]) -> list[Path]:
    paths = [data / part for part in parts]
    for path in paths:
        if not path.exists():
            raise SystemExit(f"quality: {path} not found (the shared logs live in ../shared/data)")
    return paths


def train_recipe(config: Path, data: Path, highway_episodes: int, out: Path) -> Path:
    """Cache the training logs (and highway-env expert recordings, seeds from 0, `highway_episodes` per env)
    with the recipe's [features], train on them together under `nice` (shared cores)."""
    from boxplan.scene.cache import build_cache
    from boxplan.scene.features import FeatureConfig
    from boxplan.scene.readers import read_scenarios
    from boxplan.scene.sources import load_scenarios

    features = FeatureConfig.from_toml(config)
    caches = [out / "cache"]
    scenarios = [s for path in logs(data, TRAINING) for s in read_scenarios(path)]
    print(build_cache(scenarios, caches[0], features, progress=False).text(), flush=True)
    if highway_episodes:
        caches.append(out / "highway_cache")
        recorded = [s for env in HIGHWAY for s in load_scenarios(f"highway-env:{env}:{highway_episodes}:0", progress=False)]
        print(build_cache(recorded, caches[1], features, progress=False).text(), flush=True)
    run = out / "train"
    cmd = ["nice", "-n", "10", sys.executable, "-m", "boxplan.cli", "train", "--config", str(config),
           "--out", str(run), "--quiet"]
    for cache in caches:
        cmd += ["--data", str(cache)]
    subprocess.run(cmd, check=True, cwd=REPO)
    return run / "last.pt"


def open_loop(policy: str, sources: list[Path], work: Path) -> tuple[float, int]:
    """(ADE@8s over every held-out sample with the full 8 s, that sample count)."""
    from boxplan.eval.evaluate import run_evaluation
    from boxplan.eval.runner import PolicySpec

    total = count = 0
    for i, source in enumerate(sources):
        _, summary = run_evaluation(PolicySpec(policy, refine=False), str(source), work / f"ol_{i}", progress=False)
        n = summary.get("samples_8s", 0)
        if n:
            total, count = total + summary["ade_8s"] * n, count + n
    return (total / count if count else math.nan), count


def closed_loop(policy: str, sources: list[str], work: Path) -> list[dict]:
    """The rows that ran (refined plans, as deployed), over every source."""
    from boxplan.eval.runner import PolicySpec, run_simulations

    rows = []
    for i, source in enumerate(sources):
        got, _ = run_simulations(PolicySpec(policy, refine=True), source, work / f"cl_{i}", progress=False)
        rows += [r for r in got if r["status"] == "ok"]
    return rows


def mean(values: list[float]) -> float:
    return sum(values) / len(values) if values else math.nan


def episode_score(row: dict, expert_progress: float) -> float:
    """A highway-env row's closed-loop score against the expert's progress on its seed."""
    from boxplan.eval.metrics import highway_score

    return float(highway_score(row.get("crashed", 0), row.get("off_road", 0), row["progress_m"], expert_progress,
                               row.get("ego_is_comfortable", 0.0)))


def at_fault(row: dict) -> bool:
    return row.get("no_ego_at_fault_collisions", 1.0) < 1.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", help="a trained planner; default: train --config first")
    parser.add_argument("--config", default=str(REPO / "configs" / "train.toml"))
    parser.add_argument("--data", default=str(REPO.parent / "shared" / "data"))
    parser.add_argument("--episodes", type=int, default=5, help="highway-env evaluation episodes per env")
    parser.add_argument("--highway-episodes", type=int, default=HIGHWAY_TRAINING,
                        help="highway-env expert episodes per env recorded for training (0: logs only)")
    parser.add_argument("--out", default=str(REPO / "runs" / "quality"), help="where the caches and the run go")
    args = parser.parse_args()
    data = Path(args.data)
    work = Path(tempfile.mkdtemp(prefix="boxplan-quality-"))
    checkpoint = (Path(args.checkpoint) if args.checkpoint
                  else train_recipe(Path(args.config), data, args.highway_episodes, Path(args.out)))
    held_out = logs(data, HELD_OUT)

    ade, n = open_loop(str(checkpoint), held_out, work / "planner")
    cv_ade, _ = open_loop("constant-velocity", held_out, work / "cv")
    print(f"open loop on {n} held-out samples: ADE@8s planner {ade:.3f} m, constant velocity {cv_ade:.3f} m")

    scores = {}
    for name, policy in (("planner", str(checkpoint)), *BASELINES):
        rows = closed_loop(policy, [str(p) for p in held_out], work / name.replace(" ", "_"))
        scores[name] = mean([r["score"] for r in rows])
        print(f"log replay {name:<18} score {scores[name]:.3f}  progress {mean([r['progress_m'] for r in rows]):6.1f} m"
              f"  at-fault {sum(map(at_fault, rows))} of {len(rows)}")
    score, expert = scores["planner"], scores["expert"]

    faults = episodes = 0
    for env in HIGHWAY:
        source = f"highway-env:{env}:{args.episodes}:{HIGHWAY_SEED}"
        runs = {name: closed_loop(policy, [source], work / f"{env}_{name.replace(' ', '_')}") for name, policy in
                (("planner", str(checkpoint)), *BASELINES)}
        expert_progress = {r["scenario_id"]: r["progress_m"] for r in runs["expert"]}
        for name, rows in runs.items():
            crashes = sum(int(r.get("crashed", 0)) for r in rows)
            env_score = mean([episode_score(r, expert_progress[r["scenario_id"]]) for r in rows
                              if r["scenario_id"] in expert_progress])
            print(f"highway-env {env:<16} {name:<18} crashed {crashes}  off road {sum(int(r.get('off_road', 0)) for r in rows)} "
                  f"of {len(rows)}  progress {mean([r['progress_m'] for r in rows]):6.1f} m  score {env_score:.3f}")
            if name == "planner":
                faults, episodes = faults + crashes, episodes + len(rows)
    ratio = ade / cv_ade if cv_ade else math.nan
    q = score / expert if expert else math.nan
    print(f"quality: open-loop ADE@8s {ade:.3f} m ({ratio:.2f}x constant velocity), log replay {score:.3f} "
          f"({q:.2f}x expert), highway-env at-fault {faults} of {episodes} episodes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
