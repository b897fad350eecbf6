"""On-disk feature cache: sharded .npy arrays plus a manifest, so training never re-reads raw logs.

Layout::

    <dir>/manifest.json          sources, feature config, counts, shards
    <dir>/shard_00000/<field>.npy  Batch fields stacked over the shard's samples, padded to the shard's
                                   largest agent and map counts; plus scenario_index.npy and t0_index.npy

Arrays are memory-mapped on read (no pickles anywhere: np.load(allow_pickle=False)). Every file is
written to a temporary name and renamed, and the manifest is written last, so an interrupted run
leaves no cache that looks complete.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import boxplan
from boxplan.scene.batch import Batch
from boxplan.scene.features import (
    AGENT_FIELDS,
    MAP_FIELDS,
    FeatureConfig,
    batch_from_arrays,
    sample_arrays,
    stack_arrays,
)
from boxplan.scene.samples import iter_samples
from boxplan.scene.scenario import Scenario

MANIFEST = "manifest.json"
FORMAT_VERSION = 1


class CacheError(ValueError):
    """A feature cache is missing, incomplete or built with another feature config."""


@dataclass(frozen=True)
class CacheSummary:
    scenarios: int
    samples: int
    agents_per_sample: float
    map_elements_per_sample: float
    skipped: tuple[str, ...]

    def text(self) -> str:
        lines = [
            f"scenarios: {self.scenarios}",
            f"samples: {self.samples}",
            f"agents per sample: {self.agents_per_sample:.1f}",
            f"map elements per sample: {self.map_elements_per_sample:.1f}",
        ]
        if self.skipped:
            lines.append(f"skipped: {len(self.skipped)} ({'; '.join(self.skipped[:5])})")
        return "\n".join(lines)


def write_json_atomic(path: Path, data: Any) -> None:
    """Write `data` as JSON to `path` through a temporary file in the same folder."""
    write_bytes_atomic(path, json.dumps(data, indent=2).encode())


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write `data` to `path` through a temporary file in the same folder, then rename it into place.
    The file gets the usual permissions (0666 less the umask), not mkstemp's private 0600."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _save_npy_atomic(path: Path, a: np.ndarray) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        np.save(f, a, allow_pickle=False)
    os.replace(tmp, path)


class CacheWriter:
    """Accumulates samples and writes a shard every `shard_size` samples."""

    def __init__(self, out_dir: str | Path, config: FeatureConfig, shard_size: int = 512):
        self.out = Path(out_dir)
        self.config = config
        self.shard_size = shard_size
        self.pending: list[dict[str, np.ndarray]] = []
        self.shards: list[dict[str, Any]] = []
        self.scenario_ids: list[str] = []
        self.sources: list[str] = []
        self.skipped: list[str] = []
        self.agent_total = 0
        self.map_total = 0
        if (self.out / MANIFEST).exists():
            (self.out / MANIFEST).unlink()  # the old cache is no longer complete
        for old in self.out.glob("shard_*"):
            shutil.rmtree(old)
        self.out.mkdir(parents=True, exist_ok=True)

    @property
    def num_samples(self) -> int:
        return sum(s["samples"] for s in self.shards) + len(self.pending)

    def add_scenario(self, scenario: Scenario) -> int:
        """Add every sliding-window sample of `scenario`; returns how many."""
        index = len(self.scenario_ids)
        self.scenario_ids.append(scenario.scenario_id)
        if scenario.source not in self.sources:
            self.sources.append(scenario.source)
        count = 0
        for sample in iter_samples(scenario, self.config.sample):
            arrays = sample_arrays(sample, self.config)
            arrays["scenario_index"] = np.array(index, dtype=np.int64)
            arrays["t0_index"] = np.array(sample.t0_index, dtype=np.int64)
            self.agent_total += len(sample.agents_type)
            self.map_total += len(sample.map_types)
            self.pending.append(arrays)
            count += 1
            if len(self.pending) >= self.shard_size:
                self._flush()
        return count

    def skip(self, reason: str) -> None:
        self.skipped.append(reason)

    def _flush(self) -> None:
        if not self.pending:
            return
        shard_dir = self.out / f"shard_{len(self.shards):05d}"
        shard_dir.mkdir(exist_ok=True)
        stacked = stack_arrays(self.pending)
        for name, a in stacked.items():
            _save_npy_atomic(shard_dir / f"{name}.npy", a)
        self.shards.append({"dir": shard_dir.name, "samples": len(self.pending)})
        self.pending = []

    def finish(self) -> CacheSummary:
        self._flush()
        n = self.num_samples
        summary = CacheSummary(
            scenarios=len(self.scenario_ids),
            samples=n,
            agents_per_sample=self.agent_total / max(n, 1),
            map_elements_per_sample=self.map_total / max(n, 1),
            skipped=tuple(self.skipped),
        )
        write_json_atomic(
            self.out / MANIFEST,
            {
                "format_version": FORMAT_VERSION,
                "boxplan_version": boxplan.__version__,
                "sources": self.sources,
                "feature_config": self.config.to_dict(),
                "scenario_ids": self.scenario_ids,
                "shards": self.shards,
                "counts": {
                    "scenarios": summary.scenarios,
                    "samples": summary.samples,
                    "agents_per_sample": summary.agents_per_sample,
                    "map_elements_per_sample": summary.map_elements_per_sample,
                    "skipped": list(summary.skipped),
                },
            },
        )
        return summary


def build_cache(
    scenarios: Iterable[Scenario],
    out_dir: str | Path,
    config: FeatureConfig = FeatureConfig(),
    shard_size: int = 512,
    progress: bool = True,
) -> CacheSummary:
    """Write the features of every sample of `scenarios` to `out_dir`; a scenario too short for one
    window is skipped (and listed in the summary), never an error."""
    from tqdm import tqdm

    writer = CacheWriter(out_dir, config, shard_size)
    bar = tqdm(scenarios, desc="caching", unit="scenario", disable=not progress)
    for scenario in bar:
        if writer.add_scenario(scenario) == 0:
            writer.skip(f"{scenario.scenario_id}: shorter than one {config.sample.window}-step window")
        bar.set_postfix(samples=writer.num_samples)
    return writer.finish()


def config_differences(a: dict[str, Any], b: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted names of the fields whose values differ between two nested config dicts."""
    out = []
    for key in sorted(set(a) | set(b)):
        name = f"{prefix}{key}"
        va, vb = a.get(key), b.get(key)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += config_differences(va, vb, name + ".")
        elif va != vb:
            out.append(f"{name}: cache has {va!r}, expected {vb!r}")
    return out


