"""`boxplan simulate --workers N` and `--resume`: the outputs of a serial run, a dead worker is its rows only."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from boxplan import cli
from boxplan.eval import pool
from boxplan.eval.runner import PolicySpec, RunFolderError, run_simulations
from boxplan.eval.simulate import SimConfig
from tests.conftest import shared_data
from tests.eval.test_runner import log_pickle, write

SIM = SimConfig(duration_s=1.0)
TIMINGS = ("wall_s", "plan_ms_mean")  # measured, so never equal between two runs


def without_timings(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMINGS} for r in rows]


def saved(out: Path) -> tuple[list[dict], str, dict[str, dict[str, np.ndarray]]]:
    """results.json (without timings and tracebacks: a failure's stack names the function that ran
    it) and results.csv without timings, and every rollout's arrays (npz bytes hold a clock)."""
    rows = [{k: v for k, v in r.items() if k != "traceback"} for r in without_timings(json.loads((out / "results.json").read_text()))]
    header, *lines = (out / "results.csv").read_text().splitlines()
    keep = [i for i, k in enumerate(header.split(",")) if k not in TIMINGS]
    csv = "\n".join(",".join(c for i, c in enumerate(line.split(",")) if i in keep) for line in [header, *lines])
    rollouts = {}
    for path in sorted((out / "rollouts").iterdir()):
        with np.load(path) as data:
            rollouts[path.name] = {k: data[k] for k in data.files}
    return rows, csv, rollouts


# Another process may round the network's float32 kernels differently (BLAS and oneDNN pick kernels and
# blockings per process and CPU; on CI's machine a fresh worker's first raw plan differed by 1e-4
# relative), and a closed loop carries such a difference on. So numbers agree to these tolerances (far
# below what another scenario or config gives); statuses, steps, texts and counts are equal.
REL = 1e-4
POSE_ABS = 1e-3  # metres and radians in the rollout files


def assert_rows_match(a: list[dict], b: list[dict]) -> None:
    """Rows with the same keys, texts and counts, and numbers equal to REL."""
    assert [sorted(r) for r in a] == [sorted(r) for r in b]
    for ra, rb in zip(a, b):
        for key, value in ra.items():
            if isinstance(value, float):
                assert rb[key] == pytest.approx(value, rel=REL, abs=1e-6), (ra["index"], key)
            else:
                assert rb[key] == value, (ra["index"], key)


def _csv_rows(text: str) -> list[dict]:
    def value(cell: str):  # noqa: ANN202
        try:
            return float(cell)
        except ValueError:
            return cell

    header, *lines = text.splitlines()
    return [dict(zip(header.split(","), map(value, line.split(",")))) | {"index": i} for i, line in enumerate(lines)]


def assert_same_outputs(a: Path, b: Path) -> None:
    rows_a, csv_a, rollouts_a = saved(a)
    rows_b, csv_b, rollouts_b = saved(b)
    assert_rows_match(rows_a, rows_b)
    assert_rows_match(_csv_rows(csv_a), _csv_rows(csv_b))
    assert list(rollouts_a) == list(rollouts_b)
    for name, arrays in rollouts_a.items():
        assert list(arrays) == list(rollouts_b[name])
        for key, value in arrays.items():
            if value.dtype.kind == "f":
                np.testing.assert_allclose(rollouts_b[name][key], value, rtol=REL, atol=POSE_ABS, err_msg=f"{name}: {key}")
            else:
                np.testing.assert_array_equal(value, rollouts_b[name][key], err_msg=f"{name}: {key}")


def die_on_index_1(index: int, *args) -> dict:
    """A worker task whose process dies on scenario 1, as a segfault would."""
    if index == 1:
        os._exit(3)
    return pool.run_index(index, *args)


def with_modules(index: int, *args) -> dict:
    """A worker task that also says what its process had imported: torch._dynamo comes only from the
    fork server's preload here (the IDM policy builds no network)."""
    return {**pool.run_index(index, *args), "dynamo": "torch._dynamo" in sys.modules, "threads": torch.get_num_threads()}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """A small network whose features match the default FeatureConfig, its weights nudged off zero
    so that its plans move (and the refiner has work to do)."""
    from boxplan.model import ModelConfig, PlannerNet, save_checkpoint
    from boxplan.scene.features import FeatureConfig

    torch.manual_seed(0)
    features = FeatureConfig()
    config = ModelConfig(
        hidden=32, context=32, heads=2, agent_features=features.agent_features, agent_repr=features.agent_repr,
        map_features=features.map_features,
    )
    model = PlannerNet(config)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    path = tmp_path_factory.mktemp("ckpt") / "planner.pt"
    save_checkpoint(path, model, {"model": config.to_dict(), "features": features.to_dict()})
    return path


@pytest.fixture()
def logs(tmp_path) -> Path:
    folder = tmp_path / "logs"
    for name in "abcd":
        write(folder / f"{name}.pkl", log_pickle(f"scene-{name}"))
    write(folder / "e.pkl", b"not a pickle")  # a failed row, in its place, in both runs
    return folder


