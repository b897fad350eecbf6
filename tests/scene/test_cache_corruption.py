"""Feature caches that are damaged, edited or placed where they do not belong: the writer touches only
new, empty or its own folders, and a reader gets a CacheError naming the file and field, or exactly the
data that was written; never another exception, never a different data set."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from boxplan import cli
from boxplan.scene.cache import MANIFEST, CacheError, FeatureCache, build_cache, manifest_checksum
from tests.conftest import straight_scenario


def scenarios():
    a = straight_scenario(steps=110, agents=2)
    b = replace(straight_scenario(steps=115, agents=4, yaw=-1.0), scenario_id="other")
    return [a, b]


def tree(folder: Path) -> dict[str, bytes | None]:
    """Every path under `folder` with its bytes (None for folders): what a refused write must keep."""
    return {str(p.relative_to(folder)): None if p.is_dir() else p.read_bytes() for p in sorted(folder.rglob("*"))}


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("cache") / "c"
    build_cache(scenarios(), path, shard_size=7, progress=False)
    return path


@pytest.fixture
def cache_dir(built, tmp_path) -> Path:
    path = tmp_path / "c"
    shutil.copytree(built, path)
    return path


def all_data(cache: FeatureCache) -> dict[str, torch.Tensor]:
    batch = cache.get_batch(np.arange(len(cache)))
    out = {f.name: getattr(batch, f.name) for f in fields(batch)}
    out["keys"] = torch.from_numpy(cache.sample_keys())
    return out


def edit_manifest(path: Path, change, rehash: bool = False) -> None:
    """Edit the manifest; rehash=True also rewrites its checksum, as a careful forger would."""
    manifest = json.loads((path / MANIFEST).read_text())
    change(manifest)
    if rehash:
        manifest["checksum"] = manifest_checksum(manifest)
    (path / MANIFEST).write_text(json.dumps(manifest))


# --- the writer: only new, empty or our own folders -------------------------------------------------


def test_a_folder_that_is_not_a_cache_is_refused_and_kept(tmp_path):
    out = tmp_path / "photos"
    (out / "shard_photos").mkdir(parents=True)
    (out / "shard_photos" / "cat.jpg").write_bytes(b"jpeg")
    (out / "notes.txt").write_text("mine")
    before = tree(out)
    with pytest.raises(CacheError, match="not empty and not a boxplan feature cache"):
        build_cache(scenarios(), out, progress=False)
    assert tree(out) == before


def test_a_json_manifest_of_someone_else_is_not_ours(tmp_path):
    out = tmp_path / "other"
    out.mkdir()
    (out / MANIFEST).write_text(json.dumps({"name": "my web app"}))
    (out / "shard_00000").mkdir()
    before = tree(out)
    with pytest.raises(CacheError, match="not a boxplan feature cache"):
        build_cache(scenarios(), out, progress=False)
    assert tree(out) == before


def test_rebuilding_our_cache_keeps_what_is_not_ours(cache_dir):
    (cache_dir / "shard_photos").mkdir()
    (cache_dir / "shard_photos" / "cat.jpg").write_bytes(b"jpeg")
    (cache_dir / "README").write_text("mine")
    build_cache(scenarios()[:1], cache_dir, shard_size=4, progress=False)
    assert len(FeatureCache(cache_dir)) == 10
    assert (cache_dir / "shard_photos" / "cat.jpg").read_bytes() == b"jpeg" and (cache_dir / "README").exists()
    assert sorted(p.name for p in cache_dir.glob("shard_0*")) == ["shard_00000", "shard_00001", "shard_00002"]


def test_a_shard_folder_holding_foreign_files_stops_the_rebuild_before_any_removal(cache_dir):
    (cache_dir / "shard_00001" / "cat.jpg").write_bytes(b"jpeg")
    before = tree(cache_dir)
    with pytest.raises(CacheError, match=r"shard_00001: holds \['cat.jpg'\]"):
        build_cache(scenarios(), cache_dir, progress=False)
    assert tree(cache_dir) == before


def test_an_interrupted_cache_is_refused_then_rebuilt(cache_dir):
    edit_manifest(cache_dir, lambda m: m.update(complete=False))
    with pytest.raises(CacheError, match="an unfinished cache"):
        FeatureCache(cache_dir)
    build_cache(scenarios(), cache_dir, shard_size=7, progress=False)
    assert len(FeatureCache(cache_dir)) == 25


def test_a_failed_rebuild_keeps_the_old_cache(cache_dir):
    before = tree(cache_dir)

    def failing():
        yield scenarios()[0]
        raise ValueError("a log that cannot be read")

    with pytest.raises(ValueError, match="cannot be read"):
        build_cache(failing(), cache_dir, shard_size=4, progress=False)
    assert tree(cache_dir) == before and len(FeatureCache(cache_dir)) == 25
    with pytest.raises(ValueError, match="cannot be read"):
        build_cache(failing(), cache_dir.parent / "new", progress=False)
    assert not (cache_dir.parent / "new").exists()


def test_a_killed_first_build_leaves_a_folder_that_can_be_built_again(tmp_path):
    out = tmp_path / "c"
    (out / ".boxplan-staging-abc" / "shard_00000").mkdir(parents=True)  # what a kill -9 leaves
    with pytest.raises(CacheError, match="no manifest.json"):
        FeatureCache(out)
    build_cache(scenarios(), out, shard_size=7, progress=False)
    assert len(FeatureCache(out)) == 25 and not list(out.glob(".boxplan-staging-*"))


def test_an_out_path_that_is_a_file_is_refused(tmp_path):
    out = tmp_path / "file"
    out.write_text("x")
    with pytest.raises(CacheError, match="exists and is not a folder"):
        build_cache(scenarios(), out, progress=False)
    assert out.read_text() == "x"


def test_a_cache_of_format_1_is_refused_by_readers_and_replaced_by_writers(cache_dir):
    edit_manifest(cache_dir, lambda m: [m.pop("format"), m.update(format_version=1)])
    with pytest.raises(CacheError, match="format 1"):
        FeatureCache(cache_dir)
    build_cache(scenarios(), cache_dir, shard_size=7, progress=False)
    assert len(FeatureCache(cache_dir)) == 25


def test_cli_data_cache_into_a_foreign_folder_is_an_error_line(tmp_path, capsys, monkeypatch):
    from boxplan.scene import sources

    monkeypatch.setattr(sources, "load_scenarios", lambda source, progress=True: scenarios())
    out = tmp_path / "home"
    (out / "shard_photos").mkdir(parents=True)
    before = tree(out)
    assert cli.main(["data", "cache", "--source", "fake", "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("boxplan data cache: error:") and str(out) in err and "Traceback" not in err
    assert tree(out) == before


# --- the reader: nothing in a cache is trusted ------------------------------------------------------


@pytest.mark.parametrize(("change", "expected"), [
    (lambda m: m["shards"][0].update(samples=10), r"shard_00000/ego_history\.npy: shape \[7, .*expected shape \[10, "),
    (lambda m: m["shards"][0].update(samples=500), r"expected shape \[500, "),
    (lambda m: m["shards"][0].update(samples=0), r"shards\[0\]\.samples must be an integer >= 1"),
    (lambda m: m["counts"].update(samples=628), r"counts\.samples is 628, but the shards .* hold 25"),
    (lambda m: m.pop("shards"), "field 'shards' must be a JSON array, got nothing"),
    (lambda m: m.update(format_version=5), "format_version 5, expected 4"),
    (lambda m: m.update(format_version=3), "a cache of format 3"),
    (lambda m: m.update(format_version=2), "a cache of format 2"),
    (lambda m: m.update(format="zip"), "not a boxplan feature cache"),
    (lambda m: m["feature_config"]["sample"].update(history_steps="twenty"),
     "feature_config: SampleConfig.history_steps must be an integer >= 1, got 'twenty'"),
    (lambda m: m["feature_config"]["sample"].update(max_agents=1), r"shard_00000: 2 agents and 3 map elements per sample, expected 1 to 1 "),
    (lambda m: m["shards"][1].update(dir="../elsewhere"), r"shards\[1\]\.dir must be a shard folder name"),
    (lambda m: m["shards"].append(dict(m["shards"][0])), "listed twice"),
    (lambda m: m["shards"][0]["files"].pop("target.npy"), r"the manifest lists no \['target.npy'\]"),
    (lambda m: m.update(scenario_ids=["a"]), r"counts\.scenarios is 2, but .* hold 1"),
])
def test_an_edited_manifest_is_refused_naming_the_field(cache_dir, change, expected):
    edit_manifest(cache_dir, change, rehash=True)  # even with a recomputed checksum
    with pytest.raises(CacheError, match=expected):
        FeatureCache(cache_dir)


@pytest.mark.parametrize("change", [
    lambda m: m["feature_config"]["sample"].update(max_agents=8),
    lambda m: m["feature_config"]["sample"].update(agent_radius=40.0),
    lambda m: m["counts"].update(agents_per_sample=1.0),
])
def test_any_edit_of_the_manifest_breaks_its_checksum(cache_dir, change):
    edit_manifest(cache_dir, change)
    with pytest.raises(CacheError, match="manifest.json: changed after it was written"):
        FeatureCache(cache_dir)


def test_a_truncated_shard_array_names_the_file(cache_dir):
    file = cache_dir / "shard_00001" / "agents.npy"
    file.write_bytes(file.read_bytes()[:-100])
    with pytest.raises(CacheError, match=r"shard_00001/agents\.npy: unreadable array"):
        FeatureCache(cache_dir)


def test_a_deleted_shard_array_names_the_file(cache_dir):
    (cache_dir / "shard_00002" / "map_points.npy").unlink()
    with pytest.raises(CacheError, match=r"shard_00002: array map_points: .*map_points\.npy is missing"):
        FeatureCache(cache_dir)


def test_a_changed_value_is_refused_when_read(cache_dir):
    file = cache_dir / "shard_00000" / "target.npy"
    data = bytearray(file.read_bytes())
    data[-3] ^= 0x01
    file.write_bytes(bytes(data))
    cache = FeatureCache(cache_dir)  # headers are fine; the data is checked when first read
    with pytest.raises(CacheError, match=r"shard_00000/target\.npy: changed after the cache was written"):
        cache.get_batch([0])
    assert cache.get_batch([8]).target.shape[0] == 1  # another shard is unaffected


def test_a_shard_linked_out_of_the_cache_is_refused(cache_dir, tmp_path):
    outside = tmp_path / "outside"
    shutil.move(cache_dir / "shard_00003", outside)
    os.symlink(outside, cache_dir / "shard_00003")
    with pytest.raises(CacheError, match="leads outside the cache"):
        FeatureCache(cache_dir)
    os.unlink(cache_dir / "shard_00003")
    shutil.copytree(outside, cache_dir / "shard_00003")
    (cache_dir / "shard_00003" / "agents.npy").unlink()
    os.symlink(outside / "agents.npy", cache_dir / "shard_00003" / "agents.npy")
    with pytest.raises(CacheError, match="leads outside the cache"):
        FeatureCache(cache_dir)


def test_cli_train_on_a_broken_cache_is_an_error_line(cache_dir, tmp_path, capsys):
    edit_manifest(cache_dir, lambda m: m["shards"][0].update(samples=10), rehash=True)
    assert cli.main(["train", "--data", str(cache_dir), "--out", str(tmp_path / "run"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("boxplan train: error:") and "shard_00000" in err
    assert not (tmp_path / "run").exists()


# --- random damage: a named error or the same data ---------------------------------------------------


@settings(max_examples=120, deadline=None)
@given(
    file_pick=st.floats(0, 1, exclude_max=True),
    kind=st.sampled_from(["truncate", "edit", "delete", "cut"]),
    where=st.floats(0, 1),
    value=st.integers(0, 255),
)
def test_random_damage_is_a_named_error_or_the_same_data(built, file_pick, kind, where, value):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "c"
        shutil.copytree(built, path)
        files = sorted(p for p in path.rglob("*") if p.is_file())
        target = files[int(file_pick * len(files))]
        data = target.read_bytes()
        i = min(int(where * len(data)), max(len(data) - 1, 0))
        if kind == "delete":
            target.unlink()
        elif kind == "truncate":
            target.write_bytes(data[:i])
        elif kind == "edit":
            target.write_bytes(data[:i] + bytes([value]) + data[i + 1 :])
        else:
            target.write_bytes(data[:i] + data[i + 1 + value :])
        try:
            got = all_data(FeatureCache(path))
        except CacheError as e:
            assert str(path) in str(e)
            return
        want = all_data(FeatureCache(built))
        assert got.keys() == want.keys()
        for name, value in want.items():
            assert torch.equal(got[name], value), f"{target.name} ({kind}): {name} differs"
