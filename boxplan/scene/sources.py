"""One string names where scenarios come from: a path to logs, or `highway-env:<env>:<episodes>`."""

from __future__ import annotations

from dataclasses import dataclass

from boxplan.scene.scenario import Scenario

HIGHWAY_PREFIX = "highway-env:"


@dataclass(frozen=True)
class HighwaySource:
    env: str
    episodes: int
    seed: int = 0


def parse_highway(source: str) -> HighwaySource | None:
    """`highway-env:<env>:<episodes>[:<seed>]` -> HighwaySource; any other string -> None."""
    if not source.startswith(HIGHWAY_PREFIX):
        return None
    parts = source[len(HIGHWAY_PREFIX) :].split(":")
    if len(parts) not in (2, 3) or not all(p.strip() for p in parts):
        raise ValueError(f"source {source!r}: expected highway-env:<env>:<episodes>[:<seed>]")
    try:
        numbers = [int(p) for p in parts[1:]]
    except ValueError as e:
        raise ValueError(f"source {source!r}: episodes and seed must be integers") from e
    if numbers[0] < 1:
        raise ValueError(f"source {source!r}: episodes must be at least 1")
    return HighwaySource(parts[0], *numbers)


def load_scenarios(source: str, progress: bool = True) -> list[Scenario]:
    """All scenarios of `source` (a file or folder of logs, or a highway-env recording spec)."""
    highway = parse_highway(source)
    if highway is not None:
        from boxplan.scene.readers.highway import record_highway

        return record_highway(highway.env, highway.episodes, seed=highway.seed, progress=progress)
    from boxplan.scene.readers import read_scenarios

    return list(read_scenarios(source))