def test_two_workers_give_the_serial_runs_rows_and_files(tmp_path, logs, checkpoint, one_thread):
    spec = PolicySpec(str(checkpoint))  # the planner with its refiner
    serial, _ = run_simulations(spec, str(logs), tmp_path / "serial", SIM, progress=False)
    parallel, summary = run_simulations(spec, str(logs), tmp_path / "two", SIM, progress=False, workers=2)
    assert [r["status"] for r in serial] == ["ok"] * 4 + ["failed"]
    assert_rows_match(without_timings(parallel), without_timings(serial))
    assert_same_outputs(tmp_path / "serial", tmp_path / "two")
    assert (summary["ok"], summary["failed"]) == (4, 1)


@pytest.mark.slow
def test_two_workers_on_shared_logs_give_the_serial_runs_rows(tmp_path, checkpoint, one_thread):
    logs = shared_data("scenarionet", "nuscenes_0")
    spec = PolicySpec(str(checkpoint))
    serial, _ = run_simulations(spec, str(logs), tmp_path / "serial", SIM, progress=False)
    parallel, _ = run_simulations(spec, str(logs), tmp_path / "two", SIM, progress=False, workers=2)
    assert len(serial) >= 2 and all(r["status"] == "ok" for r in serial)
    assert_rows_match(without_timings(parallel), without_timings(serial))
    assert_same_outputs(tmp_path / "serial", tmp_path / "two")


def test_workers_fork_from_a_server_that_imported_the_planner_once(tmp_path, logs):
    rows, _ = run_simulations(PolicySpec("idm"), str(logs), tmp_path / "run", SIM, progress=False, workers=2, task=with_modules)
    assert all(r["dynamo"] for r in rows)  # imported before the fork, not by each worker
    assert all(r["threads"] == 1 for r in rows)  # and still one torch thread per worker


def test_a_worker_that_dies_fails_its_scenarios_row_and_the_others_run(tmp_path, logs):
    rows, summary = run_simulations(
        PolicySpec("idm"), str(logs), tmp_path / "run", SIM, progress=False, workers=2, task=die_on_index_1
    )
    assert [r["index"] for r in rows] == [0, 1, 2, 3, 4]
    assert [r["status"] for r in rows] == ["ok", "failed", "ok", "ok", "failed"]
    assert "BrokenProcessPool" in rows[1]["error"] and str(logs / "b.pkl") in rows[1]["error"]
    assert rows[1]["source"] == str(logs / "b.pkl")
    assert "not a pickle" not in rows[4]["error"] and "BrokenProcessPool" not in rows[4]["error"]
    assert (summary["ok"], summary["failed"]) == (3, 2)
    assert sorted(p.name for p in (tmp_path / "run" / "rollouts").iterdir()) == [
        f"{i:04d}_scene-{n}.npz" for i, n in ((0, "a"), (2, "c"), (3, "d"))
    ]


def test_resume_runs_only_the_unfinished_rows_and_ends_as_a_whole_run(tmp_path, logs):
    spec = PolicySpec("idm")
    run_simulations(spec, str(logs), tmp_path / "whole", SIM, progress=False)
    out = tmp_path / "run"
    first, _ = run_simulations(spec, str(logs), out, SIM, progress=False, workers=2, task=die_on_index_1)
    assert first[1]["status"] == "failed"
    resumed, summary = run_simulations(spec, str(logs), out, SIM, progress=False, workers=2, resume=True)
    for i in (0, 2, 3):  # finished: the very rows of the first run, not run again
        assert resumed[i] == first[i]
    assert resumed[1]["status"] == "ok" and resumed[4]["status"] == "failed"  # unfinished: run again
    assert_same_outputs(tmp_path / "whole", out)
    assert (summary["ok"], summary["failed"]) == (4, 1)


def test_resume_accepts_only_its_own_runs_folder(tmp_path, logs):
    out = tmp_path / "run"
    run_simulations(PolicySpec("idm"), str(logs), out, SIM, progress=False)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(RunFolderError, match=r"--resume continues only the same run.*differs in config"):
        run_simulations(PolicySpec("idm"), str(logs), out, SimConfig(duration_s=2.0), progress=False, resume=True)
    with pytest.raises(RunFolderError, match=r"differs in policy"):
        run_simulations(PolicySpec("expert"), str(logs), out, SIM, progress=False, resume=True)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    notes = write(tmp_path / "notes" / "todo.txt", b"keep me")
    with pytest.raises(RunFolderError, match="not a boxplan simulate run"):
        run_simulations(PolicySpec("idm"), str(logs), notes.parent, SIM, progress=False, resume=True)


def test_resume_of_a_missing_folder_is_a_whole_run(tmp_path, logs):
    rows, _ = run_simulations(PolicySpec("idm"), str(logs), tmp_path / "new", SIM, progress=False, resume=True)
    assert [r["status"] for r in rows] == ["ok"] * 4 + ["failed"]


def test_the_cli_runs_workers_and_resumes(tmp_path, logs, capsys):
    out = tmp_path / "run"
    base = ["simulate", "--planner", "idm", "--scenarios", str(logs), "--out", str(out), "--quiet", "--duration", "1"]
    assert cli.main([*base, "--workers", "2"]) == 0
    first = json.loads((out / "results.json").read_text())
    assert cli.main([*base, "--workers", "2", "--resume"]) == 0
    again = json.loads((out / "results.json").read_text())
    assert again[:4] == first[:4]  # the ok rows were kept, not rerun
    assert "4 ok, 1 failed" in capsys.readouterr().out
