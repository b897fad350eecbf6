"""The report from hand-made runs: sections, numbers and escaping read back from the HTML and CSV."""

from __future__ import annotations

import csv
import json
from html.parser import HTMLParser

import numpy as np
import pytest

from boxplan.eval.report import build_report, report_command, run_labels
from boxplan.eval.report.analysis import check_plans, expert_plans, plan_starts, start_states
from boxplan.eval.report.data import ReportError, load_rollout, load_run, rollout_name
from boxplan.kinematics import Limits, VehicleParams
from tests.eval.report.fake_runs import (
    FIRST_STEP,
    RUN_STEPS,
    FakeScenario,
    T,
    accelerating_plans,
    constant_speed_plans,
    expert_plan_count,
    logged_ego,
    turning_plans,
    write_run,
)

EGO = logged_ego()[FIRST_STEP : FIRST_STEP + RUN_STEPS]
PLANS = RUN_STEPS - 1


class Page(HTMLParser):
    """Tables by id (rows of (tr attributes, cell texts)), every start tag, ids, images and the text."""

    def __init__(self, text: str) -> None:
        super().__init__(convert_charrefs=True)
        self.tables: dict[str, list[tuple[dict, list[str]]]] = {}
        self.tags: list[str] = []
        self.ids: set[str] = set()
        self.images: list[str] = []
        self.text: list[str] = []
        self._table: list[str | None] = []
        self._row: tuple[dict, list[str]] | None = None
        self._cell: list[str] | None = None
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tags.append(tag)
        if "id" in a:
            self.ids.add(a["id"])
        if tag == "img":
            self.images.append(a.get("src", ""))
        if tag == "table":
            self._table.append(a.get("id"))
            if a.get("id"):
                self.tables[a["id"]] = []
        elif tag == "tr" and self._table:
            self._row = (a, [])
        elif tag in ("td", "th") and self._row is not None:
            self._cell = []

    def handle_endtag(self, tag):
        if tag in ("td", "th") and self._cell is not None and self._row is not None:
            self._row[1].append(" ".join("".join(self._cell).split()))
            self._cell = None
        elif tag == "tr" and self._row is not None:
            if self._table and self._table[-1]:
                self.tables[self._table[-1]].append(self._row)
            self._row = None
        elif tag == "table" and self._table:
            self._table.pop()

    def handle_data(self, data):
        self.text.append(data)
        if self._cell is not None:
            self._cell.append(data)

    def row(self, table: str, attr: str, value: str) -> list[str]:
        """The cell texts of the row of `table` whose tr has attr == value."""
        for a, cells in self.tables[table]:
            if a.get(attr) == value:
                return cells
        raise KeyError(f"no row {attr}={value!r} in table {table!r}")

    def header(self, table: str) -> list[str]:
        return self.tables[table][0][1]


def read(summary) -> tuple[Page, list[dict[str, str]], dict, list[dict[str, str]]]:
    page = Page(summary.html.read_text())
    with summary.csv.open(newline="") as f:
        rows = list(csv.DictReader(f))
    with summary.pass_rates_csv.open(newline="") as f:
        rates = list(csv.DictReader(f))
    return page, rows, json.loads(summary.json.read_text()), rates


@pytest.fixture(scope="module")
def refined_run(tmp_path_factory):
    """Raw plans accelerate at 3 m/s^2 (over the 2.4 bound); the refined ones keep 10 m/s."""
    root = tmp_path_factory.mktemp("accel")
    raw = accelerating_plans(EGO, 3.0)
    run = write_run(
        root / "run",
        [FakeScenario("straight-0", raw=raw, plans=constant_speed_plans(EGO), statuses=["solved"] * PLANS)],
    )
    summary = build_report([run], root / "report")
    return summary, *read(summary)


