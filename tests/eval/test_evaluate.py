"""`boxplan evaluate`: open-loop ADE / FDE / miss rate / OLS against hand-worked answers."""

import json
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from boxplan import cli
from boxplan.eval.evaluate import HORIZONS, candidate_steps, evaluate_scenarios, run_evaluation
from boxplan.eval.policies import ConstantVelocityPolicy
from boxplan.eval.runner import PolicySpec, RunFolderError, run_simulations
from boxplan.eval.simulate import SimConfig
from boxplan.scene.readers import read_scenarios
from tests.conftest import shared_data, straight_scenario
from tests.eval.test_runner import log_pickle, write

LAST_LINE = re.compile(r"^open loop: ADE@8s (\d+\.\d{3}) m, FDE@8s (\d+\.\d{3}) m over (\d+) samples$")


def accelerating(a: float, v0: float = 5.0, steps: int = 200, yaw: float = 0.3):
    """straight_scenario's ego at constant acceleration `a` from `v0` along `yaw`."""
    log = straight_scenario(steps=steps, yaw=yaw, agents=0)
    t = log.timestamps
    heading = np.array([np.cos(yaw), np.sin(yaw)])
    ego = log.ego.copy()
    ego[:, :2] = log.ego[0, :2] + np.outer(v0 * t + 0.5 * a * t**2, heading)
    ego[:, 3:5] = np.outer(v0 + a * t, heading)
    return replace(log, scenario_id=f"accel-{a}", ego=ego)


def run(spec: str, scenarios, tmp_path, refine: bool = True):
    rows, summary = evaluate_scenarios(PolicySpec(spec, refine=refine), scenarios, tmp_path, progress=False)
    return rows, summary


def test_sampled_times_are_every_second_with_the_history_and_what_future_there_is(tmp_path):
    log = straight_scenario(steps=200, agents=0)  # 19.9 s
    np.testing.assert_array_equal(candidate_steps(log), np.arange(20, 181, 10))
    rows, summary = run("constant-velocity", [log], tmp_path)
    # a horizon h is scored where t0 + h still lies in the log (t0 <= 19.9 s - h)
    assert (summary["samples"], summary["samples_1s"], summary["samples_3s"]) == (17, 17, 15)
    assert (summary["samples_5s"], summary["samples_8s"]) == (13, 10)
    assert rows[0]["samples"] == 17 and rows[0]["samples_8s"] == 10


def test_constant_velocity_on_a_constant_speed_line_is_exact(tmp_path):
    rows, summary = run("constant-velocity", [straight_scenario(steps=200, yaw=-2.0, agents=0)], tmp_path)
    for h in HORIZONS:
        for k in ("ade", "fde", "ahe", "fhe", "miss_rate"):
            assert summary[f"{k}_{h:g}s"] == pytest.approx(0.0, abs=1e-9)
    assert summary["ols"] == pytest.approx(1.0) and rows[0]["ols"] == pytest.approx(1.0)


@pytest.mark.parametrize("a, missed", [(0.2, ()), (1.0, (5.0, 8.0))])
def test_constant_velocity_under_constant_acceleration_known_answer(tmp_path, a, missed):
    # The velocity of the last 0.5 s is the velocity at t0 - 0.25 s, a * 0.25 short of the current one:
    # after tau seconds the plan is 0.5 a tau^2 + 0.25 a tau behind, whatever t0 is.
    def error(tau):
        return 0.5 * a * tau**2 + 0.25 * a * tau

    rows, summary = run("constant-velocity", [accelerating(a)], tmp_path)
    thresholds = {1.0: 2.0, 3.0: 6.0, 5.0: 8.0, 8.0: 16.0}
    ade = {}
    for h in HORIZONS:
        taus = np.arange(1, int(h) + 1, dtype=float)
        ade[h] = error(taus).mean()
        assert summary[f"ade_{h:g}s"] == pytest.approx(ade[h], rel=1e-9)
        assert summary[f"fde_{h:g}s"] == pytest.approx(error(h), rel=1e-9)
        assert summary[f"ahe_{h:g}s"] == pytest.approx(0.0, abs=1e-9)
        assert summary[f"miss_rate_{h:g}s"] == (1.0 if h in missed else 0.0)
        assert (error(h) > thresholds[h]) == (h in missed)
    # nuPlan's OLS: ADE and FDE averaged over 3, 5, 8 s, scored against 8 m; headings are exact (score 1)
    ade_v = np.mean([ade[h] for h in (3.0, 5.0, 8.0)])
    fde_v = np.mean([error(h) for h in (3.0, 5.0, 8.0)])
    ols = 0.0 if missed else (max(0, 1 - ade_v / 8) + max(0, 1 - fde_v / 8) + 4) / 6
    assert rows[0]["ols"] == pytest.approx(ols, rel=1e-9)


