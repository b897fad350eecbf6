"""On-disk feature cache: sharded .npy arrays plus a manifest, so training never re-reads raw logs.

Layout::

    <dir>/manifest.json          format marker, sources, feature config, counts, shards, checksums
    <dir>/shard_00000/<field>.npy  Batch fields stacked over the shard's samples, padded to the shard's
                                   largest agent and map counts; plus scenario_index.npy and t0_index.npy

Arrays are memory-mapped on read (no pickles anywhere: np.load(allow_pickle=False)). Every file is
written to a temporary name and renamed. The writer only writes into a new or empty folder or one
that is already a cache of ours (the manifest's format marker); new shards are staged in a hidden
folder, so a run that fails keeps the old cache whole. At the end the folder is marked as an
unfinished cache (`complete: false`), the old shard folders are replaced by the new ones and the
full manifest is written last, so an interrupted run leaves no cache that looks complete.

Nothing in a cache is trusted: opening one checks the manifest's own checksum (an edited feature
config or sample count is refused), every shard's place (inside the cache), and every array's
header against the feature config and the shard's sample count; each array file's SHA-256 is
checked the first time it is read, so a changed byte is a named error, never a different data set.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import boxplan
from boxplan.scene.batch import ROUTE_PATH_POINTS, Batch
from boxplan.scene.features import (
    AGENT_FIELDS,
    MAP_FIELDS,
    FeatureConfig,
    batch_from_arrays,
    sample_arrays,
    stack_arrays,
)
from boxplan.scene.image_boxes import PerceptionReport
from boxplan.scene.samples import iter_samples
from boxplan.scene.scenario import Scenario

MANIFEST = "manifest.json"
FORMAT = "boxplan-feature-cache"
FORMAT_VERSION = 4
SHARD_NAME = re.compile(r"^shard_\d{5}$")


class CacheError(ValueError):
    """A feature cache is missing, incomplete or built with another feature config."""


@dataclass(frozen=True)
class CacheSummary:
    scenarios: int
    samples: int
    agents_per_sample: float
    map_elements_per_sample: float
    skipped: tuple[str, ...]
    perception: str | None = None
    """The detector model's and tracker's report (`PerceptionReport.text`); None for logged agents."""

    def text(self) -> str:
        lines = [
            f"scenarios: {self.scenarios}",
            f"samples: {self.samples}",
            f"agents per sample: {self.agents_per_sample:.1f}",
            f"map elements per sample: {self.map_elements_per_sample:.1f}",
        ]
        if self.skipped:
            lines.append(f"skipped: {len(self.skipped)} ({'; '.join(self.skipped[:5])})")
        if self.perception:
            lines.append(self.perception)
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


def _save_npy_atomic(path: Path, a: np.ndarray) -> str:
    """np.save `a` to `path` through a temporary file; returns the written file's SHA-256."""
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        np.save(f, a, allow_pickle=False)
    digest = file_sha256(tmp)
    os.replace(tmp, path)
    return digest


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
    return h.hexdigest()