def test_raw_plans_over_the_acceleration_bound_fail_and_refined_ones_pass(refined_run):
    summary, page, rows, data, rates = refined_run
    header = page.header("pass-run1")
    assert header[1:4] == ["raw", "refined", "expert"]
    assert page.row("pass-run1", "data-check", "comfortable")[1:4] == ["0.0%", "100.0%", "100.0%"]
    assert page.row("pass-run1", "data-check", "feasible")[1:4] == ["0.0%", "100.0%", "100.0%"]
    assert page.row("pass-run1", "data-check", "comfortable")[4] == "▲ +100.0 pp"
    assert page.row("pass-run1", "data-check", "plans")[1:4] == [
        str(PLANS),
        str(PLANS),
        str(expert_plan_count()),
    ]
    # the bound that fails is the longitudinal acceleration one (comfort and feasibility); the rest pass
    assert page.row("checks-run1", "data-check", "comfort.lon_accel")[3:6] == ["0.0%", "100.0%", "100.0%"]
    assert page.row("checks-run1", "data-check", "feasibility.lon_accel")[3:6] == ["0.0%", "100.0%", "100.0%"]
    assert page.row("checks-run1", "data-check", "comfort.yaw_rate")[3:6] == ["100.0%"] * 3
    by = {(r["kind"], r["check"]): r for r in rates}
    assert float(by["raw", "comfort.lon_accel"]["rate"]) == 0.0
    assert float(by["refined", "comfort.lon_accel"]["rate"]) == 1.0
    assert int(by["expert", "comfortable"]["plans"]) == expert_plan_count() == 4
    (row,) = rows
    assert (
        float(row["raw_comfortable"]),
        float(row["refined_comfortable"]),
        float(row["expert_feasible"]),
    ) == (0.0, 1.0, 1.0)
    assert row["plan_status"] == f"solved={PLANS}"
    assert summary.runs[0].comfortable == {"raw": 0.0, "refined": 1.0, "expert": 1.0}
    assert data["runs"][0]["pass_rates"]["raw"]["feasibility.lon_accel"] == 0.0
    assert data["runs"][0]["plan_status"] == {"solved": PLANS}
    assert "NaN" not in summary.json.read_text() and "Infinity" not in summary.json.read_text()  # strict JSON


def test_displacement_of_constant_acceleration_against_constant_speed(refined_run):
    # raw - refined = 1.5 t^2 at t = 0.1 ... 2.0 s: mean 0.015 * 143.5 = 2.1525 m, largest 6 m
    _, page, rows, data, _ = refined_run
    d = data["runs"][0]["displacement"]
    assert d["mean_m"] == pytest.approx(2.1525, abs=1e-5)
    assert d["max_m"] == pytest.approx(6.0, abs=1e-5)
    assert float(rows[0]["displacement_max_m"]) == pytest.approx(6.0, abs=1e-5)
    assert page.row("cost-run1", "data-cost", "displacement_mean")[1] == "2.152 m"


def test_page_is_self_contained_with_every_section(refined_run):
    summary, page, *_ = refined_run
    assert {
        "headline-run1",
        "pass-run1",
        "cost-run1",
        "run-run1",
        "checks-run1",
        "scenarios-run1",
    } <= page.ids
    assert "comparison" not in page.ids  # one run: nothing to compare
    # figures embedded: distributions, displacement, one worst scenario; no other file referenced
    assert len(page.images) == 3 and all(src.startswith("data:image/png;base64,") for src in page.images)
    assert "link" not in page.tags and "script" not in page.tags
    assert sorted(p.name for p in summary.html.parent.iterdir()) == [
        "pass_rates.csv",
        "report.csv",
        "report.html",
        "report.json",
    ]


def test_refined_shifted_by_half_a_metre_costs_half_a_metre(tmp_path):
    shifted = constant_speed_plans(EGO, lateral=0.5)
    run = write_run(
        tmp_path / "run",
        [FakeScenario("shift", raw=shifted, plans=constant_speed_plans(EGO), statuses=["solved"] * PLANS)],
    )
    summary = build_report([run], tmp_path / "report", figures=False)
    page, rows, data, _ = read(summary)
    d = data["runs"][0]["displacement"]
    assert d["mean_m"] == pytest.approx(0.5, abs=1e-6) and d["max_m"] == pytest.approx(0.5, abs=1e-6)
    assert d["plans"] == PLANS
    assert float(rows[0]["displacement_mean_m"]) == pytest.approx(0.5, abs=1e-6)
    assert page.row("cost-run1", "data-cost", "displacement_mean")[1] == "0.500 m"
    assert summary.runs[0].displacement_mean_m == pytest.approx(0.5, abs=1e-6)


