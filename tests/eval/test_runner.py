"""`boxplan simulate`'s runner: a failing scenario is a row, never the run; an out folder holds one run.

Logs are written here as ScenarioNet pickles (a straight road, the ego at 10 m/s and a car ahead), so
that every row goes through the real listing and reading; corrupt ones are random or truncated bytes.
"""

from __future__ import annotations

import json
import pickle
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from boxplan import cli
from boxplan.eval.policies import ConstantVelocityPolicy, ExpertPolicy, IDMPolicy
from boxplan.eval.report import build_report
from boxplan.eval.report.data import load_rollout, rollout_name
from boxplan.eval.runner import PolicySpec, RunFolderError, ScenarioSource, run_simulations
from boxplan.eval.simulate import SimConfig, simulate
from boxplan.kinematics import Limits, VehicleParams
from boxplan.model import ModelConfig, PlannerNet, save_checkpoint
from boxplan.scene.features import FeatureConfig
from boxplan.scene.scenario import ScenarioError
from tests.conftest import shared_data, straight_scenario

SIM = SimConfig(duration_s=1.0)  # 10 steps from t = 2 s: enough to score, quick to run
BASELINE_NAMES = ("expert", "constant-velocity", "idm")


def _track(x0: float, steps: int, dt: float) -> dict:
    t = np.arange(steps) * dt
    return {
        "type": "VEHICLE",
        "state": {
            "position": np.column_stack([x0 + 10.0 * t, np.zeros(steps), np.zeros(steps)]),
            "heading": np.zeros(steps),
            "velocity": np.tile([10.0, 0.0], (steps, 1)),
            "length": np.full((steps, 1), 4.5),
            "width": np.full((steps, 1), 1.9),
            "valid": np.ones(steps),
        },
        "metadata": {"type": "vehicle.car"},
    }


def log_pickle(scenario_id: str, steps: int = 60, dt: float = 0.1) -> bytes:
    """A ScenarioNet scenario of `steps` steps of `dt` s: the ego and a car 15 m ahead on one lane."""
    lane = np.array([[-50.0, 0.0], [300.0, 0.0]])
    data = {
        "id": scenario_id,
        "length": steps,
        "metadata": {"sdc_id": "ego", "sample_rate": dt, "ts": np.arange(steps) * dt, "scenario_id": scenario_id},
        "tracks": {"ego": _track(0.0, steps, dt), "car": _track(15.0, steps, dt)},
        "map_features": {
            "lane": {"type": "LANE_SURFACE_STREET", "polyline": lane, "polygon": [[-50, -2], [300, -2], [300, 2], [-50, 2]]},
            "edge": {"type": "ROAD_EDGE_BOUNDARY", "polyline": lane + [0.0, 2.0]},
        },
        "dynamic_map_states": {},
    }
    return pickle.dumps(data)


def write(path: Path, data: bytes) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path


def statuses(rows: list[dict]) -> list[str]:
    return [r["status"] for r in rows]


def rollout_files(out: Path) -> list[str]:
    return sorted(p.name for p in (out / "rollouts").iterdir())


# ----------------------------------------------------------------------------- a bad log is its own row


def test_a_corrupt_pickle_fails_its_own_row_and_every_good_one_runs(tmp_path):
    logs = tmp_path / "logs"
    write(logs / "a.pkl", log_pickle("scene-a"))
    bad = write(logs / "b.pkl", np.random.default_rng(1).bytes(4096))
    write(logs / "c.pkl", log_pickle("scene-c"))
    half = write(logs / "d.pkl", log_pickle("scene-d")[:2000])
    out = tmp_path / "run"
    rows, summary = run_simulations(PolicySpec("constant-velocity"), str(logs), out, SIM, progress=False)
    assert statuses(rows) == ["ok", "failed", "ok", "failed"]
    assert [r["scenario_id"] for r in rows] == ["scene-a", "", "scene-c", ""]
    assert [r["source"] for r in rows] == [str(logs / n) for n in ("a.pkl", "b.pkl", "c.pkl", "d.pkl")]
    assert str(bad) in rows[1]["error"] and str(half) in rows[3]["error"]
    assert rows[0]["score"] > 0.5 and rows[2]["score"] > 0.5
    assert (summary["ok"], summary["failed"]) == (2, 2)
    assert rollout_files(out) == [rollout_name(0, "scene-a"), rollout_name(2, "scene-c")]
    saved = json.loads((out / "results.json").read_text())
    assert statuses(saved) == statuses(rows)


