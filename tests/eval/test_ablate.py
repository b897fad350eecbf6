"""Loss ablations: interval arithmetic on hand-made numbers, grid validation, open-loop scoring, the
rebuilt feature caches, and a two-variant tiny grid end to end that resumes without retraining."""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import replace
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from boxplan.eval.ablation import GridError, ablate, ablate_command, build_table, grid_from_dict, load_grid
from boxplan.eval.ablation.ablate import plan_runs
from boxplan.eval.ablation.data import ClosedLoopPlan, closed_loop_plan, source_specs
from boxplan.eval.ablation.grid import DataConfig, EvalConfig
from boxplan.eval.ablation.page import to_html
from boxplan.eval.ablation.runs import (
    RunTask,
    at_fault_share,
    closed_loop_eval,
    closed_loop_metrics,
    held_out_logs,
)
from boxplan.eval.ablation.stats import paired_difference, t_interval
from boxplan.eval.ablation.table import better_direction, metric_label, to_csv, to_markdown
from boxplan.eval.open_loop import open_loop_summary
from boxplan.model.train import TrainConfig, split_indices
from boxplan.scene.cache import CacheError, FeatureCache, build_cache
from boxplan.scene.features import FeatureConfig
from boxplan.scene.readers import read_scenarios
from boxplan.scene.samples import SampleConfig
from boxplan.scene.scenario import ScenarioError
from boxplan.scene.sources import load_scenarios
from tests.conftest import shared_data
from tests.eval.test_runner import log_pickle, write

REPO = Path(__file__).resolve().parents[2]
T_975_2DOF = 4.302652729911275  # Student t, 97.5% quantile, 2 degrees of freedom (tables: 4.303)


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/conftest.py


# --- intervals -------------------------------------------------------------------------------------


def test_t_interval_of_one_two_three():
    iv = t_interval([1.0, 2.0, 3.0])
    # mean 2, sample std 1 (deviations -1, 0, 1; sum of squares 2 over n - 1 = 2), se 1 / sqrt(3)
    assert iv.n == 3 and iv.mean == pytest.approx(2.0)
    assert iv.half_width == pytest.approx(T_975_2DOF / math.sqrt(3.0), rel=1e-9)  # 2.4841
    assert iv.low == pytest.approx(2.0 - 2.48414, abs=1e-4) and iv.high == pytest.approx(4.48414, abs=1e-4)
    assert not iv.excludes_zero  # -0.484 < 0 < 4.484


def test_t_interval_edge_cases():
    one = t_interval([5.0])
    assert one.n == 1 and one.mean == 5.0 and one.low is None and one.half_width is None
    assert not one.excludes_zero
    assert t_interval([]) is None and t_interval([float("nan")]) is None
    assert t_interval([1.0, float("nan"), 3.0]).mean == pytest.approx(2.0)  # non-finite values are left out
    same = t_interval([0.5, 0.5, 0.5])
    assert same.half_width == 0.0 and same.excludes_zero


def test_paired_differences_are_marked_only_when_the_interval_excludes_zero():
    base = {0: 10.0, 1: 20.0, 2: 30.0}
    # differences 2, 3, 4: mean 3 +- 2.484 -> [0.516, 5.484], excludes zero
    shifted = paired_difference({0: 12.0, 1: 23.0, 2: 34.0}, base)
    assert shifted.mean == pytest.approx(3.0) and shifted.low == pytest.approx(3.0 - 2.48414, abs=1e-4)
    assert shifted.excludes_zero
    # differences 1, 2, 3: mean 2 +- 2.484 -> [-0.484, 4.484], includes zero
    spread = paired_difference({0: 11.0, 1: 22.0, 2: 33.0}, base)
    assert spread.mean == pytest.approx(2.0) and not spread.excludes_zero
    # unpaired the same variant would look far off (its values 11..33 vs 10..30 overlap wholly); paired by
    # seed only the shared seeds count
    assert paired_difference({0: 11.0, 5: 99.0}, base).n == 1
    assert paired_difference({7: 1.0}, base) is None


def _record(variant: str, seed: int, **metrics: float) -> dict:
    return {"variant": variant, "seed": seed, "metrics": metrics, "config_hash": "x"}