def test_scenario_ids_and_statuses_from_the_data_are_escaped(tmp_path):
    evil = "<script>alert(1)</script>"
    run = write_run(
        tmp_path / "run",
        [FakeScenario(evil, statuses=["<b>x</b>"] * PLANS), FakeScenario(f"{evil}-failed", status="failed")],
        policy="<img src=x onerror=alert(2)>",
    )
    summary = build_report([run], tmp_path / "report", figures=False)
    text = summary.html.read_text()
    page = Page(text)
    assert "script" not in page.tags
    assert not any(src == "x" for src in page.images)
    assert "&lt;script&gt;alert(1)&lt;/script&gt;" in text and evil not in text
    assert "&lt;b&gt;x&lt;/b&gt;" in text and "<b>x</b>" not in text
    assert "&lt;img src=x onerror=alert(2)&gt;" in text
    assert page.row("scenarios-run1", "data-index", "0")[1] == evil  # shown as text, exactly
    assert evil in "".join(page.text)


def test_failed_rows_missing_and_broken_rollouts_are_failed_rows_not_crashes(tmp_path):
    raw = accelerating_plans(EGO, 3.0)
    run = write_run(
        tmp_path / "run",
        [
            FakeScenario("good", raw=raw, plans=constant_speed_plans(EGO), statuses=["solved"] * PLANS),
            FakeScenario("crashed-sim", status="failed"),
            FakeScenario("no-rollout", rollout=False),
            FakeScenario("broken", corrupt=True),
        ],
    )
    summary = build_report([run], tmp_path / "report", figures=False)
    page, rows, data, _ = read(summary)
    assert [r["status"] for r in rows] == ["ok", "failed", "failed", "failed"]
    errors = [r["error"] for r in rows]
    assert (
        "the tracker diverged" in errors[1] and "rollout missing" in errors[2] and "unreadable" in errors[3]
    )
    statuses = [a.get("data-status") for a, _ in page.tables["scenarios-run1"][1:]]
    assert statuses == ["ok", "failed", "failed", "failed"]
    assert "rollout missing" in " ".join(page.row("scenarios-run1", "data-index", "2"))
    # the failed ones add no plans: the rates are the good scenario's
    assert page.row("pass-run1", "data-check", "comfortable")[1:3] == ["0.0%", "100.0%"]
    assert page.row("pass-run1", "data-check", "plans")[1] == str(PLANS)
    assert summary.runs[0].failed == 3
    assert data["runs"][0]["failed"] == 3


def test_every_scenario_failed_still_renders(tmp_path):
    run = write_run(
        tmp_path / "run", [FakeScenario("a", status="failed"), FakeScenario("b", status="failed")]
    )
    summary = build_report([run], tmp_path / "report")
    page, rows, data, _ = read(summary)
    assert [r["status"] for r in rows] == ["failed", "failed"]
    assert page.row("pass-run1", "data-check", "comfortable")[1] == "—"
    assert page.images == []
    assert data["runs"][0]["pass_rates"]["raw"]["comfortable"] is None


def test_worst_scenario_is_the_one_whose_refined_plans_violate(tmp_path):
    # refined plans of "turning" yaw at 1.2 rad/s (over 0.95): every plan fails; "calm" passes
    run = write_run(
        tmp_path / "run",
        [
            FakeScenario(
                "calm",
                raw=accelerating_plans(EGO, 3.0),
                plans=constant_speed_plans(EGO),
                statuses=["solved"] * PLANS,
            ),
            FakeScenario(
                "turning",
                raw=turning_plans(EGO, 1.5),
                plans=turning_plans(EGO, 1.2),
                statuses=["solved_relaxed"] * PLANS,
            ),
        ],
    )
    summary = build_report([run], tmp_path / "report", figures=False)
    page, rows, data, _ = read(summary)
    text = summary.html.read_text()
    first = text.index('class="worst" data-index="1"')
    assert first < text.index('class="worst" data-index="0"')
    by = {r["scenario_id"]: r for r in rows}
    assert float(by["turning"]["violation_share"]) == 1.0 and float(by["calm"]["violation_share"]) == 0.0
    assert float(by["turning"]["worst_peak_over_bound"]) > 1.0
    assert float(by["turning"]["refined_comfortable"]) == 0.0
    rates = data["runs"][0]["pass_rates"]["refined"]
    assert rates["comfort.yaw_rate"] == 0.5  # 11 of 22 refined plans
    assert data["runs"][0]["plan_status"] == {"solved": PLANS, "solved_relaxed": PLANS}