def test_a_database_whose_index_lists_a_corrupt_file(tmp_path):
    logs = tmp_path / "logs"
    good = logs / "db_good"  # both index files: rows in the summary's order, files where the mapping says
    write(good / "part" / "x.pkl", log_pickle("scene-x"))
    write(good / "broken.pkl", log_pickle("scene-broken")[:-50])
    write(good / "y.pkl", log_pickle("scene-y"))
    write(good / "dataset_summary.pkl", pickle.dumps({"y.pkl": {}, "broken.pkl": {}, "x.pkl": {}}))
    write(good / "dataset_mapping.pkl", pickle.dumps({"y.pkl": "", "broken.pkl": "", "x.pkl": "part"}))
    lost = logs / "db_lost"  # an index that cannot be read: the database is one failed row
    write(lost / "dataset_summary.pkl", b"\x80\x04garbage")
    write(lost / "z.pkl", log_pickle("scene-z"))
    rows, summary = run_simulations(PolicySpec("idm"), str(logs), tmp_path / "run", SIM, progress=False)
    assert [(r["scenario_id"], r["status"]) for r in rows] == [
        ("scene-y", "ok"), ("", "failed"), ("scene-x", "ok"), ("", "failed"),
    ]  # fmt: skip
    assert str(good / "broken.pkl") in rows[1]["error"]
    assert str(lost / "dataset_summary.pkl") in rows[3]["error"] and rows[3]["source"] == str(lost)
    assert (summary["ok"], summary["failed"]) == (2, 2)


def test_a_truncated_av2_parquet_fails_its_own_row(tmp_path):
    scenario = shared_data("av2", "motion_forecasting", "0a1e6f0a-1817-4a98-b02e-db8c9327d151")
    logs = tmp_path / "logs"
    shutil.copytree(scenario, logs / "av2_good")
    shutil.copytree(scenario, logs / "av2_cut")
    parquet = next((logs / "av2_cut").glob("scenario_*.parquet"))
    parquet.write_bytes(parquet.read_bytes()[:3000])
    write(logs / "sn" / "a.pkl", log_pickle("scene-a"))
    rows, _ = run_simulations(PolicySpec("constant-velocity"), str(logs), tmp_path / "run", SIM, progress=False)
    assert statuses(rows) == ["failed", "ok", "ok"]  # av2_cut, av2_good, sn: sorted folders
    assert str(parquet) in rows[0]["error"] and "cannot read table" in rows[0]["error"]
    assert rows[1]["scenario_id"] == "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


# ----------------------------------------------------------------------------- the log's sample rate


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    config = ModelConfig(hidden=32, context=32, heads=2)
    path = tmp_path_factory.mktemp("ckpt") / "planner.pt"
    save_checkpoint(path, PlannerNet(config), {"model": config.to_dict(), "features": FeatureConfig().to_dict()})
    return path


def test_a_2hz_log_is_refused_by_every_policy(tmp_path, checkpoint):
    logs = tmp_path / "logs"
    write(logs / "a_2hz.pkl", log_pickle("two-hertz", steps=20, dt=0.5))
    write(logs / "b_10hz.pkl", log_pickle("ten-hertz"))
    specs = [PolicySpec(n) for n in BASELINE_NAMES] + [PolicySpec(str(checkpoint)), PolicySpec(str(checkpoint), refine=False)]
    for spec in specs:
        out = tmp_path / f"run-{len(list(tmp_path.iterdir()))}"
        rows, _ = run_simulations(spec, str(logs), out, SIM, progress=False)
        assert statuses(rows) == ["failed", "ok"], (spec, rows)
        error = rows[0]["error"]
        assert "logged at 2 Hz (steps of 0.5 s)" in error and "10 Hz (0.1 s)" in error, error
        assert str(logs / "a_2hz.pkl") in error
        assert rollout_files(out) == [rollout_name(1, "ten-hertz")]


def test_simulate_refuses_a_log_off_its_step():
    log = straight_scenario(steps=40, dt=0.5)
    for policy in (ExpertPolicy(log), ConstantVelocityPolicy(), IDMPolicy()):
        with pytest.raises(ScenarioError, match=r"logged at 2 Hz .* resample the log to 0.1 s steps"):
            simulate(log, policy, SIM)
    gap = straight_scenario(steps=60)
    times = gap.timestamps.copy()
    times[30:] += 0.2  # one dropped stretch: two steps of 0.1 s become one of 0.3 s
    with pytest.raises(ScenarioError, match=r"steps of 0.1 to 0.3 s"):
        simulate(gap.with_tracks(timestamps=times), ConstantVelocityPolicy(), SIM)
    jitter = straight_scenario(steps=60)  # logged clocks jitter by well under a millisecond
    times = jitter.timestamps + np.random.default_rng(0).uniform(-2e-4, 2e-4, 60)
    simulate(jitter.with_tracks(timestamps=times), ConstantVelocityPolicy(), SIM)


