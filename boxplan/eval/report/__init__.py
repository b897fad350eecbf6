"""`boxplan report`: the comfort and feasibility report of one or more `boxplan simulate` runs.

    summary = build_report([Path("runs/planner"), Path("runs/idm")], Path("report"))

writes, atomically, into the output folder:

    report.html       one self-contained page (inline CSS, figures embedded): the headline first
    report.csv        one row per scenario per run (status, plans, pass shares per plan kind, cost)
    report.json       per run: pass rates per plan kind and check, displacement, statuses, the rows
    pass_rates.csv    one row per run, plan kind and check (passed, plans, rate)

Raw, refined and expert plans are checked side by side (nuPlan comfort and kinematic feasibility,
vectorised over each scenario's plans); see `analysis` for how each plan is measured. Each run is
named by its policy and its source ('planner · roundabout-v0', 'expert · nuscenes_0'); runs that share
a name are told apart by their folders.
"""

from __future__ import annotations

import csv
import io
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from boxplan.kinematics import Limits, VehicleParams
from boxplan.scene.cache import write_bytes_atomic, write_json_atomic

from .aggregate import RunReport, ScenarioReport, analyse_run, finite_or_none, one_thread
from .analysis import CHECK_BY_KEY, CHECKS, KINDS, OVERALL, bounds
from .data import ReportError, RunInput, load_rollout, load_run

__all__ = ["ReportError", "ReportSummary", "RunHeadline", "build_report", "report_command"]

WORST_COUNT = 5


@dataclass(frozen=True)
class RunHeadline:
    """A run's first-screen numbers. comfortable / feasible: kind -> share of plans (None: no plans)."""

    label: str
    path: Path
    scenarios: int
    failed: int
    plans: int
    comfortable: dict[str, float | None]
    feasible: dict[str, float | None]
    displacement_mean_m: float | None


@dataclass(frozen=True)
class ReportSummary:
    """Where the report went and its headline numbers per run."""

    html: Path
    csv: Path
    json: Path
    pass_rates_csv: Path
    runs: tuple[RunHeadline, ...]
    seconds: float


def _headline(r: RunReport) -> RunHeadline:
    return RunHeadline(
        label=r.label,
        path=r.run.path,
        scenarios=len(r.scenarios),
        failed=len(r.failed),
        plans=r.plans(r.ranked_kind),
        comfortable={k: r.pass_rate(k, "comfortable") for k in r.kinds},
        feasible={k: r.pass_rate(k, "feasible") for k in r.kinds},
        displacement_mean_m=r.displacement()["mean_m"],
    )


def scenario_row(r: RunReport, s: ScenarioReport) -> dict[str, Any]:
    """One scenario as a flat CSV / JSON row."""
    row: dict[str, Any] = {
        "run": r.key,
        "run_dir": str(r.run.path),
        "label": r.label,
        "policy": r.run.policy,
        "index": s.index,
        "scenario_id": s.scenario_id,
        "status": s.status,
        "error": s.error,
        "plans": s.plans,
    }
    for kind in KINDS:
        k = s.kinds.get(kind) if kind in r.kinds else None  # no refined columns for an unrefined run
        row[f"{kind}_plans"] = k.plans if k else None
        row[f"{kind}_comfortable"] = k.comfortable if k else None
        row[f"{kind}_feasible"] = k.feasible if k else None
    row.update(
        displacement_mean_m=s.displacement_mean,
        displacement_max_m=s.displacement_max,
        violation_share=s.violation_share,
        worst_plan=s.worst_plan,
        worst_check=s.worst_check,
        worst_peak_over_bound=s.worst_severity,
        score=s.score,
        plan_status=";".join(f"{k}={v}" for k, v in sorted(s.statuses.items())),
        rollout=s.rollout,
    )
    return {k: finite_or_none(v) for k, v in row.items()}


