"""`boxplan simulate --ray` and `boxplan ablate --ray` on a local Ray cluster of 2 CPUs: the rows and
files of a serial run, a dead worker fails its own row, resume runs only what is missing."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

from boxplan import cli
from boxplan.eval import pool
from boxplan.eval.runner import PolicySpec, run_simulations
from tests.eval.test_ablate import _write_grid, highway_cache  # noqa: F401 (fixture)
from tests.eval.test_pool import (  # noqa: F401
    SIM,
    assert_rows_match,
    assert_same_outputs,
    checkpoint,
    logs,
    without_timings,
)

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def ray_cluster():
    """A local cluster of 2 CPUs for the module (its workers import this checkout's tests), shut down after."""
    ray = pytest.importorskip("ray", reason="pip install 'boxplan[ray]'")
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, runtime_env={"env_vars": {"PYTHONPATH": path}})
    yield ray
    ray.shutdown()


def die_on_index_1(index: int, *args) -> dict:
    """A task whose worker process dies on scenario 1, as a segfault would."""
    if index == 1:
        os._exit(3)
    return pool.run_index(index, *args)


@pytest.mark.slow
def test_ray_gives_the_serial_runs_rows_and_files(tmp_path, logs, checkpoint, ray_cluster, one_thread):  # noqa: F811
    spec = PolicySpec(str(checkpoint))  # the planner with its refiner
    serial, _ = run_simulations(spec, str(logs), tmp_path / "serial", SIM, progress=False)
    on_ray, summary = run_simulations(spec, str(logs), tmp_path / "ray", SIM, progress=False, ray=True)
    assert [r["status"] for r in serial] == ["ok"] * 4 + ["failed"]
    assert_rows_match(without_timings(on_ray), without_timings(serial))
    assert_same_outputs(tmp_path / "serial", tmp_path / "ray")
    assert (summary["ok"], summary["failed"]) == (4, 1)


@pytest.mark.slow
def test_a_dead_ray_worker_fails_its_row_and_resume_finishes_the_run(tmp_path, logs, ray_cluster, capsys):  # noqa: F811
    spec = PolicySpec("idm")
    run_simulations(spec, str(logs), tmp_path / "whole", SIM, progress=False)
    out = tmp_path / "run"
    first, summary = run_simulations(spec, str(logs), out, SIM, progress=False, ray=True, task=die_on_index_1)
    assert [r["status"] for r in first] == ["ok", "failed", "ok", "ok", "failed"]
    assert "the Ray task running" in first[1]["error"] and str(logs / "b.pkl") in first[1]["error"]
    assert "not a readable pickle" in first[4]["error"]  # the corrupt log's own error, not a lost worker
    assert (summary["ok"], summary["failed"]) == (3, 2)
    args = ["simulate", "--planner", "idm", "--scenarios", str(logs), "--out", str(out), "--quiet", "--duration", "1"]
    assert cli.main([*args, "--ray", "--resume"]) == 0  # the connection made above is used and kept
    assert "4 ok, 1 failed" in capsys.readouterr().out
    resumed = json.loads((out / "results.json").read_text())
    assert [resumed[i] for i in (0, 2, 3)] == [first[i] for i in (0, 2, 3)]  # kept, not run again
    assert_same_outputs(tmp_path / "whole", out)
    assert ray_cluster.is_initialized()


@pytest.mark.slow
def test_ablate_on_ray_matches_one_job_and_resumes(tmp_path, highway_cache, ray_cluster):  # noqa: F811
    from boxplan.eval.ablation import ablate

    cache = highway_cache
    grid = _write_grid(tmp_path / "grid.toml")
    serial = ablate(grid, cache, 1, tmp_path / "serial", 1, progress=False)
    on_ray = ablate(grid, cache, 1, tmp_path / "ray", 1, progress=False, ray=True)
    assert not on_ray.failed and sorted(on_ray.trained) == sorted(serial.trained) == [("l1", 0), ("l1+jerk", 0)]
    for key, cell in serial.table.cells.items():
        other = on_ray.table.cells[key]
        assert other.values.keys() == cell.values.keys()
        for s, v in cell.values.items():
            assert other.values[s] == pytest.approx(v, rel=1e-3, abs=1e-6), key
    again = ablate(grid, cache, 1, tmp_path / "ray", 1, progress=False, ray=True)
    assert again.trained == [] and sorted(again.reused) == sorted(serial.trained)


def test_ray_without_the_extra_names_its_pip_line(tmp_path, logs, monkeypatch, capsys):  # noqa: F811
    monkeypatch.setitem(sys.modules, "ray", None)  # as if it were not installed
    out = tmp_path / "run"
    args = ["simulate", "--planner", "idm", "--scenarios", str(logs), "--out", str(out), "--quiet", "--ray"]
    assert cli.main(args) == 1
    assert "pip install 'boxplan[ray]'" in capsys.readouterr().err
    assert not out.exists()  # refused before the out folder was made