# ----------------------------------------------------------------------------- the out folder


@pytest.fixture()
def logs(tmp_path) -> Path:
    folder = tmp_path / "logs"
    for name in ("a", "b", "c"):
        write(folder / f"{name}.pkl", log_pickle(f"scene-{name}"))
    return folder


def test_a_rerun_replaces_its_own_earlier_run_and_keeps_no_stale_rollout(tmp_path, logs):
    out = tmp_path / "run"
    run_simulations(PolicySpec("idm"), str(logs), out, SIM, progress=False)
    assert rollout_files(out) == [rollout_name(i, f"scene-{n}") for i, n in enumerate("abc")]
    (logs / "a.pkl").unlink()  # the source changed: b is row 0 now, c row 1, and there is no row 2
    rows, _ = run_simulations(PolicySpec("idm"), str(logs), out, SIM, progress=False)
    assert [r["scenario_id"] for r in rows] == ["scene-b", "scene-c"]
    assert rollout_files(out) == [rollout_name(0, "scene-b"), rollout_name(1, "scene-c")]
    assert len(json.loads((out / "results.json").read_text())) == 2
    for i, name in enumerate("bc"):
        r = load_rollout(out / "rollouts" / rollout_name(i, f"scene-{name}"))
        assert (r.index, r.scenario_id) == (i, f"scene-{name}")
    report = build_report([out], tmp_path / "report", figures=False)
    assert report.runs[0].failed == 0 and report.runs[0].label == "idm · logs"


def test_another_runs_folder_is_refused_and_left_as_it_was(tmp_path, logs):
    out = tmp_path / "run"
    run_simulations(PolicySpec("idm"), str(logs), out, SIM, progress=False)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    with pytest.raises(RunFolderError, match=rf"{out}: holds a run of idm on {logs}, not of expert on .*policy"):
        run_simulations(PolicySpec("expert"), str(logs), out, SIM, progress=False)
    other = tmp_path / "other"
    write(other / "x.pkl", log_pickle("scene-x"))
    with pytest.raises(RunFolderError, match=r"differs in scenarios"):
        run_simulations(PolicySpec("idm"), str(other), out, SIM, progress=False)
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_a_planner_run_is_not_the_raw_planners(tmp_path, logs, checkpoint):
    out = tmp_path / "run"
    out.mkdir()
    (out / "run.json").write_text(json.dumps({"policy": str(checkpoint), "refine": True, "scenarios": str(logs)}))
    with pytest.raises(RunFolderError, match=r"with the refiner on .* not of .* without the refiner .*refine"):
        run_simulations(PolicySpec(str(checkpoint), refine=False), str(logs), out, SIM, progress=False)


def test_a_folder_of_other_things_is_refused(tmp_path, logs):
    notes = write(tmp_path / "notes" / "todo.txt", b"keep me")
    with pytest.raises(RunFolderError, match=rf"{notes.parent}: not empty and not a boxplan simulate run .*todo.txt"):
        run_simulations(PolicySpec("idm"), str(logs), notes.parent, SIM, progress=False)
    with pytest.raises(RunFolderError, match="is a file, not a folder"):
        run_simulations(PolicySpec("idm"), str(logs), notes, SIM, progress=False)
    out = tmp_path / "run"
    run_simulations(PolicySpec("idm"), str(logs), out, SIM, progress=False)
    write(out / "rollouts" / "mine.png", b"a figure")
    with pytest.raises(RunFolderError, match=r"also holds rollouts/mine.png"):
        run_simulations(PolicySpec("idm"), str(logs), out, SIM, progress=False)
    assert notes.read_bytes() == b"keep me" and (out / "rollouts" / "mine.png").exists()


def test_run_json_is_written_before_the_first_scenario(tmp_path, monkeypatch):
    import boxplan.eval.runner as runner

    out = tmp_path / "run"
    seen = []

    def load():
        seen.append(json.loads((out / "run.json").read_text()))
        return "log", straight_scenario(steps=60)

    monkeypatch.setattr(runner, "scenario_sources", lambda s: [ScenarioSource("straight.pkl", load)])
    run_simulations(PolicySpec("idm"), "fake", out, SIM, progress=False)
    assert seen[0]["policy"] == "idm" and seen[0]["scenarios"] == "fake" and seen[0]["config"]["duration_s"] == 1.0