def pass_rate_rows(r: RunReport) -> list[dict[str, Any]]:
    """One row per plan kind and check (the two conjunctions first)."""
    rows = []
    for kind in r.kinds:
        for key in list(OVERALL) + [c.key for c in CHECKS]:
            passed, total = r.counts[kind][key]
            check = CHECK_BY_KEY.get(key)
            lower, upper = bounds(check, r.params, r.limits) if check else (None, None)
            rows.append(
                {
                    "run": r.key, "label": r.label, "policy": r.run.policy, "kind": kind, "check": key,
                    "lower": lower, "upper": upper, "passed": passed, "plans": total, "rate": r.pass_rate(kind, key),
                }
            )  # fmt: skip
    return rows


def run_json(r: RunReport) -> dict[str, Any]:
    return {
        "key": r.key,
        "dir": str(r.run.path),
        "label": r.label,
        "policy": r.run.policy,
        "run": r.run.info,
        "source": r.run.source,
        "scenarios": len(r.scenarios),
        "failed": len(r.failed),
        "kinds": list(r.kinds),
        "plans": {k: r.plans(k) for k in r.kinds},
        "pass_rates": {
            k: {c: r.pass_rate(k, c) for c in list(OVERALL) + [x.key for x in CHECKS]} for k in r.kinds
        },
        "displacement": r.displacement(),
        "plan_status": dict(sorted(r.statuses.items())),
        "plan_ms_mean": r.mean_of_rows("plan_ms_mean"),
        "refine_ms_mean": r.mean_of_rows("refine_ms_mean"),
        "summary": {k: finite_or_none(v) for k, v in r.run.summary.items()},
        "scenario_rows": [scenario_row(r, s) for s in r.scenarios],
    }


def _csv_bytes(rows: list[dict[str, Any]]) -> bytes:
    keys: list[str] = []
    for row in rows:
        keys += [k for k in row if k not in keys]
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=keys)
    writer.writeheader()
    writer.writerows([{k: ("" if v is None else v) for k, v in row.items()} for row in rows])
    return text.getvalue().encode()


def _distinct_tail(path: Path, others: list[Path]) -> str:
    """The fewest trailing parts of `path` that no other of `others` ends with."""
    parts = path.resolve().parts
    for k in range(1, len(parts) + 1):
        tail = parts[-k:]
        if sum(p.resolve().parts[-k:] == tail for p in others) == 1:
            return "/".join(tail)
    return str(path)


def run_labels(runs: list[RunInput]) -> list[str]:
    """Each run's name (policy · source); a name two runs share gets the shortest folder tail that
    tells them apart: 'planner · logs (a/planner)' beside 'planner · logs (b/planner)'."""
    names = [r.name for r in runs]
    labels = []
    for run, name in zip(runs, names):
        twins = [r.path for r, n in zip(runs, names) if n == name]
        labels.append(name if len(twins) == 1 else f"{name} ({_distinct_tail(run.path, twins)})")
    return labels


def _figures(
    r: RunReport, rank_by: str, draw: bool = True
) -> tuple[dict[str, str], list[tuple[ScenarioReport, str | None]]]:
    """The run's figures: distributions, displacement and the worst scenarios' (at most WORST_COUNT);
    with draw False only the worst scenarios, without figures."""
    if not draw:
        return {}, [(s, None) for s in r.worst(WORST_COUNT, rank_by)]
    from . import plots  # matplotlib: only when a page is drawn
    from .analysis import signal_series

    figures: dict[str, str] = {}
    if r.plans("raw"):
        figures["hist"] = plots.histograms_figure(r.hist, r.edges, r.kinds, r.params, r.limits)
    if r.refined_present and len(r.displacement_mean):
        figures["displacement"] = plots.displacement_figure(r.displacement_mean, r.displacement_max)
    worst: list[tuple[ScenarioReport, str | None]] = []
    for s in r.worst(WORST_COUNT, rank_by):
        plan = s.worst_plan if s.worst_plan is not None else 0  # worst() keeps only ranked scenarios
        try:
            rollout = load_rollout(r.run.path / "rollouts" / s.rollout, scene=True)
            series = signal_series(rollout, plan, s.worst_check, r.params, r.limits)
            figure = plots.scenario_figure(rollout, plan, s.worst_check, series, r.kinds, r.params, r.limits)
            worst.append((s, figure))
        except (ReportError, ValueError):
            worst.append((s, None))
    return figures, worst


