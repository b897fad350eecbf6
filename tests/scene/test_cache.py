import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from boxplan.scene.cache import CacheError, CacheSet, FeatureCache, build_cache, open_caches
from boxplan.scene.features import FeatureConfig, collate
from boxplan.scene.samples import SampleConfig, iter_samples
from tests.conftest import straight_scenario


def scenarios():
    a = straight_scenario(steps=110, agents=2)
    b = replace(straight_scenario(steps=115, agents=4, yaw=-1.0), scenario_id="other")
    short = replace(straight_scenario(steps=50), scenario_id="short")
    return [a, b, short]


def test_cache_round_trip_matches_collate(tmp_path):
    summary = build_cache(scenarios(), tmp_path, shard_size=7, progress=False)
    assert (summary.scenarios, summary.samples) == (3, 10 + 15)
    assert summary.skipped and "short" in summary.skipped[0]
    cache = FeatureCache(tmp_path, expect=FeatureConfig())
    assert len(cache) == 25 and len(cache.manifest["shards"]) == 4
    expected = collate(list(iter_samples(scenarios()[1])))
    got = cache.get_batch(np.arange(10, 25))
    for name in ("ego_history", "agents", "agents_future", "map_points", "target", "ego_state"):
        torch.testing.assert_close(getattr(got, name), getattr(expected, name), msg=name)
    assert cache.sample_keys()[10].tolist() == [1, 20]


def test_get_batch_keeps_the_requested_order_across_shards(tmp_path):
    build_cache(scenarios(), tmp_path, shard_size=4, progress=False)
    cache = FeatureCache(tmp_path)
    idx = np.array([21, 0, 13, 5, 24, 2])
    together = cache.get_batch(idx)
    for row, i in enumerate(idx):
        one = cache.get_batch([i])
        n = one.agents.shape[1]
        torch.testing.assert_close(together.agents[row, :n], one.agents[0])
        torch.testing.assert_close(together.target[row], one.target[0])
        assert not together.agents_mask[row, n:].any()


def test_other_feature_config_refused_naming_the_fields(tmp_path):
    build_cache(scenarios()[:1], tmp_path, progress=False)
    other = FeatureConfig(sample=SampleConfig(max_agents=32, map_points=10))
    with pytest.raises(CacheError, match="sample.map_points: cache has 20, expected 10") as info:
        FeatureCache(tmp_path, expect=other)
    assert "sample.max_agents" in str(info.value)


def test_unfinished_cache_is_refused(tmp_path):
    build_cache(scenarios()[:1], tmp_path, progress=False)
    (tmp_path / "manifest.json").unlink()
    with pytest.raises(CacheError, match="no manifest.json"):
        FeatureCache(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(CacheError, match="unreadable manifest"):
        FeatureCache(tmp_path)


def test_rebuilding_replaces_the_old_cache(tmp_path):
    build_cache(scenarios(), tmp_path, shard_size=4, progress=False)
    build_cache(scenarios()[:1], tmp_path, shard_size=4, progress=False)
    cache = FeatureCache(tmp_path)
    assert len(cache) == 10 and len(list(tmp_path.glob("shard_*"))) == 3
    assert json.loads((tmp_path / "manifest.json").read_text())["counts"]["samples"] == 10


def test_cache_cli_prints_summary(tmp_path, capsys, monkeypatch):
    from boxplan import cli
    from boxplan.scene import sources

    monkeypatch.setattr(sources, "load_scenarios", lambda source, progress=True: scenarios())
    assert cli.main(["data", "cache", "--source", "fake", "--out", str(tmp_path / "c"), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "scenarios: 3" in out and "samples: 25" in out and "agents per sample:" in out


def test_cache_cli_caches_every_source_given(tmp_path, capsys, monkeypatch):
    from boxplan import cli
    from boxplan.scene import sources

    by_source = {"logs": scenarios()[:1], "highway-env:merge-v0:1": scenarios()[1:2]}
    monkeypatch.setattr(sources, "load_scenarios", lambda source, progress=True: by_source[source])
    argv = ["data", "cache", "--source", "logs", "--source", "highway-env:merge-v0:1", "--out", str(tmp_path / "c"),
            "--quiet"]
    assert cli.main(argv) == 0
    assert "samples: 25" in capsys.readouterr().out
    assert FeatureCache(tmp_path / "c").scenario_ids == [scenarios()[0].scenario_id, "other"]


def test_a_cache_set_reads_several_caches_as_one(tmp_path):
    a, b, _ = scenarios()
    build_cache([a], tmp_path / "a", shard_size=4, progress=False)
    build_cache([b], tmp_path / "b", shard_size=6, progress=False)
    one, two = FeatureCache(tmp_path / "a"), FeatureCache(tmp_path / "b")
    both = open_caches([tmp_path / "a", tmp_path / "b"])
    assert isinstance(both, CacheSet) and len(both) == len(one) + len(two) == 25
    assert both.scenario_ids == [a.scenario_id, b.scenario_id]
    # Scenario indices are the set's: the second cache's one scenario is scenario 1, not 0 again.
    assert both.sample_keys()[:, 0].tolist() == [0] * 10 + [1] * 15
    assert both.sample_keys()[10:].tolist() == [[1, t] for _, t in two.sample_keys()]
    idx = np.array([24, 3, 10, 0, 17])
    got = both.get_batch(idx)
    for row, i in enumerate(idx):
        alone = one.get_batch([i]) if i < 10 else two.get_batch([i - 10])
        n = alone.agents.shape[1]
        torch.testing.assert_close(got.agents[row, :n], alone.agents[0])
        torch.testing.assert_close(got.target[row], alone.target[0])
        assert not got.agents_mask[row, n:].any()
    assert open_caches([tmp_path / "a"]).__class__ is FeatureCache


def test_a_cache_set_refuses_caches_of_other_features(tmp_path):
    a, b, _ = scenarios()
    build_cache([a], tmp_path / "a", progress=False)
    build_cache([b], tmp_path / "b", FeatureConfig(sample=SampleConfig(map_points=10)), progress=False)
    with pytest.raises(CacheError, match="sample.map_points"):
        open_caches([tmp_path / "a", tmp_path / "b"])