def test_the_cli_names_a_refused_folder_in_one_line(tmp_path, logs, capsys):
    out = tmp_path / "run"
    assert cli.main(["simulate", "--planner", "idm", "--scenarios", str(logs), "--out", str(out), "--quiet", "--duration", "1"]) == 0
    capsys.readouterr()
    code = cli.main(["simulate", "--planner", "expert", "--scenarios", str(logs), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 1
    assert err.startswith(f"boxplan simulate: error: --out {out}: holds a run of idm") and err.count("\n") == 1
    assert "Traceback" not in err


# ----------------------------------------------------------------------------- what a run drives with


def test_the_run_folder_records_the_vehicle_limits_refiner_and_version_it_ran_with(tmp_path, checkpoint):
    import boxplan
    from boxplan.eval.run_config import RunConfig

    config = tmp_path / "run.toml"
    config.write_text("[vehicle]\nwheelbase = 2.9\n[limits]\nmax_speed = 20.0\n[refine]\nsqp_passes = 2\n[refine.weights]\njerk = 2.0\n")
    logs = tmp_path / "logs"
    write(logs / "a.pkl", log_pickle("scene-a"))
    rows, _ = run_simulations(PolicySpec(str(checkpoint)), str(logs), tmp_path / "run", SIM, progress=False, run_config=RunConfig.from_toml(config))
    assert statuses(rows) == ["ok"], rows
    run = json.loads((tmp_path / "run" / "run.json").read_text())
    assert run["boxplan_version"] == boxplan.__version__
    assert run["vehicle"]["wheelbase"] == 2.9 and run["vehicle"]["width"] == VehicleParams().width
    assert run["limits"]["max_speed"] == 20.0
    assert run["refine"]["sqp_passes"] == 2 and run["refine"]["backend"] == "interior"
    assert run["refine"]["weights"]["jerk"] == 2.0
    # The folder alone rebuilds the refiner it ran with.
    again = RunConfig(VehicleParams(**run["vehicle"]), Limits(**run["limits"]), {"sqp_passes": run["refine"]["sqp_passes"]})
    assert again.refiner(again.vehicle).sqp_passes == 2
    baseline, _ = run_simulations(PolicySpec("idm"), str(logs), tmp_path / "idm", SIM, progress=False)
    assert json.loads((tmp_path / "idm" / "run.json").read_text())["refine"] is None


def test_a_run_config_refuses_unknown_tables_keys_and_a_vehicle_for_highway_env(tmp_path):
    from boxplan.eval.run_config import RunConfig

    cases = {
        "[vehicel]\nwidth = 2.0\n": "unknown table(s) ['vehicel']",
        "[limits]\nmax_sped = 2.0\n": "unknown Limits field(s) ['max_sped']",
        "[refine]\npasses = 2\n": "unknown refiner setting(s) ['passes']",
        "[refine.weights]\njerkk = 1.0\n": "unknown field(s) ['jerkk']",
    }
    for text, message in cases.items():
        path = tmp_path / "bad.toml"
        path.write_text(text)
        with pytest.raises(ValueError, match=re.escape(message)):
            RunConfig.from_toml(path)
    with pytest.raises(ValueError, match="highway-env drives its own car"):
        run_simulations(PolicySpec("idm"), "highway-env:highway-v0:1", tmp_path / "hw", SIM, progress=False,
                        run_config=RunConfig(vehicle=VehicleParams(wheelbase=2.9)))
    assert not (tmp_path / "hw").exists()


def test_a_planner_run_folder_is_cleared_for_the_same_run_and_refused_for_another(tmp_path) -> None:
    # run.json keeps the refiner's settings under "refine" (None without the refiner): the same refined
    # run may be run again into its folder, the raw one may not.
    from boxplan.eval.runner import RUN_FILE, RunFolderError, prepare_out_folder

    out = tmp_path / "run"
    out.mkdir()
    record = {"policy": "runs/x/last.pt", "refine": {"sqp_passes": 3}, "scenarios": "logs"}
    (out / RUN_FILE).write_text(json.dumps(record))
    with pytest.raises(RunFolderError, match=r"holds a run of runs/x/last.pt with the refiner on logs, not of "
                                             r"runs/x/last.pt without the refiner on logs \(differs in refine\)"):
        prepare_out_folder(out, {"policy": "runs/x/last.pt", "refine": False, "scenarios": "logs"})
    prepare_out_folder(out, {"policy": "runs/x/last.pt", "refine": True, "scenarios": "logs"})
    assert not (out / RUN_FILE).exists()  # cleared for the run again