def manifest_checksum(manifest: dict[str, Any]) -> str:
    """SHA-256 of the manifest's canonical JSON without its own "checksum" entry."""
    body = {k: v for k, v in manifest.items() if k != "checksum"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _is_our_manifest(path: Path) -> bool:
    """Whether `path` is a manifest this package wrote (finished or not; format 1 had no marker)."""
    try:
        m = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return False
    if not isinstance(m, dict):
        return False
    legacy = m.get("format_version") == 1 and "feature_config" in m and "shards" in m
    return m.get("format") == FORMAT or legacy


def _our_shard_folders(out: Path) -> list[Path]:
    """The shard folders of our earlier cache in `out`; refuses one holding anything we did not write."""
    shards = []
    for entry in sorted(out.iterdir()):
        if not SHARD_NAME.match(entry.name):
            continue  # not a name we write: left alone
        if entry.is_symlink() or not entry.is_dir():
            raise CacheError(f"{entry}: not a shard folder of this cache (a link or a file); remove it first")
        foreign = [f.name for f in entry.iterdir()
                   if f.is_symlink() or not f.is_file() or not (f.suffix == ".npy" or f.name.endswith(".npy.tmp"))]
        if foreign:
            raise CacheError(f"{entry}: holds {foreign[:5]}, which a cache shard never does; remove them first")
        shards.append(entry)
    return shards


STAGING_PREFIX = ".boxplan-staging-"


def check_cache_folder(out: Path) -> None:
    """`out` must be new, empty, or already a cache of ours (whose shard folders hold only our files).
    Only checks: nothing is written or removed."""
    if out.exists() and not out.is_dir():
        raise CacheError(f"{out}: exists and is not a folder")
    entries = [e for e in out.iterdir() if not e.name.startswith(STAGING_PREFIX)] if out.exists() else []
    if entries and not _is_our_manifest(out / MANIFEST):
        raise CacheError(
            f"{out}: not empty and not a boxplan feature cache (no {MANIFEST} of format {FORMAT!r}); "
            "write the cache to a new or empty folder"
        )
    if out.exists():
        _our_shard_folders(out)


def replace_cache(out: Path, staging: Path) -> None:
    """Put the shards written to `staging` in place of `out`'s old ones. The folder is marked as an
    unfinished cache first, so an interruption here leaves no cache that looks complete."""
    write_json_atomic(out / MANIFEST, {"format": FORMAT, "format_version": FORMAT_VERSION, "complete": False})
    for old in _our_shard_folders(out):
        shutil.rmtree(old)
    for new in sorted(staging.iterdir()):
        os.replace(new, out / new.name)
    staging.rmdir()


class CacheWriter:
    """Accumulates samples and writes a shard every `shard_size` samples."""

    def __init__(self, out_dir: str | Path, config: FeatureConfig, shard_size: int = 512):
        if isinstance(shard_size, bool) or not isinstance(shard_size, int) or shard_size < 1:
            raise ValueError(f"shard_size must be an integer >= 1 (samples per shard), got {shard_size!r}")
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
        self.perception = PerceptionReport() if config.tracked else None
        check_cache_folder(self.out)
        self._created = not self.out.exists()
        self.out.mkdir(parents=True, exist_ok=True)
        for stale in self.out.glob(f"{STAGING_PREFIX}*"):  # of a run that was killed
            shutil.rmtree(stale)
        # New shards go to a hidden folder first: the old cache stays whole until finish().
        self.staging = Path(tempfile.mkdtemp(prefix=STAGING_PREFIX, dir=self.out))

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
            arrays = sample_arrays(sample, self.config, self.perception)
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
        shard_dir = self.staging / f"shard_{len(self.shards):05d}"
        shard_dir.mkdir()
        stacked = stack_arrays(self.pending)
        files = {f"{name}.npy": _save_npy_atomic(shard_dir / f"{name}.npy", a) for name, a in stacked.items()}
        self.shards.append({"dir": shard_dir.name, "samples": len(self.pending), "files": files})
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
            perception=self.perception.text() if self.perception else None,
        )
        manifest = {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "complete": True,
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
        }
        if self.perception:
            manifest["perception"] = self.perception.to_dict()
        manifest = json.loads(json.dumps(manifest))  # the checksum covers what a reader parses back
        manifest["checksum"] = manifest_checksum(manifest)
        replace_cache(self.out, self.staging)
        write_json_atomic(self.out / MANIFEST, manifest)
        return summary

    def abandon(self) -> None:
        """Drop what was staged: the folder is left as it was before this writer."""
        shutil.rmtree(self.staging, ignore_errors=True)
        if self._created and not any(self.out.iterdir()):
            self.out.rmdir()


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
    try:
        bar = tqdm(scenarios, desc="caching", unit="scenario", disable=not progress)
        for scenario in bar:
            if writer.add_scenario(scenario) == 0:
                writer.skip(f"{scenario.scenario_id}: shorter than one {config.sample.window}-step window")
            bar.set_postfix(samples=writer.num_samples)
    except BaseException:
        writer.abandon()  # a failed rebuild keeps the cache that was there
        raise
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
    """A feature cache opened for reading: `len(cache)` samples and `get_batch(indices) -> Batch`.

    Raises CacheError naming the file and field when anything in it is not as this package wrote it."""

    def __init__(self, path: str | Path, expect: FeatureConfig | None = None):
        self.path = Path(path)
        manifest_path = self.path / MANIFEST
        self.manifest = _read_manifest(manifest_path)
        try:
            self.config = FeatureConfig.from_dict(self.manifest["feature_config"], f"{manifest_path} feature_config")
        except ValueError as e:
            raise CacheError(str(e)) from e
        entries = _shard_entries(self.manifest, manifest_path)
        self._shards = [self._open_shard(entry) for entry in entries]
        sizes = [entry["samples"] for entry in entries]
        self._offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        self._check_counts(manifest_path)
        self._verified: set[tuple[int, str]] = set()
        self._check_keys()
        if manifest_checksum(self.manifest) != self.manifest["checksum"]:
            raise CacheError(
                f"{manifest_path}: changed after it was written (its checksum does not match); "
                "rebuild the cache with `boxplan data cache`"
            )
        if expect is not None:
            diff = config_differences(self.manifest["feature_config"], expect.to_dict())
            if diff:
                raise CacheError(f"{self.path} was built with another feature config: " + "; ".join(diff))

    def _open_shard(self, entry: dict[str, Any]) -> dict[str, np.ndarray]:
        """Memory-map a shard's arrays and check their headers against the feature config."""
        folder = _inside(self.path, entry["dir"], f"{self.path / MANIFEST} shard {entry['dir']!r}")
        listed = set(entry["files"])
        missing = sorted(f"{name}.npy" for name in _ALL_FIELDS if f"{name}.npy" not in listed)
        if missing:
            raise CacheError(f"{folder}: the manifest lists no {missing}")
        shard = {}
        for name in _ALL_FIELDS:
            file = _inside(folder, f"{name}.npy", f"{folder}: array {name}")
            shard[name] = _load_array(file)
        _check_shapes(shard, entry["samples"], self.config, folder)
        return shard

    def _check_counts(self, manifest_path: Path) -> None:
        counts = self.manifest["counts"]
        expected = {"samples": len(self), "scenarios": len(self.manifest["scenario_ids"])}
        for key, value in expected.items():
            if counts.get(key) != value:
                raise CacheError(
                    f"{manifest_path}: counts.{key} is {counts.get(key)!r}, but the shards and scenario ids "
                    f"hold {value}"
                )

    def _check_keys(self) -> None:
        """Every sample's scenario index must name one of the manifest's scenarios."""
        keys = self.sample_keys()
        n = len(self.manifest["scenario_ids"])
        if len(keys) and (keys[:, 0].min() < 0 or keys[:, 0].max() >= n or keys[:, 1].min() < 0):
            raise CacheError(f"{self.path}: scenario_index or t0_index out of range (expected [0, {n}) and >= 0)")

    def _array(self, shard: int, name: str) -> np.ndarray:
        """A shard's array, its file's SHA-256 checked against the manifest the first time it is read."""
        if (shard, name) not in self._verified:
            entry = self.manifest["shards"][shard]
            file = self.path / entry["dir"] / f"{name}.npy"
            try:
                digest = file_sha256(file)
            except OSError as e:
                raise CacheError(f"{file}: unreadable ({e})") from e
            if digest != entry["files"][f"{name}.npy"]:
                raise CacheError(f"{file}: changed after the cache was written (its SHA-256 does not match "
                                 "the manifest); rebuild the cache with `boxplan data cache`")
            self._verified.add((shard, name))
        return self._shards[shard][name]

    def __len__(self) -> int:
        return int(self._offsets[-1])

    @property
    def scenario_ids(self) -> list[str]:
        return list(self.manifest["scenario_ids"])

    def sample_keys(self) -> np.ndarray:
        """[S, 2] int64 (scenario index, t0 index) of every sample, in cache order."""
        if not self._shards:
            return np.zeros((0, 2), dtype=np.int64)
        return np.concatenate(
            [np.stack([self._array(i, "scenario_index"), self._array(i, "t0_index")], axis=-1)
             for i in range(len(self._shards))]
        ).astype(np.int64)

    def get_batch(self, indices: np.ndarray | list[int]) -> Batch:
        """The samples at `indices` (any order, any shards) as one Batch, padded to their largest counts."""
        return batch_from_arrays(self.arrays(indices))

    def arrays(self, indices: np.ndarray | list[int]) -> dict[str, np.ndarray]:
        """The Batch fields of the samples at `indices` as numpy arrays, in that order, padded alike."""
        idx = _checked_indices(indices, len(self))
        return _gather(self._offsets, idx, lambda s, rows: {k: np.asarray(self._array(s, k)[rows])
                                                            for k in _BATCH_FIELDS})


