"""The ablation grid: a TOML file with a base training config, the variants that change it, and how to
evaluate them.

    [base.model]  [base.train]  [base.loss]   the TrainConfig tables every variant starts from
    [base.features]                           optional: changes to the --data cache's FeatureConfig
    [eval]                                    EvalConfig (closed-loop set size, duration, refiner, ...)
    [data]                                    DataConfig (how to rebuild the cache's scenarios)

    [[variant]]
    name = "l1+jerk"                          folder-safe, unique
    baseline = true                           at most one; the first variant when none says so
    loss = {jerk = 1e-5}                      overrides of [base.loss]; likewise model, train, features

A variant's `features` table changes the cache's FeatureConfig (`agent_repr`, or a `sample` sub-table);
a variant whose features differ from the cache's is trained on a cache rebuilt from the same sources.
Seeds come from `--seeds`, so `train.seed` is refused; the model's agent representation follows the
features, so `model.agent_repr` and `model.agent_features` are refused too.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import tomllib

from boxplan.model.train import TrainConfig
from boxplan.scene.features import FeatureConfig

TOP_LEVEL = ("base", "eval", "data", "variant")
BASE_TABLES = ("model", "train", "loss", "features")
VARIANT_KEYS = ("name", "baseline") + BASE_TABLES
RAW, REFINED, BOTH = "raw", "refined", "both"
DRIVE_MODES = (RAW, REFINED)
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}$")
REFUSED = {
    ("train", "seed"): "seeds come from --seeds",
    ("model", "agent_repr"): "it follows the features: use features = {agent_repr = ...}",
    ("model", "agent_features"): "it follows the features: use features = {agent_repr = ...}",
}


class GridError(ValueError):
    """An ablation grid that cannot be run; the message names the file, the variant and the key."""


@dataclass(frozen=True)
class EvalConfig:
    """How every run is evaluated.

    closed_loop_scenarios: scenarios per closed-loop source (highway-env: fresh episodes per env;
                           logs: the first of the validation split's scenarios).
    duration_s:            simulated seconds per closed-loop scenario.
    refine:                drive the QP-refined plan (true, as deployed), the raw network plan
                           (false), or "both": every run driven both ways on the same scenarios, its
                           closed-loop metrics keyed cl_<metric>@raw and cl_<metric>@refined.
    reactive:              log replay with IDM agents along their logged paths.
    batch_size:            samples per network call in the open-loop evaluation.
    seed_offset:           held-out highway-env episodes are recorded with seed + seed_offset.
    """

    closed_loop_scenarios: int = 3
    duration_s: float = 15.0
    refine: bool | str = True
    reactive: bool = False
    batch_size: int = 64
    seed_offset: int = 1000

    def __post_init__(self) -> None:
        for name in ("closed_loop_scenarios", "batch_size", "seed_offset"):
            value = getattr(self, name)
            low = 0 if name == "closed_loop_scenarios" else 1
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise GridError(f"[eval] {name} must be an integer >= {low}, got {value!r}")
        d = self.duration_s
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not 0 < d < math.inf:
            raise GridError(f"[eval] duration_s must be a finite number > 0 (seconds), got {d!r}")
        if not isinstance(self.reactive, bool):
            raise GridError(f"[eval] reactive must be true or false, got {self.reactive!r}")
        if not isinstance(self.refine, bool) and self.refine != BOTH:
            raise GridError(f'[eval] refine must be true, false or "{BOTH}", got {self.refine!r}')

    @property
    def modes(self) -> tuple[str, ...]:
        """The closed-loop drives of every run, in order: ("raw",), ("refined",) or both."""
        if self.refine == BOTH:
            return DRIVE_MODES
        return (REFINED,) if self.refine else (RAW,)


@dataclass(frozen=True)
class DataConfig:
    """Where the --data cache's scenarios come from, for caches rebuilt with other features.

    sources:             source specs (paths, highway-env:<env>:<episodes>[:<seed>]) that replace the
                         manifest's; by default they are read from the manifest.
    highway_duration_s:  the recording length of highway-env episodes (record_highway's duration_s,
                         20 s as `boxplan data cache` records them).
    """

    sources: tuple[str, ...] = ()
    highway_duration_s: float = 20.0

    def __post_init__(self) -> None:
        if not all(isinstance(s, str) and s for s in self.sources):
            raise GridError(f"[data] sources must be a list of non-empty strings, got {list(self.sources)!r}")
        d = self.highway_duration_s
        if isinstance(d, bool) or not isinstance(d, (int, float)) or not 0 < d < math.inf:
            raise GridError(f"[data] highway_duration_s must be a finite number > 0 (seconds), got {d!r}")


@dataclass(frozen=True)
class Variant:
    """One row of the ablation. train: the resolved TrainConfig (seed 0; each run sets its own);
    features: changes to the --data cache's FeatureConfig ({} = the cache as it is)."""

    name: str
    baseline: bool
    train: TrainConfig
    features: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class AblationGrid:
    variants: tuple[Variant, ...]
    eval: EvalConfig
    data: DataConfig
    where: str = "grid"

    @property
    def baseline(self) -> Variant:
        return next(v for v in self.variants if v.baseline)

    def variant(self, name: str) -> Variant:
        for v in self.variants:
            if v.name == name:
                return v
        raise KeyError(name)


def _table(value: Any, where: str) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise GridError(f"{where} must be a table, got {type(value).__name__} {value!r}")
    return value


def _merge(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    """Recursive dict merge: tables merge key by key, anything else replaces."""
    out = dict(base)
    for k, v in override.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def merge_features(config: FeatureConfig, changes: dict[str, Any], where: str = "features") -> FeatureConfig:
    """`config` with `changes` ({"agent_repr": ..., "sample": {...}}) applied; unknown keys refused."""
    try:
        return FeatureConfig.from_dict(_merge(config.to_dict(), changes), where=where)
    except (TypeError, ValueError) as e:
        raise GridError(f"{where}: {e}") from e


def _check_refused(tables: dict[str, dict[str, Any]], where: str) -> None:
    for (table, key), why in REFUSED.items():
        if key in tables.get(table, {}):
            raise GridError(f"{where}: {table}.{key} cannot be set in an ablation grid ({why})")


def _resolve_variant(
    index: int, raw: Any, base: dict[str, dict[str, Any]], where: str
) -> tuple[Variant, bool]:
    """A [[variant]] entry -> (Variant with baseline False, whether it said baseline = true)."""
    raw = _table(raw, f"{where} [[variant]] #{index + 1}")
    name = raw.get("name")
    if not isinstance(name, str) or not NAME_PATTERN.match(name):
        raise GridError(
            f"{where} [[variant]] #{index + 1}: name must be 1-64 letters, digits or _ . + - "
            f"(it names the run folder), got {name!r}"
        )
    here = f"{where} variant {name!r}"
    unknown = sorted(set(raw) - set(VARIANT_KEYS))
    if unknown:
        raise GridError(f"{here}: unknown key(s) {unknown}; known: {list(VARIANT_KEYS)}")
    baseline = raw.get("baseline", False)
    if not isinstance(baseline, bool):
        raise GridError(f"{here}: baseline must be true or false, got {baseline!r}")
    tables = {t: _table(raw.get(t, {}), f"{here} {t}") for t in BASE_TABLES}
    _check_refused(tables, here)
    merged = {t: _merge(base.get(t, {}), tables[t]) for t in BASE_TABLES}
    merge_features(FeatureConfig(), merged["features"], where=f"{here} features")  # keys and values
    try:
        train = TrainConfig.from_dict({t: merged[t] for t in ("model", "train", "loss")}, where=here)
    except (TypeError, ValueError) as e:
        raise GridError(str(e) if here in str(e) else f"{here}: {e}") from e
    return Variant(name=name, baseline=False, train=train, features=merged["features"]), baseline


def _dataclass_from(cls: type, raw: Any, where: str):
    raw = _table(raw, where)
    known = [f.name for f in fields(cls)]
    unknown = sorted(set(raw) - set(known))
    if unknown:
        raise GridError(f"{where}: unknown key(s) {unknown}; known: {known}")
    if cls is DataConfig and "sources" in raw:
        if not isinstance(raw["sources"], list):
            raise GridError(f"{where}: sources must be a list of strings, got {raw['sources']!r}")
        raw = {**raw, "sources": tuple(raw["sources"])}
    try:
        return cls(**raw)
    except GridError as e:
        raise GridError(f"{where}: {e}") from e


def grid_from_dict(data: dict[str, Any], where: str = "grid") -> AblationGrid:
    """Validate and resolve a parsed grid (see the module docstring); GridError names what is wrong."""
    unknown = sorted(set(data) - set(TOP_LEVEL))
    if unknown:
        raise GridError(f"{where}: unknown table(s) {unknown}; known: {list(TOP_LEVEL)}")
    base_raw = _table(data.get("base", {}), f"{where} [base]")
    bad = sorted(set(base_raw) - set(BASE_TABLES))
    if bad:
        raise GridError(f"{where} [base]: unknown table(s) {bad}; known: {list(BASE_TABLES)}")
    base = {t: _table(base_raw.get(t, {}), f"{where} [base.{t}]") for t in BASE_TABLES}
    _check_refused(base, f"{where} [base]")
    entries = data.get("variant")
    if not isinstance(entries, list) or not entries:
        raise GridError(f"{where}: no [[variant]] entries (at least one, the baseline, is needed)")
    resolved = [_resolve_variant(i, raw, base, where) for i, raw in enumerate(entries)]
    names = [v.name for v, _ in resolved]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise GridError(f"{where}: variant name(s) {duplicates} used more than once")
    flagged = [v.name for v, is_base in resolved if is_base]
    if len(flagged) > 1:
        raise GridError(f"{where}: more than one variant says baseline = true: {flagged}; exactly one may")
    baseline = flagged[0] if flagged else names[0]
    variants = tuple(replace(v, baseline=v.name == baseline) for v, _ in resolved)
    return AblationGrid(
        variants=variants,
        eval=_dataclass_from(EvalConfig, data.get("eval", {}), f"{where} [eval]"),
        data=_dataclass_from(DataConfig, data.get("data", {}), f"{where} [data]"),
        where=where,
    )


def load_grid(path: str | Path) -> AblationGrid:
    """Read and validate a grid TOML file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such grid file")
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise GridError(f"{path}: not valid TOML ({e})") from e
    return grid_from_dict(data, where=str(path))


__all__ = [
    "BOTH",
    "DRIVE_MODES",
    "AblationGrid",
    "DataConfig",
    "EvalConfig",
    "GridError",
    "Variant",
    "grid_from_dict",
    "load_grid",
    "merge_features",
]
