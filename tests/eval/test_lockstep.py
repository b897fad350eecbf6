"""Lockstep log replay: scenarios stepped together, planned in one batch, rows those of a serial run."""

from __future__ import annotations

import numpy as np
import pytest

from boxplan import cli
from boxplan.eval.runner import PolicySpec, run_simulations
from boxplan.eval.simulate import SimConfig
from tests.conftest import shared_data
from tests.eval.test_pool import assert_rows_match, assert_same_outputs, checkpoint, logs, without_timings  # noqa: F401 (fixtures)

SIM = SimConfig(duration_s=1.0)


def rows_of(rows: list[dict]) -> list[dict]:
    """Rows without timings or tracebacks (a failure's stack names the function that ran it)."""
    return [{k: v for k, v in r.items() if k != "traceback"} for r in without_timings(rows)]


def test_lockstep_rows_are_the_serial_runs_bit_for_bit(tmp_path, logs, checkpoint, one_thread):  # noqa: F811
    spec = PolicySpec(str(checkpoint))
    serial, _ = run_simulations(spec, str(logs), tmp_path / "serial", SIM, progress=False)
    together, _ = run_simulations(spec, str(logs), tmp_path / "lockstep", SIM, progress=False, lockstep=3)
    assert [r["status"] for r in together] == ["ok"] * 4 + ["failed"]
    assert rows_of(together) == rows_of(serial)
    assert_same_outputs(tmp_path / "serial", tmp_path / "lockstep")


def test_lockstep_groups_in_two_workers_give_the_serial_runs_rows_and_files(tmp_path, logs, checkpoint, one_thread):  # noqa: F811
    spec = PolicySpec(str(checkpoint))
    serial, _ = run_simulations(spec, str(logs), tmp_path / "serial", SIM, progress=False)
    grouped, _ = run_simulations(spec, str(logs), tmp_path / "grouped", SIM, progress=False, workers=2, lockstep=2)
    assert [r["status"] for r in grouped] == ["ok"] * 4 + ["failed"]
    assert_rows_match(rows_of(grouped), rows_of(serial))  # another process: numbers to 1e-4 (test_pool)
    assert_same_outputs(tmp_path / "serial", tmp_path / "grouped")


@pytest.mark.slow
def test_lockstep_on_shared_logs_with_a_log_that_ends_first(tmp_path, checkpoint, one_thread):  # noqa: F811
    folder = shared_data("scenarionet")
    spec = PolicySpec(str(checkpoint))
    config = SimConfig(duration_s=30.0)  # longer than some logs: runs leave the batch at their own end
    serial, _ = run_simulations(spec, str(folder), tmp_path / "serial", config, progress=False)
    together, _ = run_simulations(spec, str(folder), tmp_path / "lockstep", config, progress=False, lockstep=8)
    assert len({r["steps"] for r in serial if r["status"] == "ok"}) > 1
    assert rows_of(together) == rows_of(serial)
    assert_same_outputs(tmp_path / "serial", tmp_path / "lockstep")


def test_one_network_call_per_step_stays_within_a_hair_of_the_serial_run(tmp_path, logs, checkpoint, one_thread):  # noqa: F811
    spec = PolicySpec(str(checkpoint))
    serial, _ = run_simulations(spec, str(logs), tmp_path / "serial", SIM, progress=False)
    batched, _ = run_simulations(
        spec, str(logs), tmp_path / "batched", SIM, progress=False, lockstep=4, network_batch=0
    )
    for a, b in zip(serial, batched):
        assert (a["status"], a.get("steps")) == (b["status"], b.get("steps"))
        for key, value in a.items():
            if isinstance(value, float) and key not in ("wall_s", "plan_ms_mean"):
                assert b[key] == pytest.approx(value, abs=1e-3), key


def test_the_cli_runs_lockstep(tmp_path, logs, capsys):  # noqa: F811
    out = tmp_path / "run"
    args = ["simulate", "--planner", "idm", "--scenarios", str(logs), "--out", str(out), "--quiet", "--duration", "1"]
    assert cli.main([*args, "--lockstep", "3"]) == 0
    assert "4 ok, 1 failed" in capsys.readouterr().out
    with pytest.raises(ValueError, match="without --ray"):
        run_simulations(PolicySpec("idm"), str(logs), out, SIM, progress=False, ray=True, lockstep=3)


def test_the_planner_indexes_each_map_of_a_lockstep_group_once(checkpoint, monkeypatch):  # noqa: F811
    from boxplan.planner import Planner
    from boxplan.scene import samples
    from tests.conftest import straight_scenario

    built = []
    real = samples.MapIndex.build
    monkeypatch.setattr(samples.MapIndex, "build", lambda *a, **k: built.append(1) or real(*a, **k))
    planner = Planner.from_checkpoint(checkpoint)
    scenes = [straight_scenario(yaw=0.1), straight_scenario(yaw=0.5)]  # two maps
    for t in (2.0, 2.1, 2.2):
        planner.plan_batch([(s, t) for s in scenes], controls=False)
    assert len(built) == 2


def test_a_lockstep_batch_observes_what_each_run_observes_alone(checkpoint):  # noqa: F811
    # The runs' t0 frames are projected in one call: each run's agents must occlude only each other
    # (two runs of the same scene have their cars at the same places), and the detector's draws stay
    # each run's own.
    from boxplan.eval.policies import PlannerPolicy
    from boxplan.planner import Planner
    from tests.conftest import straight_scenario

    planner = Planner.from_checkpoint(checkpoint)
    scenes = [straight_scenario(agents=3), straight_scenario(agents=3), straight_scenario(yaw=0.5, agents=2),
              straight_scenario(agents=0)]  # fmt: skip
    alone = [PlannerPolicy(planner) for _ in scenes]
    together = [PlannerPolicy(planner) for _ in scenes]
    for step in range(25, 40):
        going = [i for i in range(len(scenes)) if step >= 25 + 5 * (i == 3)]  # the last joins late
        expected = [alone[i].observe(scenes[i], step) for i in going]
        got = PlannerPolicy.observe_many([together[i] for i in going], [scenes[i] for i in going], [step] * len(going))
        for (sample, rows), (want_sample, want_rows) in zip(got, expected):
            assert sample.t0_index == want_sample.t0_index == step
            for a, b in zip(rows, want_rows):
                assert a.dtype == b.dtype and np.array_equal(a, b)
    assert any(len(rows[0]) > 0 for _, rows in got)