def build_report(
    run_dirs: list[Path] | list[str],
    out_dir: Path | str,
    *,
    limits: Limits | None = None,
    params: VehicleParams | None = None,
    rank_by: str = "violation",
    progress: bool = False,
    figures: bool = True,
) -> ReportSummary:
    """Check every plan of every run and write report.html, report.csv, report.json, pass_rates.csv.

    limits, params: what plans are checked against (`--config`); None: what each run recorded in its
    run.json (the defaults for runs that recorded none).
    rank_by: 'violation' (share of refined plans failing, then the worst peak over a bound) or
    'score' (lowest closed-loop score) picks the worst scenarios drawn.
    progress: a progress bar over each run's scenarios. figures: False leaves the plots out (a page of
    tables only, much faster).
    Raises ReportError for a folder that is not a simulate output (no results file).
    """
    from .html import page, run_section

    if rank_by not in ("violation", "score"):
        raise ValueError(f"rank_by must be 'violation' or 'score', got {rank_by!r}")
    if not run_dirs:
        raise ReportError("no run folders given (pass at least one `boxplan simulate --out` folder)")
    wall = time.perf_counter()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    inputs = [load_run(p) for p in run_dirs]
    reports = [analyse_run(run, f"run{i + 1}", limits, params, progress=progress) for i, run in enumerate(inputs)]
    for r, label in zip(reports, run_labels(inputs)):
        r.title = label
    sections = []
    with one_thread():
        for r in reports:
            drawn, worst = _figures(r, rank_by, figures)
            sections.append(run_section(r, drawn, worst, rank_by))
    paths = {name: out / name for name in ("report.html", "report.csv", "report.json", "pass_rates.csv")}
    write_bytes_atomic(paths["report.html"], page(reports, sections).encode("utf-8"))
    write_bytes_atomic(
        paths["report.csv"], _csv_bytes([scenario_row(r, s) for r in reports for s in r.scenarios])
    )
    write_bytes_atomic(
        paths["pass_rates.csv"], _csv_bytes([row for r in reports for row in pass_rate_rows(r)])
    )
    write_json_atomic(paths["report.json"], {"runs": [run_json(r) for r in reports], "rank_by": rank_by})
    return ReportSummary(
        html=paths["report.html"],
        csv=paths["report.csv"],
        json=paths["report.json"],
        pass_rates_csv=paths["pass_rates.csv"],
        runs=tuple(_headline(r) for r in reports),
        seconds=time.perf_counter() - wall,
    )


def _line(h: RunHeadline) -> str:
    def rates(d: dict[str, float | None]) -> str:
        return " / ".join(f"{k} {'—' if v is None else f'{100 * v:.1f}%'}" for k, v in d.items())

    text = f"  {h.label}: {h.scenarios} scenarios ({h.failed} failed), {h.plans} plans; comfortable {rates(h.comfortable)}; feasible {rates(h.feasible)}"
    if h.displacement_mean_m is not None:
        text += f"; refinement moves plans {h.displacement_mean_m:.3f} m on average"
    return text


def report_command(
    run: list[Path], out: Path, rank_by: str = "violation", limits: Limits | None = None,
    params: VehicleParams | None = None,
) -> int:
    """`boxplan report --run DIR [--run DIR ...] --out DIR [--config TOML]`: write the report and print
    where it is.

    rank_by: 'violation' or 'score' (see build_report); limits, params: from --config (None: each run's
    own). Returns 0, or 2 for a folder it cannot read.
    """
    try:
        summary = build_report(run, out, limits=limits, params=params, rank_by=rank_by, progress=True)
    except ReportError as err:
        print(f"boxplan report: {err}", file=sys.stderr)
        return 2
    print(f"report: {summary.html}")
    for h in summary.runs:
        print(_line(h))
    print(f"tables: {summary.csv}, {summary.pass_rates_csv}, {summary.json} ({summary.seconds:.1f} s)")
    return 0
