import json
from dataclasses import replace

import numpy as np
import pytest

from boxplan.eval.policies import (
    ConstantVelocityPolicy,
    ExpertPolicy,
    IDMParams,
    IDMPolicy,
    _along,
    idm_accel,
)
from boxplan.eval.runner import PolicySpec, aggregate, run_simulations
from boxplan.eval.simulate import SimConfig, simulate
from boxplan.scene.readers import list_scenarios, read_scenarios
from tests.conftest import shared_data, straight_scenario


def test_expert_through_a_perfect_tracker_reproduces_the_log():
    log = straight_scenario(steps=200, yaw=0.7)
    r = simulate(log, ExpertPolicy(log), SimConfig(tracker="perfect"))
    np.testing.assert_allclose(r.ego[:, :3], log.ego[r.steps, :3], atol=1e-9)
    assert len(r.steps) == 151  # 15 s at 10 Hz from t = 2 s, plus the start


def test_expert_on_real_logs_perfect_tracker_reproduces_the_logged_ego():
    for log in read_scenarios(shared_data("scenarionet", "nuscenes_0")):
        r = simulate(log, ExpertPolicy(log), SimConfig(tracker="perfect"))
        np.testing.assert_allclose(r.ego[:, :2], log.ego[r.steps, :2], atol=1e-6)


def test_constant_velocity_keeps_speed_and_heading():
    log = straight_scenario(steps=200, yaw=-2.0)
    r = simulate(log, ConstantVelocityPolicy(), SimConfig(tracker="lqr"))
    np.testing.assert_allclose(np.hypot(r.ego[:, 3], r.ego[:, 4]), 10.0, atol=1e-6)
    np.testing.assert_allclose(r.ego[:, 2], -2.0, atol=1e-6)


def test_idm_follows_the_lane_and_keeps_a_gap_to_the_leader():
    log = straight_scenario(steps=200, yaw=0.3)  # a leader 12 m ahead at 10 m/s
    r = simulate(log, IDMPolicy(), SimConfig(tracker="perfect"))
    lead = log.agents[0, r.steps, :2]
    gap = np.hypot(*(lead - r.ego[:, :2]).T)
    assert gap.min() > 4.5 + 1.0  # never closer than the two half-lengths plus the minimum gap
    lateral = np.abs(-np.sin(0.3) * (r.ego[:, 0] - 100.0) + np.cos(0.3) * (r.ego[:, 1] + 50.0))
    assert lateral.max() < 1e-6  # on the lane centre line


def test_idm_acceleration_known_answers():
    p = IDMParams()
    assert idm_accel(np.array(0.0), np.array(np.inf), np.array(0.0), p) == pytest.approx(1.0)
    assert idm_accel(np.array(10.0), np.array(np.inf), np.array(0.0), p) == pytest.approx(0.0)
    # behind a stopped car 10 m ahead at 10 m/s: strong braking
    assert idm_accel(np.array(10.0), np.array(10.0), np.array(0.0), p) < -5.0


def test_along_path_interpolates_arc_length():
    path = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    poses = _along(path, np.array([5.0, 15.0, 25.0]))
    np.testing.assert_allclose(poses[:, :2], [[5, 0], [10, 5], [10, 15]], atol=1e-12)
    np.testing.assert_allclose(poses[:, 2], [0, np.pi / 2, np.pi / 2], atol=1e-12)


def test_reactive_agents_do_not_drive_into_a_stopped_ego():
    log = straight_scenario(steps=200, yaw=0.0, agents=0)
    # one follower 15 m behind the ego at 10 m/s; the ego brakes to a stop (its plan stands still)
    follower = log.ego.copy()
    follower[:, 0] -= 15.0
    log = replace(log, agents=follower[None], agents_valid=np.ones((1, 200), bool), agents_size=np.array([[4.5, 1.9]]),
                  agents_type=np.array([1]), agent_ids=("f",))

    class Stop:
        name = "stop"

        def plan(self, scene, step):
            from boxplan.eval.policies import PolicyOutput

            plan = np.zeros((80, 3))
            return PolicyOutput(plan, plan, "ok")

    r = simulate(log, Stop(), SimConfig(tracker="perfect", reactive=True))
    gap = np.hypot(*(r.scene.agents[0, r.steps, :2] - r.ego[:, :2]).T)
    assert gap.min() > 4.5  # the IDM follower stopped behind
    r_log = simulate(log, Stop(), SimConfig(tracker="perfect", reactive=False))
    assert np.hypot(*(r_log.scene.agents[0, r_log.steps, :2] - r_log.ego[:, :2]).T).min() < 1.0  # log replay drives on


def test_runner_records_failures_and_keeps_going(tmp_path, monkeypatch):
    import boxplan.eval.runner as runner

    good = straight_scenario(steps=200)
    short = replace(straight_scenario(steps=15), scenario_id="too-short")
    monkeypatch.setattr(runner, "scenario_sources", lambda s: [lambda: ("log", short), lambda: ("log", good)])
    rows, summary = run_simulations(PolicySpec("constant-velocity"), "fake", tmp_path, progress=False)
    assert [r["status"] for r in rows] == ["failed", "ok"]
    assert "too short" in rows[0]["error"]
    assert summary["failed"] == 1 and summary["ok"] == 1
    saved = json.loads((tmp_path / "results.json").read_text())
    assert saved[1]["scenario_id"] == "straight" and (tmp_path / "results.csv").read_text().count("\n") == 3
    assert len(list((tmp_path / "rollouts").glob("*.npz"))) == 1


def test_aggregate_means_over_ok_rows():
    rows = [{"status": "ok", "score": 1.0}, {"status": "ok", "score": 0.5}, {"status": "failed"}]
    s = aggregate(rows)
    assert s["score"] == pytest.approx(0.75) and s["failed"] == 1


@pytest.mark.slow
def test_expert_closed_loop_score_on_shared_logs(tmp_path, capsys):
    data = shared_data("scenarionet")
    rows, summary = run_simulations(PolicySpec("expert"), str(data), tmp_path, SimConfig(tracker="perfect"), progress=False)
    assert summary["failed"] == 0 and summary["ok"] == len(list_scenarios(data)) == 11  # nuScenes 8, Waymo 3
    with capsys.disabled():
        print(f"\nexpert CLS-NR on the shared ScenarioNet logs (perfect tracker): {summary['score']:.3f}")
        for r in rows:
            print(f"  {r['scenario_id']:<14} {r['score']:.3f}")
    assert 0.5 < summary["score"] <= 1.0