class CacheSet:
    """Several feature caches read as one data set (logs and simulator recordings trained together).

    Sample i of the set is sample i - offset of the cache it falls in, caches in the order given; scenario
    indices (`sample_keys`) are offset likewise, so whole-scenario splits keep every scenario on one side.
    The caches must share one feature config (the network's inputs), else CacheError names the difference."""

    def __init__(self, caches: list[FeatureCache]):
        if not caches:
            raise ValueError("CacheSet needs at least one feature cache")
        first = caches[0]
        for cache in caches[1:]:
            diff = config_differences(first.manifest["feature_config"], cache.manifest["feature_config"])
            if diff:
                raise CacheError(f"{cache.path} was built with another feature config than {first.path}: "
                                 + "; ".join(diff))
        self.caches = caches
        self.config = first.config
        self._offsets = np.concatenate([[0], np.cumsum([len(c) for c in caches])]).astype(np.int64)

    def __len__(self) -> int:
        return int(self._offsets[-1])

    @property
    def scenario_ids(self) -> list[str]:
        return [sid for cache in self.caches for sid in cache.scenario_ids]

    def sample_keys(self) -> np.ndarray:
        """[S, 2] int64 (scenario index within the set, t0 index) of every sample, in set order."""
        keys, base = [], 0
        for cache in self.caches:
            k = cache.sample_keys().copy()
            k[:, 0] += base
            keys.append(k)
            base += len(cache.scenario_ids)
        return np.concatenate(keys) if keys else np.zeros((0, 2), dtype=np.int64)

    def get_batch(self, indices: np.ndarray | list[int]) -> Batch:
        """The samples at `indices` (any order, any caches) as one Batch, padded to their largest counts."""
        idx = _checked_indices(indices, len(self))
        return batch_from_arrays(_gather(self._offsets, idx, lambda c, rows: self.caches[c].arrays(rows)))