def test_table_marks_a_difference_whose_interval_excludes_zero():
    records = {}
    for s, (b, worse, noisy) in enumerate([(1.0, 3.0, 0.0), (2.0, 5.0, 4.0), (3.0, 7.0, 2.0)]):
        records[("base", s)] = _record("base", s, ol_ade_8s=b)
        records[("worse", s)] = _record("worse", s, ol_ade_8s=worse)  # differences 2, 3, 4: marked
        records[("noisy", s)] = _record("noisy", s, ol_ade_8s=noisy)  # differences -1, 2, -1: not marked
    table = build_table(["base", "worse", "noisy"], "base", [0, 1, 2], records)
    assert table.cell("base", "ol_ade_8s").interval.mean == pytest.approx(2.0)
    assert table.cell("base", "ol_ade_8s").diff is None
    assert [(v, m) for v, m, _ in table.marked()] == [("worse", "ol_ade_8s")]
    assert table.cell("noisy", "ol_ade_8s").diff.mean == pytest.approx(0.0)
    rows = list(csv.DictReader(io.StringIO(to_csv(table))))
    by = {r["variant"]: r for r in rows}
    assert by["worse"]["marked"] == "1" and by["noisy"]["marked"] == "0" and by["base"]["marked"] == "0"
    assert float(by["base"]["half_width"]) == pytest.approx(T_975_2DOF / math.sqrt(3.0))
    assert float(by["worse"]["diff_mean"]) == pytest.approx(3.0) and by["base"]["is_baseline"] == "1"
    assert by["worse"]["values"] == "0:3.0;1:5.0;2:7.0"
    md = to_markdown(table)
    assert "**+3 ± 2.5** \\*" in md  # the difference table
    assert "| ADE @8 s (m) | 2 ± 2.5 |" in md


def test_closed_loop_metrics_of_both_drives_are_keyed_by_mode_and_tabulated_side_by_side():
    raw = {"scenarios": 4, "ok": 3, "failed": 1, "crashed": 0.5, "at_fault": 1 / 3, "plan_ms_mean": 9.0}
    refined = {"scenarios": 4, "ok": 4, "failed": 0, "crashed": 0.25, "at_fault": 0.0}
    metrics = closed_loop_metrics({"raw": raw, "refined": refined}, ("raw", "refined"))
    # counts and timings are not scores; the failed runs of both drives are counted together
    assert metrics == {"cl_crashed@raw": 0.5, "cl_at_fault@raw": 1 / 3, "cl_crashed@refined": 0.25,
                       "cl_at_fault@refined": 0.0, "cl_failed": 1.0}  # fmt: skip
    assert closed_loop_metrics(refined, ("refined",)) == {"cl_crashed": 0.25, "cl_at_fault": 0.0, "cl_failed": 0.0}
    records = {}
    for s, (b, v) in enumerate([(0.6, 0.2), (0.4, 0.2), (0.8, 0.4)]):
        records[("l1", s)] = _record("l1", s, ol_ade_8s=1.0, **{"cl_at_fault@refined": b, "cl_at_fault@raw": b})
        records[("col", s)] = _record("col", s, ol_ade_8s=1.0, **{"cl_at_fault@refined": v, "cl_at_fault@raw": b})
    table = build_table(["l1", "col"], "l1", [0, 1, 2], records)
    # raw beside refined, after the open loop; labels name the drive, lower is better for both
    assert table.metrics == ["ol_ade_8s", "cl_at_fault@raw", "cl_at_fault@refined"]
    assert metric_label("cl_at_fault@raw") == "at-fault collision rate, raw"
    assert better_direction("cl_at_fault@refined") == better_direction("cl_crashed") == -1
    # refined differences -0.4, -0.2, -0.4: mean -1/3, sd 0.1155, half 4.303 * 0.1155 / sqrt 3 = 0.287
    diff = table.cell("col", "cl_at_fault@refined").diff
    assert diff.mean == pytest.approx(-1 / 3) and diff.half_width == pytest.approx(0.2868, abs=1e-4)
    assert [(v, m) for v, m, _ in table.marked()] == [("col", "cl_at_fault@refined")]
    assert "| at-fault collision rate, raw | 0.6 ± 0.5 |" in to_markdown(table)


def test_at_fault_share_counts_finished_rows_with_an_at_fault_collision():
    logs = [{"status": "ok", "collisions_at_fault": 2}, {"status": "ok", "collisions_at_fault": 0},
            {"status": "failed", "collisions_at_fault": None}, {"status": "ok", "collisions_at_fault": 0}]  # fmt: skip
    assert at_fault_share(logs) == pytest.approx(1 / 3)  # 1 of the 3 finished; 2 collisions count once
    # highway-env names no fault: every ego crash counts
    highway = [{"status": "ok", "crashed": 1}, {"status": "ok", "crashed": 0}]
    assert at_fault_share(highway) == 0.5 and at_fault_share([{"status": "failed"}]) is None


def test_with_one_seed_nothing_is_marked_and_the_page_says_so():
    records = {("a", 0): _record("a", 0, cl_score=0.5), ("b", 0): _record("b", 0, cl_score=0.9)}
    table = build_table(["a", "b"], "a", [0], records)
    assert table.marked() == [] and table.cell("b", "cl_score").diff.mean == pytest.approx(0.4)
    assert any("one seed" in n for n in table.notes)
    assert "no intervals" in to_html(table).lower()