def test_two_runs_get_a_comparison_and_a_section_each(tmp_path):
    planner = write_run(
        tmp_path / "planner",
        [
            FakeScenario(
                "s",
                raw=accelerating_plans(EGO, 3.0),
                plans=constant_speed_plans(EGO),
                statuses=["solved"] * PLANS,
            )
        ],
        summary={"score": 0.75, "progress_m": 123.456},
    )
    baseline = write_run(
        tmp_path / "idm",
        [FakeScenario("s", statuses=["ok"] * PLANS)],
        policy="idm",
        refine=False,
        summary={"score": 0.25},
    )
    summary = build_report([planner, baseline], tmp_path / "report", figures=False)
    page, rows, data, _ = read(summary)
    assert {"comparison", "run-run1", "run-run2", "headline-run1", "headline-run2"} <= page.ids
    assert page.header("compare")[1:] == ["planner · fake-logs", "idm · fake-logs"]
    assert page.row("compare", "data-metric", "score")[1:] == ["0.750", "0.250"]
    assert page.row("compare", "data-metric", "progress_m")[1:] == ["123.5", "—"]
    assert page.row("compare", "data-metric", "comfortable")[1:] == ["100.0%", "100.0%"]
    # the baseline did not refine: its headline has raw and expert columns only, and no displacement
    assert page.header("pass-run2")[1:] == ["raw", "expert"]
    assert "displacement_mean" not in [a.get("data-cost") for a, _ in page.tables["cost-run2"]]
    assert [r["run"] for r in rows] == ["run1", "run2"]
    assert rows[1]["refined_comfortable"] == "" and rows[1]["raw_comfortable"] == "1.0"
    assert data["runs"][1]["kinds"] == ["raw", "expert"]


def test_report_command_prints_where_the_report_is(tmp_path, capsys):
    run = write_run(tmp_path / "run", [FakeScenario("s", expert=False)], policy="planner-raw", refine=False)
    assert report_command([run], tmp_path / "out") == 0
    out = capsys.readouterr().out
    assert f"report: {tmp_path / 'out' / 'report.html'}" in out
    assert "comfortable raw 100.0%" in out
    assert report_command([tmp_path / "nowhere"], tmp_path / "out2") == 2
    assert "not a folder" in capsys.readouterr().err


