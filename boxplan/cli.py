"""The `boxplan` command."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {}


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
    if getattr(args, "stride", None):
        config = replace(config, sample=replace(config.sample, window_stride=args.stride))
    return config


@command("data cache")
def data_cache(args: argparse.Namespace) -> int:
    from boxplan.scene.cache import FeatureCache, build_cache
    from boxplan.scene.sources import load_scenarios

    config = feature_config_from(args)
    scenarios = load_scenarios(args.source, progress=not args.quiet)
    summary = build_cache(scenarios, args.out, config, shard_size=args.shard_size, progress=not args.quiet)
    cache = FeatureCache(args.out, expect=config)
    print(f"cache: {args.out} ({args.source}, agents as {config.agent_repr})")
    print(summary.text())
    if len(cache):
        batch = cache.get_batch(list(range(min(len(cache), 4))))
        print(f"first batch: {len(batch)} samples, agents {list(batch.agents.shape)}, map {list(batch.map_points.shape)}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="boxplan", description=__doc__)
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command")

    data = sub.add_parser("data", help="read driving logs and build feature caches")
    data_sub = data.add_subparsers(dest="data_command", required=True)
    cache = data_sub.add_parser("cache", help="write sharded features and a manifest")
    cache.add_argument("--source", required=True, help="a log file or folder, or highway-env:<env>:<episodes>")
    cache.add_argument("--out", required=True, type=Path, help="the cache folder to write")
    cache.add_argument("--config", type=Path, help="TOML with a [features] table (and [features.sample])")
    cache.add_argument("--agent-repr", choices=("bev", "image_boxes"), help="agent representation")
    cache.add_argument("--stride", type=int, help="steps between sliding-window t0s")
    cache.add_argument("--shard-size", type=int, default=512)
    cache.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser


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
    name = " ".join(x for x in (args.command, getattr(args, "data_command", None)) if x)
    try:
        return COMMANDS[name](args)
    except (ValueError, FileNotFoundError, OSError) as e:
        print(f"boxplan {name}: error: {e}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