class _Text(HTMLParser):
    def __init__(self):
        super().__init__()
        self.text, self.tags, self.images = [], [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        if tag == "img":
            self.images.append(dict(attrs)["src"])

    def handle_data(self, data):
        self.text.append(data)


def test_html_escapes_data_text():
    records = {("a", 0): _record("a", 0, cl_score=0.5)}
    evil = "<script>alert('x')</script> & co"
    table = build_table(["a"], "a", [0], records, failures=[{"variant": "a", "seed": 1, "error": evil}])
    page = to_html(table)
    assert "<script>" not in page and "&lt;script&gt;" in page
    parser = _Text()
    parser.feed(page)
    assert "script" not in parser.tags and evil in "".join(parser.text)


# --- grid validation -------------------------------------------------------------------------------

BASE = {"base": {"model": {"hidden": 32, "context": 32, "heads": 2}, "train": {"epochs": 1}}}


def _grid(*variants: dict, **tables) -> dict:
    return {**BASE, **tables, "variant": list(variants)}


@pytest.mark.parametrize(
    ("grid", "words"),
    [
        (_grid({"name": "a", "loss": {"jerkk": 1e-5}}), ["variant 'a'", "jerkk"]),
        (_grid({"name": "a"}, {"name": "b", "losses": {"jerk": 1.0}}), ["variant 'b'", "losses"]),
        (_grid({"name": "a", "model": {"readout": "median"}}), ["variant 'a'", "readout"]),
        (_grid({"name": "a", "model": {"width": 3}}), ["variant 'a'", "width"]),
        (_grid({"name": "a", "train": {"seed": 3}}), ["variant 'a'", "train.seed", "--seeds"]),
        (_grid({"name": "a", "model": {"agent_repr": "image_boxes"}}), ["variant 'a'", "agent_repr", "features"]),
        (_grid({"name": "a", "features": {"agent_repr": "lidar"}}), ["variant 'a'", "agent_repr"]),
        (_grid({"name": "a", "features": {"sample": {"horizon": 3}}}), ["variant 'a'", "sample.horizon"]),
        (_grid({"name": "a", "loss": 1.0}), ["variant 'a'", "loss", "table"]),
        (_grid({"name": "a", "baseline": "yes"}), ["variant 'a'", "baseline"]),
        (_grid({"name": "a", "baseline": True}, {"name": "b", "baseline": True}), ["more than one", "'a'", "'b'"]),
        (_grid({"name": "a"}, {"name": "a"}), ["'a'", "more than once"]),
        (_grid({"name": "a/b"}), ["name", "a/b"]),
        (_grid({"loss": {"jerk": 1.0}}), ["#1", "name"]),
        (_grid(), ["no [[variant]]"]),
        ({**_grid({"name": "a"}), "evaluation": {}}, ["evaluation"]),
        (_grid({"name": "a"}, eval={"closed_loop": 3}), ["[eval]", "closed_loop"]),
        (_grid({"name": "a"}, eval={"duration_s": -1.0}), ["[eval]", "duration_s"]),
        (_grid({"name": "a"}, data={"sources": "x"}), ["[data]", "sources"]),
        ({"base": {"optim": {}}, "variant": [{"name": "a"}]}, ["[base]", "optim"]),
        ({"base": {"train": {"seed": 1}}, "variant": [{"name": "a"}]}, ["[base]", "train.seed"]),
    ],
)
def test_grid_errors_name_the_variant_and_key(grid, words):
    with pytest.raises(GridError) as e:
        grid_from_dict(grid, where="g.toml")
    for w in words:
        assert w in str(e.value)
    assert "g.toml" in str(e.value)


def test_grid_resolution_and_default_baseline():
    g = grid_from_dict(_grid({"name": "l1"}, {"name": "jerk", "loss": {"jerk": 1e-5}, "train": {"epochs": 2}}))
    assert g.baseline.name == "l1"
    jerk = g.variant("jerk")
    assert jerk.train.loss.jerk == 1e-5 and jerk.train.loss.imitation == 1.0
    assert jerk.train.epochs == 2 and g.variant("l1").train.epochs == 1  # overrides stay per variant
    assert jerk.train.model.hidden == 32
    g2 = grid_from_dict(_grid({"name": "l1"}, {"name": "max", "baseline": True, "model": {"readout": "max"}}))
    assert g2.baseline.name == "max" and g2.variant("max").train.model.readout == "max"


@pytest.mark.parametrize("name", ["ablation.toml", "ablation-quick.toml"])
def test_example_grids_ablate_the_training_recipe(name):
    g = load_grid(REPO / "configs" / name)
    recipe = TrainConfig.from_toml(REPO / "configs" / "train.toml")
    v = {x.name: x for x in g.variants}
    assert g.baseline.name == "l1"
    assert {"l1", "l1+jerk", "l1+curvature", "l1+collision", "all"} <= set(v)
    assert g.eval.modes == ("raw", "refined")  # every run driven both ways
    base = v["l1"].train
    assert base.loss.jerk == base.loss.curvature == base.loss.collision == 0.0 and base.loss.imitation == 1.0
    # the base is the recipe's network and levers, its auxiliary losses off; "all" is the recipe's losses
    assert base.model == replace(recipe.model, agent_repr=base.model.agent_repr, agent_features=base.model.agent_features,
                                 map_features=base.model.map_features)  # fmt: skip
    assert (base.mirror, base.history_dropout) == (recipe.mirror, recipe.history_dropout)
    assert v["all"].train.loss == recipe.loss
    for term in ("jerk", "curvature", "collision"):
        assert getattr(v[f"l1+{term}"].train.loss, term) == getattr(recipe.loss, term) > 0
    assert v["l1"].features == {"agent_repr": "image_boxes", "route": True}
    if "all-bev" in v:
        assert v["all-bev"].features["agent_repr"] == "bev" and v["all-bev"].train.loss == recipe.loss


def test_refine_both_drives_each_run_raw_and_refined():
    assert grid_from_dict(_grid({"name": "a"}, eval={"refine": "both"})).eval.modes == ("raw", "refined")
    assert EvalConfig(refine=True).modes == ("refined",) and EvalConfig(refine=False).modes == ("raw",)
    with pytest.raises(GridError, match=r'\[eval\] refine must be true, false or "both"'):
        grid_from_dict(_grid({"name": "a"}, eval={"refine": "yes"}), where="g.toml")


# --- sources and held-out scenarios ----------------------------------------------------------------


def test_highway_sources_are_read_back_from_scenario_ids():
    manifest = {
        "sources": ["highway-env:merge-v0", "/logs/a"],
        "scenario_ids": ["highway-env/merge-v0/seed-0/episode-0", "highway-env/merge-v0/seed-0/episode-2", "x"],
    }
    specs = source_specs(manifest, DataConfig())
    assert specs == ["highway-env:merge-v0:2:0", "/logs/a"]
    assert source_specs(manifest, DataConfig(sources=("highway-env:highway-v0:5",))) == ["highway-env:highway-v0:5"]
    with pytest.raises(GridError, match="highway-v0"):
        source_specs({"sources": ["highway-env:highway-v0"], "scenario_ids": ["x"]}, DataConfig())
    plan = closed_loop_plan(specs + ["highway-env:merge-v0:3:1000"], scenarios=2, seed_offset=1000)
    # seed 0 -> 1000, but 1000 is a training recording too: moved on to 2000; 1000 -> 2000 as well
    assert plan.highway == ("highway-env:merge-v0:2:2000",) and plan.log_sources == ("/logs/a",)
    assert closed_loop_plan(specs, scenarios=0, seed_offset=1000).highway == ()


def test_open_loop_summary_known_answer():
    rng = np.random.default_rng(0)
    target = np.cumsum(rng.normal(size=(4, 80, 3)) * 0.1, axis=1)
    plan = target.copy()
    plan[..., 1] += 1.0  # 1 m to the side everywhere, heading exact
    groups = np.array([0, 0, 1, 1])
    out = open_loop_summary(plan, target, np.ones((4, 80), bool), groups, 0.1)
    for h in ("3s", "5s", "8s"):
        assert out[f"ol_ade_{h}"] == pytest.approx(1.0) and out[f"ol_fde_{h}"] == pytest.approx(1.0)
        assert out[f"ol_ahe_{h}"] == pytest.approx(0.0) and out[f"ol_miss_rate_{h}"] == 0.0
    # OLS = (ADE score + 2 AHE score + FDE score + 2 FHE score) / 6 = (0.875 + 2 + 0.875 + 2) / 6
    assert out["ol_ols"] == pytest.approx(5.75 / 6.0)
    assert out["ol_frames"] == 4 and out["ol_scenarios"] == 2
    mask = np.ones((4, 80), bool)
    mask[3, 49] = False  # the 5 s sample of one frame is missing: that frame is left out
    plan[3, :, 1] += 20.0
    assert open_loop_summary(plan, target, mask, groups, 0.1)["ol_ade_8s"] == pytest.approx(1.0)
    short = open_loop_summary(plan[:, :30], target[:, :30], mask[:, :30], groups, 0.1)
    assert "ol_ade_3s" in short and "ol_ade_5s" not in short and short["ol_frames"] == 4
    assert short["ol_miss_rate_3s"] == pytest.approx(0.25)  # the frame 21 m off misses (> 6 m)


# --- end to end ------------------------------------------------------------------------------------

TINY = """
[base.model]
hidden = 32
context = 32
heads = 2

[base.train]
epochs = 1
batch_size = 4
device = "cpu"

[eval]
closed_loop_scenarios = 1
duration_s = {duration}
refine = {refine}

[data]
highway_duration_s = 12.0

[[variant]]
name = "l1"

[[variant]]
name = "l1+jerk"
loss = {{ jerk = 1e-5 }}
{extra}
"""


def _write_grid(path: Path, refine: bool | str = False, extra: str = "", duration: float = 2.0) -> Path:
    """The tiny grid; the raw plan drives by default (the QP refiner is slow on an untrained net's plans)."""
    literal = str(refine).lower() if isinstance(refine, bool) else f'"{refine}"'
    path.write_text(TINY.format(refine=literal, extra=extra, duration=duration))
    return path


@pytest.fixture(scope="module")
def highway_cache(tmp_path_factory) -> Path:
    from boxplan.scene.readers.highway import record_highway

    path = tmp_path_factory.mktemp("ablate") / "cache"
    scenarios = record_highway("merge-v0", 2, seed=0, duration_s=12, progress=False)
    build_cache(scenarios, path, FeatureConfig(sample=SampleConfig(window_stride=2), agent_repr="bev"), progress=False)
    return path


def _mtimes(root: Path, pattern: str) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in sorted(root.rglob(pattern))}


