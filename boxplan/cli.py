"""The `boxplan` command."""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from boxplan.extras import MissingExtra

COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {}


def positive_int(text: str) -> int:
    """argparse type: an integer >= 1 (0 and negatives are refused, never taken as the default)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected an integer >= 1, got {text!r}")
    return value


def _finite_number(text: str, strict: bool) -> float:
    """argparse type body: a finite number > 0 (strict) or >= 0; nan, inf and text are refused."""
    bound = "> 0" if strict else ">= 0"
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number {bound}, got {text!r}") from None
    if not (math.isfinite(value) and (value > 0 if strict else value >= 0)):
        raise argparse.ArgumentTypeError(f"expected a finite number {bound}, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0 (nan, inf and negatives are refused)."""
    return _finite_number(text, strict=True)


def non_negative_float(text: str) -> float:
    """argparse type: a finite number >= 0."""
    return _finite_number(text, strict=False)


def command(name: str) -> Callable:
    def register(fn: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
        COMMANDS[name] = fn
        return fn

    return register


def feature_config_from(args: argparse.Namespace):
    """FeatureConfig from an optional TOML file (its [features] table) and flags."""
    from dataclasses import replace

    from boxplan.scene.features import FeatureConfig

    config = FeatureConfig.from_toml(args.config) if getattr(args, "config", None) else FeatureConfig()
    if getattr(args, "agent_repr", None):
        config = replace(config, agent_repr=args.agent_repr)
    if getattr(args, "stride", None) is not None:
        config = replace(config, sample=replace(config.sample, window_stride=args.stride))
    return config


def run_config_from(args: argparse.Namespace):  # noqa: ANN201
    """RunConfig from --config ([vehicle], [limits], [refine]); the defaults without it."""
    from boxplan.eval.run_config import RunConfig

    return RunConfig.from_toml(args.config) if getattr(args, "config", None) else RunConfig()


@command("data cache")
def data_cache(args: argparse.Namespace) -> int:
    from boxplan.scene.cache import FeatureCache, build_cache
    from boxplan.scene.sources import load_scenarios

    config = feature_config_from(args)
    scenarios = [s for source in args.source for s in load_scenarios(source, progress=not args.quiet)]
    summary = build_cache(scenarios, args.out, config, shard_size=args.shard_size, progress=not args.quiet)
    cache = FeatureCache(args.out, expect=config)
    print(f"cache: {args.out} ({', '.join(args.source)}, agents as {config.agent_repr})")
    print(summary.text())
    if len(cache):
        batch = cache.get_batch(list(range(min(len(cache), 4))))
        print(f"first batch: {len(batch)} samples, agents {list(batch.agents.shape)}, map {list(batch.map_points.shape)}")
    return 0


@command("train")
def train_command(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from boxplan.model import TrainConfig, describe, train
    from boxplan.model.network import PlannerNet
    from boxplan.scene.cache import open_caches

    config = TrainConfig.from_toml(args.config) if args.config else TrainConfig()
    cache = open_caches(args.data)
    features = cache.config
    model = replace(config.model, agent_features=features.agent_features, agent_repr=features.agent_repr,
                    map_features=features.map_features)
    config = replace(config, model=model)
    if args.epochs is not None:
        config = replace(config, epochs=args.epochs)
    print(describe(PlannerNet(config.model)))
    print(f"data: {', '.join(map(str, args.data))} ({len(cache)} samples, agents as {features.agent_repr})")
    result = train(config, cache, args.out, resume=args.resume, progress=not args.quiet, features=features.to_dict())
    last = result.history[-1] if result.history else {}
    print(f"checkpoint: {result.checkpoint}")
    if last:
        print("last epoch: " + ", ".join(f"{k} {v:.4g}" for k, v in last.items() if isinstance(v, float)))
    return 0


@command("simulate")
def simulate_command(args: argparse.Namespace) -> int:
    from boxplan.eval.pool import workqueue_numba
    from boxplan.eval.runner import PolicySpec, run_simulations
    from boxplan.eval.simulate import SimConfig
    from boxplan.model.perf import keep_freed_memory

    keep_freed_memory()  # a process of thousands of network calls: reuse freed blocks (model/perf.py)
    workqueue_numba()  # no spinning OpenMP thread beside torch's (boxplan.eval.pool)
    spec = PolicySpec(args.planner, refine=not args.no_refine)
    if spec.is_planner and not Path(args.planner).exists():
        raise FileNotFoundError(f"--planner {args.planner}: no such checkpoint (or use expert, constant-velocity, idm)")
    config = SimConfig(duration_s=args.duration, reactive=args.reactive)
    rows, summary = run_simulations(
        spec, args.scenarios, args.out, config, progress=not args.quiet, run_config=run_config_from(args),
        workers=args.workers, resume=args.resume, lockstep=args.lockstep, network_batch=0 if args.batch_network else 1,
        ray=args.ray is not None, ray_address=args.ray or None,
    )
    print(f"simulate: {summary['policy']} on {args.scenarios}: {summary['ok']} ok, {summary['failed']} failed")
    for key, value in summary.items():
        if isinstance(value, float):
            print(f"  {key:<34}{value:8.3f}")
    print(f"results: {Path(args.out) / 'results.csv'}")
    return 0 if summary["ok"] else 1


@command("evaluate")
def evaluate_command(args: argparse.Namespace) -> int:
    from boxplan.eval.evaluate import HORIZONS, last_line, run_evaluation
    from boxplan.eval.runner import PolicySpec

    spec = PolicySpec(args.planner, refine=not args.no_refine)
    if spec.is_planner and not Path(args.planner).exists():
        raise FileNotFoundError(f"--planner {args.planner}: no such checkpoint (or use expert, constant-velocity, idm)")
    rows, summary = run_evaluation(spec, args.scenarios, args.out, progress=not args.quiet)
    print(f"evaluate: {summary['policy']} on {args.scenarios}: {summary['ok']} ok, {summary['failed']} failed")
    for row in rows:
        if row["status"] == "failed":
            print(f"  failed: {row['scenario_id'] or row.get('source', '?')}: {row['error']}")
    for h in HORIZONS:
        name = f"{h:g}s"
        parts = [f"{k} {summary[f'{k}_{name}']:.3f}" for k in ("ade", "fde", "miss_rate") if summary.get(f"{k}_{name}") is not None]
        print(f"  @{name:<4}{summary.get(f'samples_{name}', 0):5d} samples  " + ", ".join(parts))
    if summary.get("ols") is not None:
        print(f"  OLS {summary['ols']:.3f} over {summary['ols_scenarios']} scenarios")
    print(f"results: {Path(args.out) / 'results.csv'}")
    print(last_line(summary))
    return 0 if summary["ok"] else 1


@command("ablate")
def ablate_cmd(args: argparse.Namespace) -> int:
    from boxplan.eval.ablation import ablate_command

    return ablate_command(
        args.grid, args.data, args.seeds, args.out, args.jobs, progress=not args.quiet,
        ray=args.ray is not None, ray_address=args.ray or None,
    )  # fmt: skip


@command("report")
def report_cmd(args: argparse.Namespace) -> int:
    from boxplan.eval.report import report_command

    if args.config is None:
        return report_command(args.run, args.out)
    config = run_config_from(args)  # the file's limits, and its vehicle for every run when it has one
    return report_command(args.run, args.out, limits=config.limits, params=config.vehicle)


@command("demo")
def demo_command(args: argparse.Namespace) -> int:
    from boxplan.eval.demo import run_demo

    run_demo(args.out, quick=args.quick, data=args.data, progress=not args.quiet, run_config=run_config_from(args))
    return 0


@command("perception render")
def perception_render(args: argparse.Namespace) -> int:
    import cv2

    from boxplan.perception import default_mosaic, draw_boxes, draw_grid
    from boxplan.scene.cache import write_bytes_atomic
    from boxplan.scene.image_boxes import image_box_features
    from boxplan.scene.readers import read_scenarios
    from boxplan.scene.samples import SampleConfig, build_sample

    scenarios = read_scenarios(args.scenario)
    if args.scenario_id:
        scenarios = [s for s in scenarios if s.scenario_id == args.scenario_id]
        if not scenarios:
            raise ValueError(f"{args.scenario}: no scenario with id {args.scenario_id!r}")
    scenario = scenarios[0]
    span = float(scenario.timestamps[-1] - scenario.timestamps[0])
    if args.t0 > span + 1e-6:
        raise ValueError(f"{args.scenario}: --t0 {args.t0} s is after the log's end ({span:.1f} s from its start)")
    index = scenario.index_at(scenario.timestamps[0] + args.t0)
    if not scenario.ego_valid[index]:
        raise ValueError(f"{args.scenario}: the ego is not valid at t0 = {args.t0} s")
    sample = build_sample(scenario, index, SampleConfig(agent_radius=args.radius, max_agents=256))
    features, visible = image_box_features(sample)
    mosaic = default_mosaic()
    image = draw_grid(mosaic.blank(), mosaic)
    ids = np.arange(len(sample.agent_ids))[:, None].repeat(features.shape[1], axis=1)
    image = draw_boxes(image, features[:, -1], visible[:, -1], ids[:, -1])
    ok, png = cv2.imencode(".png", image)
    if not ok:
        raise OSError(f"could not encode {args.out}")
    write_bytes_atomic(Path(args.out), png.tobytes())
    print(
        f"{args.out}: {scenario.scenario_id} at t0 = {sample.t0 - scenario.timestamps[0]:.1f} s, "
        f"{int(visible[:, -1].sum())} of {len(sample.agent_ids)} agents within {args.radius:.0f} m visible"
    )
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="boxplan", description=__doc__)
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    parser.add_argument("--debug", action="store_true", help=DEBUG_HELP)
    sub = parser.add_subparsers(dest="command")

    data = sub.add_parser("data", help="read driving logs and build feature caches")
    data_sub = data.add_subparsers(dest="data_command", required=True)
    cache = data_sub.add_parser("cache", help="write sharded features and a manifest")
    cache.add_argument("--source", required=True, action="append",
                       help="a log file or folder, or highway-env:<env>:<episodes>[:<seed>]; repeat for several")
    cache.add_argument("--out", required=True, type=Path, help="the cache folder to write")
    cache.add_argument("--config", type=Path, help="TOML with a [features] table (and [features.sample])")
    cache.add_argument("--agent-repr", choices=("bev", "image_boxes"), help="agent representation")
    cache.add_argument("--stride", type=positive_int, help="steps between sliding-window t0s")
    cache.add_argument("--shard-size", type=positive_int, default=512, help="samples per shard")
    cache.add_argument("--quiet", action="store_true", help="no progress bar")

    tr = sub.add_parser("train", help="train the planner network on a feature cache")
    tr.add_argument("--config", type=Path, help="TOML with [model], [train] and [loss] tables")
    tr.add_argument("--data", required=True, type=Path, action="append",
                    help="a feature cache (boxplan data cache); repeat to train on several as one")
    tr.add_argument("--out", required=True, type=Path, help="the run folder (checkpoints, history)")
    tr.add_argument("--resume", action="store_true", help="continue from the run folder's last checkpoint")
    tr.add_argument("--epochs", type=positive_int, help="override [train] epochs")
    tr.add_argument("--quiet", action="store_true", help="no progress bar")

    sim = sub.add_parser("simulate", help="closed-loop runs: log replay or highway-env")
    sim.add_argument("--planner", required=True, help="a checkpoint, or expert | constant-velocity | idm")
    sim.add_argument("--no-refine", action="store_true", help="drive the raw network plan (no QP)")
    sim.add_argument("--scenarios", required=True, help="a log file or folder, or highway-env:<env>:<episodes>")
    sim.add_argument("--out", required=True, type=Path, help="folder for results.csv / results.json")
    sim.add_argument("--duration", type=positive_float, default=15.0, help="simulated seconds per scenario")
    sim.add_argument("--reactive", action="store_true", help="IDM agents along their logged paths")
    sim.add_argument("--config", type=Path, help=RUN_CONFIG_HELP)
    sim.add_argument("--workers", type=positive_int, default=1, help="scenarios in this many processes (one torch thread each)")
    sim.add_argument("--resume", action="store_true", help="keep the finished rows of this same run in --out, run the rest")
    sim.add_argument("--lockstep", type=positive_int, default=1, help="log replays stepped together, planned in one batch (in each of the --workers)")
    sim.add_argument("--batch-network", action="store_true", help="with --lockstep: one network call a step (faster; plans move by ~1e-5 m)")
    sim.add_argument(
        "--ray", nargs="?", const="", default=None, metavar="ADDRESS",
        help="scenarios as Ray tasks on the cluster at ADDRESS ('auto': this machine's), or on a local one of --workers CPUs",
    )  # fmt: skip
    sim.add_argument("--quiet", action="store_true", help="no progress bar")

    ev = sub.add_parser("evaluate", help="open loop: plans from the logged past against the logged expert future")
    ev.add_argument("--planner", required=True, help="a checkpoint, or expert | constant-velocity | idm")
    ev.add_argument("--no-refine", action="store_true", help="score the raw network plan (no QP)")
    ev.add_argument("--scenarios", required=True, help="a log file or folder, or highway-env:<env>:<episodes>")
    ev.add_argument("--out", required=True, type=Path, help="folder for results.csv / results.json / summary.json")
    ev.add_argument("--quiet", action="store_true", help="no progress bar")

    ab = sub.add_parser("ablate", help="train and compare the variants of a loss-ablation grid")
    ab.add_argument("--grid", required=True, type=Path, help="TOML with [base] and [[variant]] tables")
    ab.add_argument("--data", required=True, type=Path, help="a feature cache (boxplan data cache)")
    ab.add_argument("--seeds", type=positive_int, default=3, help="training seeds per variant")
    ab.add_argument("--out", required=True, type=Path, help="runs, tables and the HTML page")
    ab.add_argument("--jobs", type=positive_int, default=1, help="runs in parallel processes")
    ab.add_argument(
        "--ray", nargs="?", const="", default=None, metavar="ADDRESS",
        help="runs as Ray tasks on the cluster at ADDRESS ('auto': this machine's), or on a local one of --jobs CPUs",
    )  # fmt: skip
    ab.add_argument("--quiet", action="store_true", help="no progress bar")

    rep = sub.add_parser("report", help="the comfort and feasibility report of simulate runs")
    rep.add_argument("--run", required=True, type=Path, action="append", help="a simulate output folder (repeatable)")
    rep.add_argument("--out", required=True, type=Path, help="folder for report.html, report.csv, report.json")
    rep.add_argument("--config", type=Path, help="TOML with [limits] (and [vehicle]) to check against; default: each run's run.json")

    demo = sub.add_parser("demo", help="record, train, evaluate and report, on highway-env (nothing to download)")
    demo.add_argument("--quick", action="store_true", help="a run of about a minute")
    demo.add_argument("--data", type=Path, help="real logs for log replay (default ../shared/data)")
    demo.add_argument("--out", type=Path, default=Path("runs/demo"), help="where everything goes")
    demo.add_argument("--quiet", action="store_true", help="no progress bars")
    demo.add_argument("--config", type=Path, help=RUN_CONFIG_HELP + " for the demo's log replay and report")

    perception = sub.add_parser("perception", help="the 8-camera mosaic and its 2D boxes")
    perception_sub = perception.add_subparsers(dest="perception_command", required=True)
    render = perception_sub.add_parser("render", help="draw the projected boxes on the blank mosaic")
    render.add_argument("--scenario", required=True, help="a log file or folder (its first scenario is used)")
    render.add_argument("--scenario-id", help="which scenario of the file or folder")
    render.add_argument("--t0", type=non_negative_float, required=True, help="seconds from the scenario's start")
    render.add_argument("--out", required=True, type=Path, help="PNG to write")
    render.add_argument("--radius", type=positive_float, default=80.0, help="agents within this many metres")
    _add_debug_flag(sub)
    return parser


DEBUG_HELP = "on an error, show the Python traceback"
RUN_CONFIG_HELP = "TOML with [vehicle], [limits] and [refine] tables (boxplan/eval/run_config.py)"


def _add_debug_flag(subparsers: argparse._SubParsersAction) -> None:
    """--debug after any (sub-)command too; SUPPRESS keeps a flag given before the command."""
    for parser in subparsers.choices.values():
        parser.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help=DEBUG_HELP)
        for action in parser._actions:
            if isinstance(action, argparse._SubParsersAction):
                _add_debug_flag(action)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        import boxplan

        print(boxplan.__version__)
        return 0
    if args.command is None:
        parser.print_help()
        return 2
    sub_command = getattr(args, f"{args.command}_command", None)
    name = " ".join(x for x in (args.command, sub_command) if x)
    try:
        return COMMANDS[name](args)
    except Exception as e:
        if args.debug:
            raise
        print(f"boxplan {name}: error: {error_text(e)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        if args.debug:
            raise
        print(f"boxplan {name}: interrupted", file=sys.stderr)
        return 130


# Errors that report bad input (files, configs, arguments) or a missing extra (its message has the
# pip line): their message is the whole story.
INPUT_ERRORS: tuple[type[Exception], ...] = (ValueError, OSError, MissingExtra)


def error_text(e: Exception) -> str:
    """One line for the user: the message of an input error; for anything else also its kind, and
    where to look further (a traceback is for --debug)."""
    if isinstance(e, INPUT_ERRORS):
        return str(e) or type(e).__name__
    return f"{type(e).__name__}: {e} (run with --debug for the traceback)"


if __name__ == "__main__":
    sys.exit(main())