def open_caches(paths: list[str | Path]) -> FeatureCache | CacheSet:
    """One feature cache, or several read as one CacheSet."""
    caches = [FeatureCache(p) for p in paths]
    return caches[0] if len(caches) == 1 else CacheSet(caches)


def _checked_indices(indices: np.ndarray | list[int], n: int) -> np.ndarray:
    idx = np.asarray(indices, dtype=np.int64)
    if idx.ndim != 1 or len(idx) == 0 or idx.min() < 0 or idx.max() >= n:
        raise IndexError(f"indices must be a non-empty 1-D array within [0, {n})")
    return idx


def _gather(offsets: np.ndarray, idx: np.ndarray, read: Any) -> dict[str, np.ndarray]:
    """Read idx [K] from consecutive parts starting at `offsets` (read(part, rows) -> arrays), merged
    with padding and put back in the order of idx."""
    part_of = np.searchsorted(offsets, idx, side="right") - 1
    parts = [read(int(p), idx[part_of == p] - offsets[p]) for p in np.unique(part_of)]
    arrays = _merge(parts)
    order = np.argsort(np.argsort(part_of, kind="stable"), kind="stable")
    return {k: v[order] for k, v in arrays.items()}


def _read_manifest(path: Path) -> dict[str, Any]:
    """The manifest as a dict, its marker, version, completeness and field types checked."""
    if not path.exists():
        raise CacheError(f"{path.parent}: no {MANIFEST}: not a feature cache, or an unfinished one")
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CacheError(f"{path}: unreadable manifest ({e})") from e
    if not isinstance(manifest, dict):
        raise CacheError(f"{path}: unreadable manifest (a JSON object expected, got {type(manifest).__name__})")
    if manifest.get("format_version") == 1 and "format" not in manifest:
        raise CacheError(f"{path}: a cache of format 1 (no checksums); rebuild it with `boxplan data cache`")
    if manifest.get("format") != FORMAT:
        raise CacheError(f"{path}: not a boxplan feature cache (format {manifest.get('format')!r}, expected {FORMAT!r})")
    if manifest.get("format_version") == 2:
        raise CacheError(
            f"{path}: a cache of format 2 (image boxes without the detector model and tracker, whose knobs "
            "its feature config lacks); rebuild it with `boxplan data cache`"
        )
    if manifest.get("format_version") == 3:
        raise CacheError(
            f"{path}: a cache of format 3 (no route path, Batch.route_path, for the route prior); rebuild it "
            "with `boxplan data cache`"
        )
    if manifest.get("format_version") != FORMAT_VERSION:
        raise CacheError(f"{path}: format_version {manifest.get('format_version')!r}, expected {FORMAT_VERSION}")
    if manifest.get("complete") is not True:
        raise CacheError(f"{path}: an unfinished cache (its writing stopped before the end); rebuild it")
    kinds = {"feature_config": dict, "scenario_ids": list, "sources": list, "shards": list, "counts": dict,
             "checksum": str}
    for key, kind in kinds.items():
        if not isinstance(manifest.get(key), kind):
            got = "nothing" if key not in manifest else type(manifest[key]).__name__
            raise CacheError(f"{path}: field {key!r} must be a JSON {_JSON_NAMES[kind]}, got {got}")
    if not all(isinstance(i, str) for i in manifest["scenario_ids"]):
        raise CacheError(f"{path}: field 'scenario_ids' must be a list of strings")
    return manifest


_JSON_NAMES = {dict: "object", list: "array", str: "string"}