def test_tiny_grid_end_to_end_and_resume(tmp_path, highway_cache, monkeypatch, capsys):
    grid = _write_grid(tmp_path / "grid.toml")
    out = tmp_path / "out"
    assert ablate_command(grid, highway_cache, 2, out, 1, progress=False) == 0
    printed = capsys.readouterr().out
    assert "4 run now, 0 already finished, 0 failed" in printed

    for variant in ("l1", "l1+jerk"):
        for seed in (0, 1):
            run = out / "runs" / variant / f"seed{seed}"
            record = json.loads((run / "metrics.json").read_text())
            assert record["variant"] == variant and record["seed"] == seed
            assert record["config"]["train"]["train"]["seed"] == seed
            assert (run / "last.pt").is_file() and (run / "closed_loop" / "results.csv").is_file()
            cl = record["closed_loop"]
            assert cl["scenarios"] == 1 and cl["ok"] == 1, cl
            assert record["metrics"]["cl_progress_m"] > 0 and record["metrics"]["cl_crashed"] in (0.0, 1.0)
            rows = json.loads((run / "closed_loop" / "results.json").read_text())
            assert [r["policy"] for r in rows] == ["planner-raw"]  # [eval] refine = false: the raw plan
            # the open loop scored exactly the validation split's samples, all three horizons
            assert record["open_loop"]["frames"] == record["open_loop"]["val_samples"] > 0
            assert 0 < record["metrics"]["ol_ade_3s"] < record["metrics"]["ol_fde_8s"]
    jerk = json.loads((out / "runs" / "l1+jerk" / "seed0" / "metrics.json").read_text())
    assert jerk["config"]["train"]["loss"]["jerk"] == 1e-5
    assert "jerk" in json.loads((out / "runs" / "l1+jerk" / "seed0" / "history.json").read_text())[0]["train_parts"]

    rows = list(csv.DictReader((out / "ablation.csv").open()))
    assert {r["variant"] for r in rows} == {"l1", "l1+jerk"}
    ade = {r["variant"]: r for r in rows if r["metric"] == "ol_ade_8s"}
    seed_values = [
        json.loads((out / "runs" / "l1" / f"seed{s}" / "metrics.json").read_text())["metrics"]["ol_ade_8s"] for s in (0, 1)
    ]
    assert float(ade["l1"]["mean"]) == pytest.approx(np.mean(seed_values)) and ade["l1"]["n_seeds"] == "2"
    assert ade["l1+jerk"]["diff_n"] == "2" and ade["l1"]["is_baseline"] == "1"
    parser = _Text()
    parser.feed((out / "ablation.html").read_text())
    assert parser.images and all(src.startswith("data:image/png;base64,") for src in parser.images)
    assert "l1+jerk" in "".join(parser.text) and "table" in parser.tags
    md, csv_text = (out / "ablation.md").read_text(), (out / "ablation.csv").read_text()
    assert "## Mean ± 95% interval over seeds" in md and "l1 (baseline)" in md

    # Second invocation: nothing trains, nothing is re-evaluated, the table is the same.
    import boxplan.eval.ablation.runs as runs

    def no_training(*args, **kwargs):
        raise AssertionError("a finished run was trained again")

    monkeypatch.setattr(runs, "train", no_training)
    before = _mtimes(out / "runs", "*.pt") | _mtimes(out / "runs", "metrics.json")
    result = ablate(grid, highway_cache, 2, out, 1, progress=False)
    assert result.trained == [] and len(result.reused) == 4 and not result.failed
    assert _mtimes(out / "runs", "*.pt") | _mtimes(out / "runs", "metrics.json") == before
    assert (out / "ablation.md").read_text() == md and (out / "ablation.csv").read_text() == csv_text


