"""The data side of an ablation: which sources built the --data cache, caches rebuilt with another
feature config, and the held-out scenarios of the closed loop.

A cache's manifest lists `Scenario.source` of its scenarios: a path for logs, `highway-env:<env>` for
highway-env recordings (whose episode count and seed are read back from the scenario ids that
record_highway writes, `highway-env/<env>/seed-<seed>/episode-<k>`). A full spec
`highway-env:<env>:<episodes>[:<seed>]` is used as it is.
"""

from __future__ import annotations

import hashlib
import json
import re
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from boxplan.eval.ablation.grid import DataConfig, GridError
from boxplan.scene.cache import MANIFEST, CacheError, FeatureCache, build_cache
from boxplan.scene.features import FeatureConfig
from boxplan.scene.scenario import Scenario
from boxplan.scene.sources import HIGHWAY_PREFIX, HighwaySource, parse_highway

HIGHWAY_ID = re.compile(r"^highway-env/(?P<env>[^/]+)/seed-(?P<seed>\d+)/episode-(?P<k>\d+)$")


def digest(data: Any, length: int = 12) -> str:
    """A short sha256 of `data` as canonical JSON (sorted keys)."""
    text = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:length]


def _highway_specs(env: str, scenario_ids: list[str]) -> list[str]:
    """highway-env:<env>:<n>:<seed> for each recording seed among the ids of `env`'s episodes."""
    per_seed: Counter[int] = Counter()
    for sid in scenario_ids:
        m = HIGHWAY_ID.match(sid)
        if m and m["env"] == env:
            per_seed[int(m["seed"])] += 1
    if not per_seed:
        raise GridError(
            f"the cache lists source {HIGHWAY_PREFIX}{env} but none of its scenario ids reads "
            f"highway-env/{env}/seed-<seed>/episode-<k>; name the sources in the grid's [data] sources"
        )
    return [f"{HIGHWAY_PREFIX}{env}:{n}:{seed}" for seed, n in sorted(per_seed.items())]


def source_specs(manifest: dict[str, Any], data: DataConfig) -> list[str]:
    """The source specs that rebuild the cache's scenarios (the grid's [data] sources when given)."""
    if data.sources:
        return list(data.sources)
    specs: list[str] = []
    for source in manifest.get("sources", []):
        if not source.startswith(HIGHWAY_PREFIX):
            specs.append(source)
        elif source.count(":") >= 2 and parse_highway(source) is not None:
            specs.append(source)  # a full spec
        else:
            specs += _highway_specs(source[len(HIGHWAY_PREFIX) :], list(manifest.get("scenario_ids", [])))
    if not specs:
        raise GridError("the cache's manifest lists no sources; name them in the grid's [data] sources")
    return specs


def load_source(spec: str, data: DataConfig, progress: bool) -> list[Scenario]:
    """The scenarios of one spec; highway-env episodes are recorded `data.highway_duration_s` long."""
    highway = parse_highway(spec)
    if highway is not None:
        from boxplan.scene.readers.highway import record_highway

        return record_highway(
            highway.env, highway.episodes, seed=highway.seed, duration_s=float(data.highway_duration_s),
            progress=progress,
        )
    from boxplan.scene.readers import read_scenarios

    return list(read_scenarios(spec))


def _in_manifest_order(scenarios: list[Scenario], ids: list[str]) -> list[Scenario]:
    """The loaded scenarios reordered as the cache lists them (so splits by scenario index agree)."""
    if len(set(ids)) != len(ids):
        return scenarios
    by_id: dict[str, Scenario] = {}
    for s in scenarios:
        by_id.setdefault(s.scenario_id, s)
    missing = [i for i in ids if i not in by_id]
    if missing:
        raise CacheError(f"rebuilding the cache: scenario(s) {missing[:5]} of the cache are not in its sources")
    return [by_id[i] for i in ids]


def variant_cache(
    cache: FeatureCache, features: FeatureConfig, root: Path, data: DataConfig, progress: bool = True
) -> Path:
    """The cache for `features`: the --data cache itself when its config is the same, else one built
    once from the same scenarios under root / <hash>, and checked to hold the same scenarios."""
    if features == cache.config:
        return cache.path
    ids = cache.scenario_ids
    specs = source_specs(cache.manifest, data)
    path = root / digest({"features": features.to_dict(), "sources": specs, "scenario_ids": ids})
    if (path / MANIFEST).exists():
        try:
            FeatureCache(path, expect=features)
            return path
        except CacheError:
            pass  # rebuilt below
    scenarios = [s for spec in specs for s in load_source(spec, data, progress)]
    build_cache(_in_manifest_order(scenarios, ids), path, features, progress=progress)
    rebuilt = FeatureCache(path, expect=features)
    if rebuilt.scenario_ids != ids:
        raise CacheError(
            f"{path}: the rebuilt cache holds other scenarios than {cache.path} "
            f"({len(rebuilt.scenario_ids)} vs {len(ids)}); name the sources in the grid's [data] sources"
        )
    if features.sample == cache.config.sample and not np.array_equal(rebuilt.sample_keys(), cache.sample_keys()):
        raise CacheError(
            f"{path}: the rebuilt cache's samples differ from {cache.path}'s (other scenario lengths: "
            f"for highway-env recordings set the grid's [data] highway_duration_s to the recording's)"
        )
    return path


@dataclass(frozen=True)
class ClosedLoopPlan:
    """What a run drives closed loop. highway: specs of fresh episodes no training run saw;
    log_sources: paths whose validation-split scenarios (per seed) are replayed; scenarios: how many."""

    highway: tuple[str, ...]
    log_sources: tuple[str, ...]
    scenarios: int


def closed_loop_plan(specs: list[str], scenarios: int, seed_offset: int) -> ClosedLoopPlan:
    """Held-out highway-env episodes (the recording seed + seed_offset, moved on while it collides with
    a training seed of that env) and the log sources."""
    highway: list[HighwaySource] = []
    logs: list[str] = []
    for spec in specs:
        h = parse_highway(spec)
        if h is None:
            logs.append(spec)
        else:
            highway.append(h)
    seen = {(h.env, h.seed) for h in highway}
    out = []
    for h in highway:
        seed = h.seed + seed_offset
        while (h.env, seed) in seen:
            seed += seed_offset
        spec = f"{HIGHWAY_PREFIX}{h.env}:{scenarios}:{seed}"
        if scenarios > 0 and spec not in out:
            out.append(spec)
    return ClosedLoopPlan(tuple(out), tuple(logs) if scenarios > 0 else (), scenarios)


__all__ = ["ClosedLoopPlan", "closed_loop_plan", "digest", "load_source", "source_specs", "variant_cache"]