def _shard_entries(manifest: dict[str, Any], path: Path) -> list[dict[str, Any]]:
    """The manifest's shard entries, each {"dir": name, "samples": n >= 1, "files": {name: sha256}}."""
    entries = manifest["shards"]
    for i, e in enumerate(entries):
        where = f"{path}: shards[{i}]"
        if not isinstance(e, dict):
            raise CacheError(f"{where} must be an object, got {e!r}")
        if not isinstance(e.get("dir"), str) or not SHARD_NAME.match(e["dir"]):
            raise CacheError(f"{where}.dir must be a shard folder name like 'shard_00000', got {e.get('dir')!r}")
        n = e.get("samples")
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise CacheError(f"{where}.samples must be an integer >= 1, got {n!r}")
        files = e.get("files")
        if not isinstance(files, dict) or not all(isinstance(v, str) for v in files.values()):
            raise CacheError(f"{where}.files must map array files to their SHA-256, got {files!r}")
    dirs = [e["dir"] for e in entries]
    if len(set(dirs)) != len(dirs):
        raise CacheError(f"{path}: a shard folder is listed twice")
    return entries


def _inside(folder: Path, name: str, where: str) -> Path:
    """folder / name, refused unless it resolves to a place inside `folder` (no links out of the cache)."""
    target = folder / name
    try:
        inside = target.resolve(strict=True).is_relative_to(folder.resolve(strict=True))
    except (OSError, RuntimeError) as e:
        raise CacheError(f"{where}: {target} is missing ({e.__class__.__name__})") from e
    if not inside:
        raise CacheError(f"{where}: {target} leads outside the cache")
    return target


def _load_array(file: Path) -> np.ndarray:
    try:
        return np.load(file, mmap_mode="r", allow_pickle=False)
    except Exception as e:  # a damaged header fails in many ways (ValueError, EOFError, tokenize, mmap)
        raise CacheError(f"{file}: unreadable array ({type(e).__name__}: {e})") from e


def _check_shapes(shard: dict[str, np.ndarray], samples: int, config: FeatureConfig, folder: Path) -> None:
    """Each array's shape and dtype kind against the feature config and the shard's sample count."""
    for name in ("agents_type", "map_type"):
        if shard[name].ndim != 2:
            raise CacheError(f"{folder / name}.npy: shape {shard[name].shape}, expected [samples, count]")
    n, m = shard["agents_type"].shape[1], shard["map_type"].shape[1]
    sc = config.sample
    if not 1 <= n <= max(1, sc.max_agents) or not 1 <= m <= max(1, sc.max_map_elements):
        raise CacheError(
            f"{folder}: {n} agents and {m} map elements per sample, expected 1 to {sc.max_agents} and "
            f"1 to {sc.max_map_elements} (the feature config's max_agents, max_map_elements)"
        )
    for name, (shape, kind) in _expected_layout(config, samples, n, m).items():
        a = shard[name]
        if a.shape != shape or a.dtype.kind != kind:
            raise CacheError(
                f"{folder / name}.npy: shape {list(a.shape)} dtype {a.dtype}, expected shape {list(shape)} "
                f"of dtype kind {kind!r} ({samples} samples in the manifest)"
            )


def _expected_layout(config: FeatureConfig, s: int, n: int, m: int) -> dict[str, tuple[tuple[int, ...], str]]:
    """(shape, dtype kind) of every array of a shard of `s` samples, `n` agents and `m` map elements."""
    sc = config.sample
    h, t, p, fa = sc.history_steps + 1, sc.future_steps, sc.map_points, config.agent_features
    return {
        "ego_history": ((s, h, 6), "f"), "ego_history_mask": ((s, h), "b"), "ego_state": ((s, 4), "f"),
        "agents": ((s, n, h, fa), "f"), "agents_mask": ((s, n, h), "b"), "agents_type": ((s, n), "i"),
        "agents_future": ((s, n, t, 5), "f"), "agents_future_mask": ((s, n, t), "b"),
        "map_points": ((s, m, p, config.map_features), "f"), "map_mask": ((s, m, p), "b"), "map_type": ((s, m), "i"),
        "target": ((s, t, 3), "f"), "target_mask": ((s, t), "b"),
        "route_path": ((s, ROUTE_PATH_POINTS, 2), "f"),
        "scenario_index": ((s,), "i"), "t0_index": ((s,), "i"),
    }


_BATCH_FIELDS = ("ego_history", "ego_history_mask", "ego_state", "target", "target_mask", "route_path") + AGENT_FIELDS + MAP_FIELDS
_ALL_FIELDS = _BATCH_FIELDS + ("scenario_index", "t0_index")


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