def test_changed_evaluation_reevaluates_without_retraining(tmp_path, highway_cache):
    grid = _write_grid(tmp_path / "grid.toml")
    out = tmp_path / "out"
    ablate(grid, highway_cache, 1, out, 1, progress=False)
    checkpoints = _mtimes(out / "runs", "*.pt")
    _write_grid(grid, duration=1.0)
    result = ablate(grid, highway_cache, 1, out, 1, progress=False)
    assert len(result.trained) == 2  # evaluated again: the eval config is part of the config hash
    assert _mtimes(out / "runs", "*.pt") == checkpoints  # but resumed from last.pt with every epoch done
    rows = json.loads((out / "runs" / "l1" / "seed0" / "closed_loop" / "results.json").read_text())
    assert rows[0]["duration_s"] == pytest.approx(1.0, abs=0.11)
    # a training change retrains from scratch
    grid.write_text(grid.read_text().replace("epochs = 1", "epochs = 2"))
    ablate(grid, highway_cache, 1, out, 1, progress=False)
    assert (out / "runs" / "l1" / "seed0" / "epoch_0002.pt").is_file()


@pytest.mark.slow
def test_closed_loop_drives_the_refined_plan(tmp_path, highway_cache):
    # The QP refiner takes a few hundred ms per plan on an untrained network's plans: a short run.
    grid = _write_grid(tmp_path / "grid.toml", refine=True, duration=0.5)
    result = ablate(grid, highway_cache, 1, tmp_path / "out", 1, progress=False)
    assert not result.failed
    for variant in ("l1", "l1+jerk"):
        run = tmp_path / "out" / "runs" / variant / "seed0"
        rows = json.loads((run / "closed_loop" / "results.json").read_text())
        assert [r["policy"] for r in rows] == ["planner"] and rows[0]["status"] == "ok", rows
        assert json.loads((run / "metrics.json").read_text())["metrics"]["cl_failed"] == 0.0