class FeatureCache:
    """A feature cache opened for reading: `len(cache)` samples and `get_batch(indices) -> Batch`."""

    def __init__(self, path: str | Path, expect: FeatureConfig | None = None):
        self.path = Path(path)
        manifest_path = self.path / MANIFEST
        if not manifest_path.exists():
            raise CacheError(f"{self.path}: no {MANIFEST}: not a feature cache, or an unfinished one")
        try:
            self.manifest = json.loads(manifest_path.read_text())
            self.config = FeatureConfig.from_dict(self.manifest["feature_config"])
        except (json.JSONDecodeError, KeyError, TypeError) as e:
            raise CacheError(f"{manifest_path}: unreadable manifest ({e})") from e
        if expect is not None:
            diff = config_differences(self.manifest["feature_config"], expect.to_dict())
            if diff:
                raise CacheError(f"{self.path} was built with another feature config: " + "; ".join(diff))
        self._shards = [self._open_shard(s["dir"]) for s in self.manifest["shards"]]
        sizes = [s["samples"] for s in self.manifest["shards"]]
        self._offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)

    def _open_shard(self, name: str) -> dict[str, np.ndarray]:
        shard = {}
        for f in sorted((self.path / name).glob("*.npy")):
            shard[f.stem] = np.load(f, mmap_mode="r", allow_pickle=False)
        if "target" not in shard:
            raise CacheError(f"{self.path / name}: shard has no arrays")
        return shard

    def __len__(self) -> int:
        return int(self._offsets[-1])

    @property
    def scenario_ids(self) -> list[str]:
        return list(self.manifest["scenario_ids"])

    def sample_keys(self) -> np.ndarray:
        """[S, 2] int64 (scenario index, t0 index) of every sample, in cache order."""
        return np.concatenate(
            [np.stack([s["scenario_index"], s["t0_index"]], axis=-1) for s in self._shards]
        ).astype(np.int64)

    def get_batch(self, indices: np.ndarray | list[int]) -> Batch:
        """The samples at `indices` (any order, any shards) as one Batch, padded to their largest counts."""
        idx = np.asarray(indices, dtype=np.int64)
        if idx.ndim != 1 or len(idx) == 0 or idx.min() < 0 or idx.max() >= len(self):
            raise IndexError(f"indices must be a non-empty 1-D array within [0, {len(self)})")
        shard_of = np.searchsorted(self._offsets, idx, side="right") - 1
        parts = []
        for s in np.unique(shard_of):
            rows = idx[shard_of == s] - self._offsets[s]
            shard = self._shards[s]
            parts.append({k: np.asarray(v[rows]) for k, v in shard.items() if k in _BATCH_FIELDS})
        arrays = _merge(parts)
        order = np.argsort(np.argsort(shard_of, kind="stable"), kind="stable")
        return batch_from_arrays({k: v[order] for k, v in arrays.items()})


_BATCH_FIELDS = frozenset(
    ("ego_history", "ego_history_mask", "ego_state", "target", "target_mask") + AGENT_FIELDS + MAP_FIELDS
)


def _merge(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Concatenate shard slices, padding agent and map axes (axis 1) to the largest among them."""
    n = max(p["agents_type"].shape[1] for p in parts)
    m = max(p["map_type"].shape[1] for p in parts)
    out = {}
    for name in parts[0]:
        size = n if name in AGENT_FIELDS else m if name in MAP_FIELDS else None
        out[name] = np.concatenate([_pad_axis1(p[name], size) for p in parts])
    return out


def _pad_axis1(a: np.ndarray, size: int | None) -> np.ndarray:
    if size is None or a.shape[1] == size:
        return a
    pad = np.zeros((a.shape[0], size - a.shape[1]) + a.shape[2:], dtype=a.dtype)
    return np.concatenate([a, pad], axis=1)