def test_results_csv_is_read_when_there_is_no_json(tmp_path):
    run = write_run(
        tmp_path / "run",
        [FakeScenario("0061", raw=accelerating_plans(EGO, 3.0), plans=constant_speed_plans(EGO))],
    )  # a numeric-looking id stays the text its rollout is named by
    rows = json.loads((run / "results.json").read_text())
    with (run / "results.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    (run / "results.json").unlink()
    summary = build_report([run], tmp_path / "report", figures=False)
    assert summary.runs[0].comfortable["refined"] == 1.0
    (run / "results.csv").unlink()
    with pytest.raises(ReportError, match="no results.json or results.csv"):
        build_report([run], tmp_path / "report", figures=False)


def test_start_states_from_a_constant_acceleration_track():
    # x = 5 t + t^2 (a = 2 m/s^2): speed 5 + 2 t and acceleration 2 at every step from its past alone
    t = 0.1 * np.arange(30)
    track = np.column_stack([5 * t + t**2, np.zeros(30), np.zeros(30), 5 + 2 * t, np.zeros(30)])
    valid = np.ones(30, bool)
    index = np.array([0, 1, 2, 10, 29])
    s = start_states(track, valid, index, 0.1)
    np.testing.assert_allclose(s[:, 0], track[index, 0])
    np.testing.assert_allclose(s[2:, 3], 5 + 2 * t[index[2:]], atol=1e-9)
    np.testing.assert_allclose(s[2:, 4], 2.0, atol=1e-9)
    np.testing.assert_allclose(s[:2, 3], track[index[:2], 3])  # too little history: the velocity, no accel
    np.testing.assert_allclose(s[:2, 4], 0.0)
    valid[8] = False  # a gap: only the poses after it count
    assert start_states(track, valid, np.array([9]), 0.1)[0, 4] == 0.0


def driven(speed: float, accel: float) -> np.ndarray:
    """[S, 3] a recorded vehicle state held over the run (speed, accel, no steering)."""
    return np.tile([speed, accel, 0.0], (RUN_STEPS, 1))


def test_plan_checks_start_from_the_recorded_driven_state(tmp_path):
    # The driven ego's poses say 10 m/s, no acceleration. Plans speeding up at 2 m/s^2 from there:
    # from the recorded state (10 m/s, 2 m/s^2) no jerk at all; from an acceleration of 0, whether
    # recorded or estimated from the poses, the first step's acceleration jumps 0 -> 2 m/s^2 in 0.1 s,
    # a jerk of (2 - 0) / (2 * 0.1) = 10 m/s^3, over the 4.13 bound.
    plans = accelerating_plans(EGO, 2.0)
    runs = {
        name: write_run(tmp_path / name, [FakeScenario(name, raw=plans, plans=plans, driven=state)], refine=False)
        for name, state in (("speeding-up", driven(10.0, 2.0)), ("steady", driven(10.0, 0.0)), ("old", None))
    }
    summary = build_report(list(runs.values()), tmp_path / "report", figures=False)
    rates = [r["pass_rates"]["raw"] for r in read(summary)[2]["runs"]]
    assert [r["feasibility.lon_jerk"] for r in rates] == [1.0, 0.0, 0.0]
    assert [r["feasible"] for r in rates] == [1.0, 0.0, 0.0]
    r = load_rollout(next((runs["speeding-up"] / "rollouts").glob("*.npz")))
    np.testing.assert_allclose(plan_starts(r), np.column_stack([EGO[:PLANS, :3], np.full(PLANS, 10.0), np.full(PLANS, 2.0)]))
    old = load_rollout(next((runs["old"] / "rollouts").glob("*.npz")))
    assert old.driven is None  # a rollout from before the state was recorded: estimated from the poses
    np.testing.assert_allclose(plan_starts(old)[:, 3:], np.tile([10.0, 0.0], (PLANS, 1)), atol=1e-9)


def test_a_driven_state_of_the_wrong_length_is_refused_by_name(tmp_path):
    run = write_run(tmp_path / "run", [FakeScenario("s", driven=np.zeros((RUN_STEPS - 1, 3)))])
    with pytest.raises(ReportError, match=r"field 'driven' must have shape \[S, 3\] with S = 12"):
        load_rollout(next((run / "rollouts").glob("*.npz")))


def test_expert_plan_is_the_logged_future_of_its_step(tmp_path):
    run = write_run(tmp_path / "run", [FakeScenario("s")])
    r = load_rollout(next((run / "rollouts").glob("*.npz")))
    rows, poses, start = expert_plans(r)
    np.testing.assert_array_equal(rows, np.arange(expert_plan_count()))
    log = logged_ego()
    for k in rows:
        np.testing.assert_allclose(poses[k], log[FIRST_STEP + k + 1 : FIRST_STEP + k + 1 + T, :3])
        np.testing.assert_allclose(start[k, :4], [log[FIRST_STEP + k, 0], 0.0, 0.0, 10.0], atol=1e-9)


def test_non_finite_plans_fail_every_check():
    plans = constant_speed_plans(EGO)[:3].copy()
    plans[1, 5, 0] = np.nan
    start = np.column_stack([EGO[:3, :3], np.full(3, 10.0), np.zeros(3)])
    c = check_plans(plans, start, np.arange(3), VehicleParams(), Limits())
    assert c.passed["comfortable"].tolist() == [True, False, True]
    assert c.passed["feasible"].tolist() == [True, False, True]
    assert np.isinf(c.severity["comfort.lon_accel"][1])
    assert c.finite_rows.tolist() == [0, 2]


def test_highway_runs_are_checked_against_highway_envs_vehicle(tmp_path):
    # arcs of curvature 0.3 1/m: beyond highway-env's steering (tan(pi/4) / 5 m = 0.2) but within
    # the default vehicle's (tan(pi/3) / 3.089 m = 0.56)
    arcs = turning_plans(EGO, 3.0)
    scenarios = [FakeScenario("arc", raw=arcs, plans=arcs, expert=False)]
    highway = write_run(tmp_path / "hw", scenarios, source="highway-env:roundabout-v0:1", refine=False)
    logs = write_run(tmp_path / "logs", scenarios, refine=False)
    summary = build_report([highway, logs], tmp_path / "report", figures=False)
    page, _, data, _ = read(summary)
    assert data["runs"][0]["pass_rates"]["raw"]["feasibility.curvature"] == 0.0
    assert data["runs"][1]["pass_rates"]["raw"]["feasibility.curvature"] == 1.0
    assert page.row("checks-run1", "data-check", "feasibility.curvature")[2] == "|x| ≤ 0.2 1/m"
    assert page.header("compare")[1:] == ["planner · roundabout-v0", "planner · fake-logs"]


def test_worst_scenarios_by_closed_loop_score(tmp_path):
    run = write_run(
        tmp_path / "run",
        [
            FakeScenario("good", row={"score": 0.9}),
            FakeScenario("bad", row={"score": 0.1}),
            FakeScenario("mid", row={"score": 0.5}),
        ],
    )
    summary = build_report([run], tmp_path / "report", rank_by="score", figures=False)
    text = summary.html.read_text()
    order = [text.index(f'class="worst" data-index="{i}"') for i in (1, 2, 0)]
    assert order == sorted(order)  # lowest CLS first
    with pytest.raises(ValueError, match="rank_by"):
        build_report([run], tmp_path / "report", rank_by="colour")


def test_plan_checks_agree_with_the_nuplan_metrics_one_plan_at_a_time():
    from boxplan.eval.metrics import ego_is_comfortable, kinematic_feasibility

    rng = np.random.default_rng(7)
    plans = np.concatenate([accelerating_plans(EGO, 2.0), turning_plans(EGO, 0.8), constant_speed_plans(EGO)])
    noise = rng.permutation(np.logspace(-5, -1.5, len(plans)))[:, None, None]  # negligible to failing
    start = np.tile([0.0, 0.0, 0.0, 10.0, 0.0], (len(plans), 1))
    start[:, :2] = plans[:, 0, :2] - [1.0, 0.0]
    start[:PLANS, 4] = 2.0  # the accelerating ones were accelerating already
    plans = plans + noise * rng.standard_normal(plans.shape)
    params, limits = VehicleParams(), Limits()
    c = check_plans(plans, start, np.arange(len(plans)), params, limits)
    comfort = np.array(
        [
            ego_is_comfortable(p, 0.1, start=s[None], params=params).comfortable[0]
            for p, s in zip(plans, start)
        ]
    )
    feasible = np.array(
        [kinematic_feasibility(p, 0.1, start=s[None], params=params).passed[0] for p, s in zip(plans, start)]
    )
    np.testing.assert_array_equal(c.passed["comfortable"], comfort)
    np.testing.assert_array_equal(c.passed["feasible"], feasible)
    assert 0 < comfort.sum() < len(plans) and 0 < feasible.sum() < len(plans)  # the comparison is not vacuous


def test_runs_are_named_by_policy_and_source(tmp_path):
    # the demo's layout: one folder per env, each with a run folder named after its policy
    roundabout = write_run(tmp_path / "roundabout-v0" / "planner", [FakeScenario("a")], source="highway-env:roundabout-v0:5:1000")
    merge = write_run(tmp_path / "merge-v0" / "planner", [FakeScenario("a")], source="highway-env:merge-v0:5:1000")
    expert = write_run(tmp_path / "expert", [FakeScenario("a")], policy="expert", source="../shared/data/scenarionet/nuscenes_0")
    summary = build_report([roundabout, merge, expert], tmp_path / "report", figures=False)
    page, rows, data, rates = read(summary)
    names = ["planner · roundabout-v0", "planner · merge-v0", "expert · nuscenes_0"]
    assert page.header("compare")[1:] == names
    assert [r.label for r in summary.runs] == names
    assert [r["label"] for r in rows] == names and [r["policy"] for r in rows] == ["planner", "planner", "expert"]
    assert [r["label"] for r in data["runs"]] == names
    assert {r["label"] for r in rates} == set(names)


def test_runs_sharing_a_name_are_told_apart_by_their_folders(tmp_path):
    a = write_run(tmp_path / "a" / "planner", [FakeScenario("s")])
    b = write_run(tmp_path / "b" / "planner", [FakeScenario("s")])
    c = write_run(tmp_path / "c", [FakeScenario("s")], policy="idm")
    labels = run_labels([load_run(a), load_run(b), load_run(c)])
    assert labels == ["planner · fake-logs (a/planner)", "planner · fake-logs (b/planner)", "idm · fake-logs"]


def test_a_rollout_of_another_row_is_never_reported_as_this_one(tmp_path):
    # row 1 ("b") finds a file under its own name that another run wrote for "c" at row 2
    run = write_run(tmp_path / "run", [FakeScenario("a"), FakeScenario("b"), FakeScenario("c")])
    rollouts = run / "rollouts"
    (rollouts / rollout_name(1, "b")).write_bytes((rollouts / rollout_name(2, "c")).read_bytes())
    # row 2 ("c") has only a stale file of its index for another scenario, as a reused folder had
    (rollouts / rollout_name(2, "c")).rename(rollouts / rollout_name(2, "stale"))
    summary = build_report([run], tmp_path / "report", figures=False)
    _, rows, data, _ = read(summary)
    assert [r["status"] for r in rows] == ["ok", "failed", "failed"]
    assert "rollout of another row" in rows[1]["error"] and "'c' (row 2)" in rows[1]["error"]
    assert "rollout missing" in rows[2]["error"] and rollout_name(2, "c") in rows[2]["error"]
    assert data["runs"][0]["plans"]["raw"] == PLANS  # only row 0's plans are counted


def test_rollouts_without_a_recorded_row_are_matched_by_name(tmp_path):
    run = write_run(tmp_path / "run", [FakeScenario("a")])
    path = run / "rollouts" / rollout_name(0, "a")
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k not in ("index", "scenario_id")}
    np.savez_compressed(path, **arrays)  # as rollouts were written before they recorded their row
    assert load_rollout(path).scenario_id is None
    summary = build_report([run], tmp_path / "report", figures=False)
    assert read(summary)[1][0]["status"] == "ok"


