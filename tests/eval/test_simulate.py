import json
from dataclasses import replace

import numpy as np
import pytest

from boxplan.eval.policies import (
    ConstantVelocityPolicy,
    ExpertPolicy,
    IDMParams,
    IDMPolicy,
    PolicyOutput,
    _along,
    idm_accel,
)
from boxplan.eval.report.analysis import plan_starts
from boxplan.eval.report.data import load_rollout
from boxplan.eval.runner import PolicySpec, aggregate, run_one, run_simulations
from boxplan.eval.simulate import SimConfig, simulate
from boxplan.kinematics import VehicleParams, rear_axle_from_center
from boxplan.scene.readers import list_scenarios, read_scenarios
from tests.conftest import shared_data, straight_scenario


def test_expert_through_a_perfect_tracker_reproduces_the_log():
    log = straight_scenario(steps=200, yaw=0.7)
    r = simulate(log, ExpertPolicy(log), SimConfig(tracker="perfect"))
    np.testing.assert_allclose(r.ego[:, :3], log.ego[r.steps, :3], atol=1e-9)
    assert len(r.steps) == 151  # 15 s at 10 Hz from t = 2 s, plus the start


def test_expert_on_real_logs_perfect_tracker_reproduces_the_logged_ego():
    for log in read_scenarios(shared_data("scenarionet", "nuscenes_0")):
        r = simulate(log, ExpertPolicy(log, measured=False), SimConfig(tracker="perfect"))
        np.testing.assert_allclose(r.ego[:, :2], log.ego[r.steps, :2], atol=1e-6)
        # the jitter-filtered log it follows by default stays within centimetres of the logged one
        r = simulate(log, ExpertPolicy(log), SimConfig(tracker="perfect"))
        gap = np.hypot(*(r.ego[:, :2] - log.ego[r.steps, :2]).T)
        assert 0.0 < gap.max() < 0.1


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

        def plan(self, scene, step, ego_state=None):
            from boxplan.eval.policies import PolicyOutput

            plan = np.zeros((80, 3))
            return PolicyOutput(plan, plan, "ok")

    r = simulate(log, Stop(), SimConfig(tracker="perfect", reactive=True))
    gap = np.hypot(*(r.scene.agents[0, r.steps, :2] - r.ego[:, :2]).T)
    assert gap.min() > 4.5  # the IDM follower stopped behind
    r_log = simulate(log, Stop(), SimConfig(tracker="perfect", reactive=False))
    assert np.hypot(*(r_log.scene.agents[0, r_log.steps, :2] - r_log.ego[:, :2]).T).min() < 1.0  # log replay drives on


class RecordingArc:
    """Plans an arc (curvature 0.02 1/m) speeding up at 1 m/s^2 from 10 m/s, and records the states
    the simulator hands it."""

    name = "recording-arc"

    def __init__(self):
        self.states = []

    def plan(self, scene, step, ego_state=None):
        self.states.append(ego_state)
        t = 0.1 * np.arange(1, 81)
        s = 10.0 * t + 0.5 * t**2
        plan = np.column_stack([np.sin(0.02 * s) / 0.02, (1 - np.cos(0.02 * s)) / 0.02, 0.02 * s])
        return PolicyOutput(plan, plan, "ok")


def test_log_replay_hands_the_policy_the_bicycles_state():
    log = straight_scenario(steps=200, yaw=0.3)
    policy = RecordingArc()
    r = simulate(log, policy, SimConfig(duration_s=3.0))
    handed = np.array([s.as_array() for s in policy.states])  # [S-1, 3] speed, accel, steering
    assert len(handed) == len(r.steps) - 1
    np.testing.assert_allclose(r.driven[:-1], handed)
    # The bicycle's Euler step, read back from the recorded track: the speed the centre moves with,
    # the acceleration that changed it over the last step, the steering that turned the rear axle.
    params, dt = VehicleParams(), 0.1
    speed = np.hypot(r.ego[:, 3], r.ego[:, 4])
    np.testing.assert_allclose(handed[:, 0], speed[:-1], atol=1e-9)
    np.testing.assert_allclose(handed[1:, 1], np.diff(speed[:-1]) / dt, atol=1e-9)
    rear = rear_axle_from_center(r.ego[:, :3], params)
    yaw_step = np.diff(np.unwrap(rear[:, 2]))
    np.testing.assert_allclose(np.tan(handed[:, 2]) * handed[:, 0] / params.wheelbase * dt, yaw_step, atol=1e-9)
    # Before the take-over the log's own motion: 10 m/s, no acceleration, no steering on a straight.
    np.testing.assert_allclose(handed[0], [10.0, 0.0, 0.0], atol=1e-9)
    assert handed[1:, 1].max() > 0.5 and handed[1:, 2].max() > 0.02  # it did speed up and steer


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


@pytest.mark.parametrize("kind", ["log", "highway"])
def test_the_rollout_records_the_driven_state_the_plans_started_from(tmp_path, kind):
    item = straight_scenario(steps=200) if kind == "log" else ("highway-v0", 3)
    config = SimConfig(duration_s=1.0)
    row = run_one(0, PolicySpec("constant-velocity"), lambda: (kind, item), tmp_path, config, {})
    assert row["status"] == "ok", row.get("error")
    r = load_rollout(next((tmp_path / "rollouts").glob("*.npz")))
    assert r.driven.shape == (len(r.steps), 3) and np.isfinite(r.driven).all()
    speed = np.hypot(r.ego[:, 3], r.ego[:, 4])
    if kind == "log":  # the bicycle's speed is the recorded centre speed; straight ahead, no steering
        np.testing.assert_allclose(r.driven[:, 0], speed, atol=1e-6)
    else:  # highway-env's speed along the heading: its speed times cos(beta)
        along = np.cos(np.arctan(0.5 * np.tan(r.driven[:, 2])))
        np.testing.assert_allclose(r.driven[:, 0], speed * along, atol=1e-6)
    np.testing.assert_allclose(plan_starts(r)[:, 3:], r.driven[:-1, :2])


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