@pytest.mark.slow
def test_refine_both_drives_the_same_scenarios_raw_and_refined(tmp_path, highway_cache):
    grid = _write_grid(tmp_path / "grid.toml", refine="both", duration=0.5)
    result = ablate(grid, highway_cache, 1, tmp_path / "out", 1, progress=False)
    assert not result.failed
    run = tmp_path / "out" / "runs" / "l1" / "seed0"
    record = json.loads((run / "metrics.json").read_text())
    rows = {m: json.loads((run / "closed_loop" / m / "results.json").read_text()) for m in ("raw", "refined")}
    assert [r["policy"] for r in rows["raw"]] == ["planner-raw"] and [r["policy"] for r in rows["refined"]] == ["planner"]
    assert [r["scenario_id"] for r in rows["raw"]] == [r["scenario_id"] for r in rows["refined"]]
    assert set(record["closed_loop"]) == {"raw", "refined"}
    for mode in ("raw", "refined"):
        assert record["metrics"][f"cl_at_fault@{mode}"] == at_fault_share(rows[mode])
        assert record["metrics"][f"cl_progress_m@{mode}"] == pytest.approx(rows[mode][0]["progress_m"])
    assert record["metrics"]["cl_failed"] == 0.0 and "cl_crashed" not in record["metrics"]
    md = (tmp_path / "out" / "ablation.md").read_text()
    assert "| crash rate, raw |" in md and "| crash rate, refined |" in md
    assert result.table.runs[0]["closed_loop_ok"] == 2  # one scenario, driven twice