def test_plans_are_checked_against_the_limits_and_vehicle_a_run_recorded(tmp_path):
    from dataclasses import asdict, replace

    from boxplan.kinematics import Limits, VehicleParams

    # 3 m/s^2 plans: over the default 2.4 bound, within a run's recorded 3.5 m/s^2
    scenarios = [FakeScenario("accel", raw=accelerating_plans(EGO, 3.0), plans=constant_speed_plans(EGO), expert=False)]
    default = write_run(tmp_path / "default", scenarios)
    recorded = write_run(tmp_path / "recorded", scenarios)
    info = json.loads((recorded / "run.json").read_text())
    info["limits"] = asdict(replace(Limits(), max_lon_accel=3.5))
    info["vehicle"] = asdict(replace(VehicleParams(), wheelbase=2.5))
    (recorded / "run.json").write_text(json.dumps(info))
    summary = build_report([default, recorded], tmp_path / "report", figures=False)
    _, _, data, _ = read(summary)
    assert data["runs"][0]["pass_rates"]["raw"]["feasibility.lon_accel"] == 0.0
    assert data["runs"][1]["pass_rates"]["raw"]["feasibility.lon_accel"] == 1.0
    # limits given to the report (--config) override what the runs recorded
    strict = build_report([recorded], tmp_path / "strict", limits=Limits(), figures=False)
    assert read(strict)[2]["runs"][0]["pass_rates"]["raw"]["feasibility.lon_accel"] == 0.0
    bad = write_run(tmp_path / "bad", scenarios)
    (bad / "run.json").write_text(json.dumps({**info, "limits": {"max_lon_accel": "fast"}}))
    with pytest.raises(ValueError, match="run.json limits"):
        build_report([bad], tmp_path / "bad-report", figures=False)


def test_report_config_sets_the_limits_from_the_command_line(tmp_path, capsys):
    from boxplan.cli import main

    scenarios = [FakeScenario("accel", raw=accelerating_plans(EGO, 3.0), plans=constant_speed_plans(EGO), expert=False)]
    run = write_run(tmp_path / "run", scenarios)
    config = tmp_path / "limits.toml"
    config.write_text("[limits]\nmax_lon_accel = 3.5\n")
    assert main(["report", "--run", str(run), "--out", str(tmp_path / "report"), "--config", str(config)]) == 0
    data = json.loads((tmp_path / "report" / "report.json").read_text())
    assert data["runs"][0]["pass_rates"]["raw"]["feasibility.lon_accel"] == 1.0
    config.write_text("[limits]\nmax_lon_accel = 'fast'\n")
    assert main(["report", "--run", str(run), "--out", str(tmp_path / "again"), "--config", str(config)]) == 1
    assert "max_lon_accel" in capsys.readouterr().err and not (tmp_path / "again").exists()