def test_windowed_velocity_comes_from_the_track_not_the_logged_velocity():
    log = straight_scenario(steps=100, speed=10.0, yaw=0.5, agents=0)
    log = replace(log, ego=np.column_stack([log.ego[:, :3], np.zeros((100, 2))]))  # logged velocity 0
    windowed = ConstantVelocityPolicy(window_s=0.5)
    np.testing.assert_allclose(windowed.velocity(log, 50), [10.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(windowed.plan(log, 50).trajectory[-1], [80.0, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(windowed.velocity(log, 3), [0.0, 0.0])  # no 0.5 s of track yet: the logged one
    np.testing.assert_allclose(ConstantVelocityPolicy().velocity(log, 50), [0.0, 0.0])
    with pytest.raises(ValueError, match="window_s"):
        ConstantVelocityPolicy(window_s=0.0)


def test_a_failing_scenario_is_a_row_not_the_end_of_the_run(tmp_path):
    good = straight_scenario(steps=200, agents=0)
    slow = replace(good, scenario_id="two-hz", timestamps=good.timestamps * 2)  # 0.2 s steps
    short = replace(straight_scenario(steps=25, agents=0), scenario_id="short")
    rows, summary = run("constant-velocity", [slow, good, short], tmp_path)
    assert [r["status"] for r in rows] == ["failed", "ok", "failed"]
    assert "logged at 5 Hz" in rows[0]["error"] and "no t0" in rows[2]["error"]
    assert (summary["ok"], summary["failed"], summary["samples"]) == (1, 2, 17)
    written = json.loads((tmp_path / "results.json").read_text())
    assert [r["scenario_id"] for r in written] == ["two-hz", "straight", "short"]
    assert "status" in (tmp_path / "results.csv").read_text().splitlines()[0]
    assert json.loads((tmp_path / "summary.json").read_text())["failed"] == 2


def test_a_log_off_the_samples_step_is_refused_by_every_policy(tmp_path, checkpoint):
    # Steps of 0.05 and 0.15 s average 0.1 s, but a sample counts steps: its "2 s" of history would not be 2 s.
    good = straight_scenario(steps=120, agents=0)
    uneven = replace(good, scenario_id="uneven", timestamps=np.cumsum(np.r_[0.0, np.tile([0.05, 0.15], 60)[:119]]))
    assert uneven.dt == pytest.approx(0.1, abs=1e-3)
    for k, name in enumerate(["expert", "constant-velocity", "idm", str(checkpoint)]):
        rows, _ = evaluate_scenarios(PolicySpec(name, refine=False), [uneven, good], tmp_path / str(k), progress=False)
        assert [r["status"] for r in rows] == ["failed", "ok"], name
        assert "uneven" in rows[0]["error"] and "0.05 to 0.15 s" in rows[0]["error"], name


# ----------------------------------------------------------------------------- logs read one per row


def test_a_corrupt_pickle_fails_its_own_row_and_the_good_ones_are_scored(tmp_path):
    logs = tmp_path / "logs"
    write(logs / "a.pkl", log_pickle("scene-a", steps=120))
    bad = write(logs / "b.pkl", np.random.default_rng(1).bytes(4096))
    write(logs / "c.pkl", log_pickle("scene-c", steps=120))
    half = write(logs / "d.pkl", log_pickle("scene-d", steps=120)[:2000])
    out = tmp_path / "eval"
    rows, summary = run_evaluation(PolicySpec("constant-velocity"), str(logs), out, progress=False)
    assert [r["status"] for r in rows] == ["ok", "failed", "ok", "failed"]
    assert [r["scenario_id"] for r in rows] == ["scene-a", "", "scene-c", ""]
    assert [r["source"] for r in rows] == [str(logs / n) for n in ("a.pkl", "b.pkl", "c.pkl", "d.pkl")]
    assert f"{bad}: not a readable pickle" in rows[1]["error"] and str(half) in rows[3]["error"]
    # 12 s logs: t0 = 2, 3, ..., 10 s, two of them with the full 8 s; the ego drives at constant speed
    assert [r.get("samples") for r in rows] == [9, None, 9, None] and summary["samples_8s"] == 4
    assert summary["ade_8s"] == pytest.approx(0.0, abs=1e-9) and (summary["ok"], summary["failed"]) == (2, 2)
    assert [r["status"] for r in json.loads((out / "results.json").read_text())] == ["ok", "failed", "ok", "failed"]
    sampled = [line.split(",")[0] for line in (out / "samples.csv").read_text().splitlines()[1:]]
    assert sampled == ["scene-a"] * 9 + ["scene-c"] * 9


# ----------------------------------------------------------------------------- the out folder


@pytest.fixture()
def logs(tmp_path) -> Path:
    folder = tmp_path / "logs"
    for name in ("a", "b"):
        write(folder / f"{name}.pkl", log_pickle(f"scene-{name}"))
    return folder


def files(folder) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_a_simulate_folder_given_to_evaluate_is_refused_in_one_line_and_left_as_it_was(tmp_path, logs, capsys):
    out = tmp_path / "run"
    run_simulations(PolicySpec("idm"), str(logs), out, SimConfig(duration_s=1.0), progress=False)
    before = files(out)
    code = cli.main(["evaluate", "--planner", "idm", "--scenarios", str(logs), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 1 and err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith(f"boxplan evaluate: error: --out {out}: holds a boxplan simulate run (idm on {logs}; run.json)")
    assert files(out) == before


def test_an_evaluation_folder_given_to_simulate_is_refused_and_left_as_it_was(tmp_path, logs):
    out = tmp_path / "eval"
    run_evaluation(PolicySpec("idm"), str(logs), out, progress=False)
    before = files(out)
    assert "evaluation.json" in {str(p) for p in before} and "run.json" not in {str(p) for p in before}
    with pytest.raises(RunFolderError, match=rf"{out}: not empty and not a boxplan simulate run .*evaluation.json"):
        run_simulations(PolicySpec("idm"), str(logs), out, SimConfig(duration_s=1.0), progress=False)
    assert files(out) == before


def test_a_rerun_replaces_its_own_evaluation_and_nothing_else_is_overwritten(tmp_path, logs):
    out = tmp_path / "eval"
    run_evaluation(PolicySpec("constant-velocity"), str(logs), out, progress=False)
    (logs / "a.pkl").unlink()
    rows, _ = run_evaluation(PolicySpec("constant-velocity"), str(logs), out, progress=False)
    assert [r["scenario_id"] for r in rows] == ["scene-b"] and len(json.loads((out / "results.json").read_text())) == 1
    assert {line.split(",")[0] for line in (out / "samples.csv").read_text().splitlines()[1:]} == {"scene-b"}
    before = files(out)
    with pytest.raises(RunFolderError, match=rf"{out}: holds an evaluation of constant-velocity on .* not of idm .*differs in policy"):
        run_evaluation(PolicySpec("idm"), str(logs), out, progress=False)
    write(out / "notes.txt", b"mine")
    with pytest.raises(RunFolderError, match=r"also holds notes.txt"):
        run_evaluation(PolicySpec("constant-velocity"), str(logs), out, progress=False)
    assert files(out) == {**before, Path("notes.txt"): b"mine"}
    other = write(tmp_path / "other" / "todo.txt", b"keep me")
    with pytest.raises(RunFolderError, match=r"not empty and not a boxplan evaluate run .*todo.txt"):
        run_evaluation(PolicySpec("idm"), str(logs), other.parent, progress=False)
    with pytest.raises(RunFolderError, match="is a file, not a folder"):
        run_evaluation(PolicySpec("idm"), str(logs), other, progress=False)
    assert other.read_bytes() == b"keep me"


def hand_constant_velocity(scenarios) -> tuple[float, float, int]:
    """ADE@8s, FDE@8s and the sample count of constant velocity, straight from the ego tracks: velocity =
    displacement over the last 0.5 s / 0.5 s, straight on; t0 every 1 s with 2 s of history and 8 s ahead."""
    displacement = []
    for s in scenarios:
        xy, valid = s.ego[:, :2], s.ego_valid
        for t0 in range(20, s.num_steps - 80, 10):
            if not valid[t0 - 20 : t0 + 81].all():
                continue
            v = (xy[t0] - xy[t0 - 5]) / 0.5
            tau = np.arange(1, 9, dtype=float)
            predicted = xy[t0] + tau[:, None] * v
            displacement.append(np.hypot(*(predicted - xy[t0 + 10 * np.arange(1, 9)]).T))
    d = np.array(displacement)
    return float(d.mean()), float(d[:, -1].mean()), len(d)


@pytest.mark.parametrize("source", ["scenarionet", "av2"])
def test_cli_constant_velocity_matches_the_hand_computation_on_real_logs(tmp_path, capsys, source):
    logs = shared_data(source)
    assert cli.main(["evaluate", "--planner", "constant-velocity", "--scenarios", str(logs), "--out", str(tmp_path), "--quiet"]) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    match = LAST_LINE.match(last)
    assert match, last
    ade, fde, n = hand_constant_velocity(read_scenarios(logs))
    assert n > 0 and int(match.group(3)) == n
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["ade_8s"] == pytest.approx(ade, rel=0.05) and summary["fde_8s"] == pytest.approx(fde, rel=0.05)
    assert float(match.group(1)) == pytest.approx(summary["ade_8s"], abs=5e-4)
    # the overall figure is the mean over samples: the rows' means weighted by their sample counts
    rows = [r for r in json.loads((tmp_path / "results.json").read_text()) if r["samples_8s"]]
    weighted = sum(r["ade_8s"] * r["samples_8s"] for r in rows) / sum(r["samples_8s"] for r in rows)
    assert summary["ade_8s"] == pytest.approx(weighted, rel=1e-12)
    assert summary["ols"] == pytest.approx(np.mean([r["ols"] for r in rows]), rel=1e-12)
    assert (tmp_path / "results.csv").exists() and (tmp_path / "samples.csv").exists()


def test_expert_replays_the_log_exactly(tmp_path):
    rows, summary = run("expert", read_scenarios(shared_data("scenarionet", "nuscenes_0")), tmp_path)
    assert summary["ok"] == 2 and summary["samples_8s"] > 0
    for h in HORIZONS:
        assert summary[f"ade_{h:g}s"] == pytest.approx(0.0, abs=1e-9)
    assert summary["ols"] == pytest.approx(1.0)


def test_bad_input_is_a_clear_error_not_a_traceback(tmp_path, capsys):
    args = ["evaluate", "--planner", str(tmp_path / "none.pt"), "--scenarios", str(tmp_path), "--out", str(tmp_path / "o")]
    assert cli.main(args) == 1
    err = capsys.readouterr().err
    assert "boxplan evaluate: error:" in err and "no such checkpoint" in err and "Traceback" not in err
    args = ["evaluate", "--planner", "idm", "--scenarios", str(tmp_path / "missing"), "--out", str(tmp_path / "o")]
    assert cli.main(args) == 1
    err = capsys.readouterr().err
    assert "boxplan evaluate: error:" in err and "missing" in err and "Traceback" not in err


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from boxplan.model import ModelConfig, PlannerNet, save_checkpoint
    from boxplan.scene.features import FeatureConfig

    torch.manual_seed(0)
    config = ModelConfig(hidden=32, context=32, heads=2)
    model = PlannerNet(config)
    with torch.no_grad():  # a non-trivial head so plans differ from zero
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    path = tmp_path_factory.mktemp("ckpt") / "planner.pt"
    save_checkpoint(path, model, {"model": config.to_dict(), "features": FeatureConfig().to_dict()})
    return path


def test_checkpoint_planner_scores_the_networks_plans(tmp_path, checkpoint, one_thread):
    from boxplan.planner import Planner
    from boxplan.scene.samples import build_sample

    log = straight_scenario(steps=150, agents=2)
    rows, summary = run(str(checkpoint), [log], tmp_path, refine=False)
    assert rows[0]["status"] == "ok" and rows[0]["policy"] == "planner-raw" and rows[0]["plan_status"].startswith("raw=")
    planner = Planner.from_checkpoint(checkpoint)
    d = []
    for t0 in candidate_steps(log):
        if t0 + 80 < log.num_steps:
            plan = planner.plan((log, float(log.timestamps[t0])), controls=False).raw
            expert = build_sample(log, int(t0)).expert_future
            idx = np.arange(9, 80, 10)
            d.append(np.hypot(*(plan[idx, :2] - expert[idx, :2]).T))
    assert summary["samples_8s"] == len(d) > 0
    assert summary["ade_8s"] == pytest.approx(np.mean(d), rel=1e-6)
    assert summary["ade_8s"] > 0.1  # an untrained network does not drive the log


def test_planner_on_highway_env_recordings_gets_highway_envs_vehicle(checkpoint):
    from boxplan.eval.evaluate import open_loop_policy
    from boxplan.eval.highway import HIGHWAY_VEHICLE
    from boxplan.kinematics import VehicleParams

    recorded = replace(straight_scenario(steps=150, agents=0), source="highway-env:highway-v0")
    assert open_loop_policy(PolicySpec(str(checkpoint), refine=False), recorded, {}).planner.params == HIGHWAY_VEHICLE
    logged = straight_scenario(steps=150, agents=0)
    assert open_loop_policy(PolicySpec(str(checkpoint), refine=False), logged, {}).planner.params == VehicleParams()
    assert open_loop_policy(PolicySpec("expert"), recorded, {}).log is recorded


@pytest.mark.slow
def test_checkpoint_planner_with_the_refiner(tmp_path, checkpoint, one_thread):
    rows, summary = run(str(checkpoint), [straight_scenario(steps=150, agents=2)], tmp_path, refine=True)
    assert rows[0]["status"] == "ok" and rows[0]["policy"] == "planner"
    assert "raw=" not in rows[0]["plan_status"] and summary["samples_8s"] > 0


@pytest.mark.slow
def test_highway_env_episodes_are_recorded_and_evaluated(tmp_path, capsys):
    out = tmp_path / "expert"
    assert cli.main(["evaluate", "--planner", "expert", "--scenarios", "highway-env:highway-v0:1", "--out", str(out), "--quiet"]) == 0
    match = LAST_LINE.match(capsys.readouterr().out.strip().splitlines()[-1])
    assert match and match.group(1) == "0.000" and int(match.group(3)) > 0
    rows = json.loads((out / "results.json").read_text())
    assert rows[0]["source"] == "highway-env:highway-v0" and rows[0]["status"] == "ok"
    out = tmp_path / "cv"
    assert cli.main(["evaluate", "--planner", "constant-velocity", "--scenarios", "highway-env:highway-v0:1", "--out", str(out), "--quiet"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["samples_8s"] == int(match.group(3)) and 0 < summary["ade_8s"] < 20