def test_feature_variant_gets_a_rebuilt_cache_once(tmp_path, highway_cache):
    extra = '[[variant]]\nname = "boxes"\nfeatures = { agent_repr = "image_boxes" }\n'
    grid = load_grid(_write_grid(tmp_path / "grid.toml", extra=extra))
    cache = FeatureCache(highway_cache)
    tasks = plan_runs(grid, cache, 1, tmp_path / "out", 1, progress=False)
    by = {t.variant: t for t in tasks}
    assert by["l1"].cache == highway_cache and by["l1+jerk"].cache == highway_cache
    rebuilt = by["boxes"].cache
    assert rebuilt.parent == tmp_path / "out" / "caches"
    boxes = FeatureCache(rebuilt)
    assert boxes.config == replace(cache.config, agent_repr="image_boxes")
    assert boxes.scenario_ids == cache.scenario_ids
    np.testing.assert_array_equal(boxes.sample_keys(), cache.sample_keys())  # the same split for every variant
    assert by["boxes"].train.model.agent_repr == "image_boxes" and by["boxes"].train.model.agent_features == 5
    assert by["boxes"].closed_loop.highway == ("highway-env:merge-v0:1:1000",)
    stamp = (rebuilt / "manifest.json").stat().st_mtime_ns
    again = plan_runs(grid, cache, 1, tmp_path / "out", 1, progress=False)
    assert {t.cache for t in again} == {highway_cache, rebuilt}
    assert (rebuilt / "manifest.json").stat().st_mtime_ns == stamp  # built once

    # re-recorded with the wrong length: other samples, refused with the fix named
    wrong = replace(grid, data=DataConfig(highway_duration_s=20.0))
    with pytest.raises(CacheError, match="highway_duration_s"):
        plan_runs(wrong, cache, 1, tmp_path / "out2", 1, progress=False)


def test_horizon_mismatch_is_refused_before_training(tmp_path, highway_cache):
    grid = load_grid(_write_grid(tmp_path / "grid.toml", extra='[[variant]]\nname = "short"\nmodel = { horizon = 30 }\n'))
    with pytest.raises(GridError, match=r"variant 'short'.*horizon"):
        plan_runs(grid, FeatureCache(highway_cache), 1, tmp_path / "out", 1, progress=False)
    assert not (tmp_path / "out" / "runs").exists()


@pytest.mark.slow
def test_parallel_jobs_match_one_job(tmp_path, highway_cache):
    grid = _write_grid(tmp_path / "grid.toml")
    serial = ablate(grid, highway_cache, 2, tmp_path / "serial", 1, progress=False)
    parallel = ablate(grid, highway_cache, 2, tmp_path / "parallel", 2, progress=False)
    assert not parallel.failed and sorted(parallel.trained) == sorted(serial.trained)
    for key, cell in serial.table.cells.items():
        other = parallel.table.cells[key]
        assert other.values.keys() == cell.values.keys()
        for s, v in cell.values.items():
            assert other.values[s] == pytest.approx(v, rel=1e-3, abs=1e-6), key


def test_log_cache_replays_its_validation_scenarios(tmp_path):
    logs = shared_data("scenarionet", "nuscenes_0")
    cache = tmp_path / "cache"
    build_cache(load_scenarios(str(logs)), cache, FeatureConfig(sample=SampleConfig(window_stride=20)), progress=False)
    grid = _write_grid(tmp_path / "grid.toml").read_text().replace('name = "l1+jerk"', 'name = "l1+jerk"\nbaseline = true')
    (tmp_path / "grid.toml").write_text(grid)
    result = ablate(tmp_path / "grid.toml", cache, 1, tmp_path / "out", 1, progress=False)
    assert not result.failed and result.table.baseline == "l1+jerk"
    features = FeatureCache(cache)
    record = json.loads((tmp_path / "out" / "runs" / "l1" / "seed0" / "metrics.json").read_text())
    rows = json.loads((tmp_path / "out" / "runs" / "l1" / "seed0" / "closed_loop" / "results.json").read_text())
    _, val = split_indices(features, 0.2, 0)
    held_out = {features.scenario_ids[i] for i in features.sample_keys()[val, 0]}
    assert len(rows) == 1 and rows[0]["scenario_id"] in held_out  # never a training scenario
    assert rows[0]["status"] == "ok" and 0.0 <= record["metrics"]["cl_score"] <= 1.0
    assert "cl_drivable_area_compliance" in record["metrics"]


# --- closed loop on logs: a log that cannot be read fails only its own row ------------------------


def _log_task(tmp_path: Path, logs: Path, cache: Path) -> RunTask:
    scenarios = 3
    return RunTask(
        variant="l1", seed=0, train=TrainConfig(), features=FeatureConfig(agent_repr="bev").to_dict(), cache=cache,
        run_dir=tmp_path / "run", train_hash="train", config_hash="config",
        eval=EvalConfig(closed_loop_scenarios=scenarios, duration_s=1.0, refine=False),
        closed_loop=ClosedLoopPlan((), (str(logs),), scenarios),
    )  # fmt: skip


def test_a_corrupt_log_fails_only_its_own_closed_loop_row(tmp_path):
    from boxplan.model import ModelConfig, PlannerNet, save_checkpoint

    logs = tmp_path / "logs"
    good = {name: write(logs / f"{name}.pkl", log_pickle(f"scene-{name}", steps=120)).read_bytes() for name in "abcd"}
    cache_path = tmp_path / "cache"
    build_cache(read_scenarios(logs), cache_path, FeatureConfig(sample=SampleConfig(window_stride=10)), progress=False)
    cache = FeatureCache(cache_path)
    assert cache.scenario_ids == ["scene-a", "scene-b", "scene-c", "scene-d"]
    held_out = np.flatnonzero(np.isin(cache.sample_keys()[:, 0], [1, 2]))  # scene-b and scene-c
    config = ModelConfig(hidden=32, context=32, heads=2, agent_repr="bev", agent_features=20)
    checkpoint = tmp_path / "planner.pt"
    save_checkpoint(checkpoint, PlannerNet(config), {"model": config.to_dict(), "features": FeatureConfig(agent_repr="bev").to_dict()})
    task = _log_task(tmp_path, logs, cache_path)

    def closed_loop_rows() -> tuple[list[dict], list[tuple[str, str]]]:
        closed_loop_eval(task, cache, held_out, checkpoint)
        rows = json.loads((task.run_dir / "closed_loop" / "results.json").read_text())
        return rows, [(r["scenario_id"], r["status"]) for r in rows]

    write(logs / "a.pkl", b"not a pickle")  # a training log: no row of the closed loop is its
    _, result = closed_loop_rows()
    assert result == [("scene-b", "ok"), ("scene-c", "ok")]

    write(logs / "a.pkl", good["a"])
    write(logs / "b.pkl", good["b"][:1500])  # a held-out log, truncated since the cache was built
    rows, result = closed_loop_rows()
    assert result == [("scene-b", "failed"), ("scene-c", "ok")]
    assert rows[0]["source"] == str(logs / "b.pkl")
    assert "held-out scenario 'scene-b' is in no readable log" in rows[0]["error"] and str(logs / "b.pkl") in rows[0]["error"]
    assert rows[1]["steps"] == 10 and (logs / "b.pkl").stat().st_size == 1500  # 1 s driven; b left as it was
    summary = json.loads((task.run_dir / "closed_loop" / "summary.json").read_text())
    assert (summary["ok"], summary["failed"]) == (1, 1)

    (logs / "b.pkl").unlink()  # gone, nothing unreadable: the row says so
    [(scenario_id, source)] = held_out_logs((str(logs),), ["scene-b"])
    with pytest.raises(ScenarioError, match=rf"'scene-b' is in none of the log sources {logs}"):
        source()


# --- the collision probe ---------------------------------------------------------------------------


def _crash_rollout(path: Path, agent_xy: tuple[float, float]) -> Path:
    """A 2 s rollout heading +x at 5 m/s, one 4 x 2 m car standing at agent_xy, the plans driving on."""
    steps = 21
    x = np.arange(steps) * 0.5
    ego = np.stack([x, np.zeros(steps), np.zeros(steps), np.full(steps, 5.0), np.zeros(steps)], -1)
    t = np.arange(1, 81) * 0.1
    plans = np.stack([np.stack([x[s] + 5.0 * t, np.zeros(80), np.zeros(80)], -1) for s in range(steps - 1)])
    agents = np.broadcast_to(np.array([*agent_xy, 0.0, 0.0, 0.0]), (1, steps, 5)).copy()
    np.savez(path, ego=ego, plans=plans, agents=agents, agents_valid=np.ones((1, steps), bool),
             agents_size=np.array([[4.0, 2.0]]))  # fmt: skip
    return path


def test_crash_rows_say_where_the_other_car_was_and_whether_the_plan_saw_it(tmp_path):
    from boxplan.eval.ablation.probe import _crash_row

    # ego ends at x = 10; a car 6 m ahead of it, its rear at 14: the plan 1 s before (from x = 5, 5 m/s)
    # ends at x = 10, the ego's front circle reaching past 12.6, within the 1 m margin of it
    ahead = _crash_row(_crash_rollout(tmp_path / "a.npz", (16.0, 0.0)), {"scenario_id": "a"}, margin=1.0)
    assert ahead["other"] == "ahead" and ahead["other_xy"] == pytest.approx([6.0, 0.0])
    assert ahead["speed"] == pytest.approx(5.0) and ahead["plan_saw_it"] and 0 < ahead["plan_clearance_before"] < 1
    # a car 16 m behind, never in the way of the plan driven from x = 5
    behind = _crash_row(_crash_rollout(tmp_path / "b.npz", (-6.0, 0.0)), {"scenario_id": "b"}, margin=1.0)
    assert behind["other"] == "behind" and not behind["plan_saw_it"]
    # beside, 10 m to the left: clearance 10 - 1 (half width) - the ego circles' radius, well over the margin
    beside = _crash_row(_crash_rollout(tmp_path / "c.npz", (10.0, 10.0)), {"scenario_id": "c"}, margin=1.0)
    assert beside["other"] == "beside" and 7.0 < beside["plan_clearance_before"] < 9.0
