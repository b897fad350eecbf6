"""The report page: one self-contained HTML file (inline CSS, figures as data URIs).

Every piece of text that comes from the data (scenario ids, policy names, statuses, errors, paths,
summary keys) goes through `esc` (html.escape, quotes included). The first screen is the headline:
per run, the share of raw / refined / expert plans that pass comfort and feasibility, and what
refinement costs (displacement, refiner statuses, planning time).
"""

from __future__ import annotations

import html
import math
from collections.abc import Iterable
from datetime import datetime, timezone
from typing import Any

from .aggregate import RunReport, ScenarioReport
from .analysis import CHECK_BY_KEY, CHECKS, OVERALL, bounds, is_number

KIND_TITLES = {"raw": "raw", "refined": "refined", "expert": "expert"}
OVERALL_TITLES = {
    "comfortable": "Comfortable (all 6 nuPlan bounds)",
    "feasible": "Kinematically feasible (all 6 limits)",
}


def esc(x: object) -> str:
    return html.escape(str(x), quote=True)


def pct(x: float | None) -> str:
    """0.1234 -> '12.3%'; None -> '—'."""
    return "—" if x is None else f"{100.0 * x:.1f}%"


def num(x: Any, digits: int = 3, unit: str = "") -> str:
    if not is_number(x):
        return "—"
    value = float(x)
    text = f"{value:,.{digits}f}" if abs(value) < 1e6 else f"{value:.3g}"
    return f"{text} {unit}".strip()


def rate_cell(x: float | None) -> str:
    """A pass-rate cell, shaded from red (0 %) to green (100 %)."""
    if x is None:
        return '<td class="num na">—</td>'
    hue = int(round(120 * x))
    return f'<td class="num rate" data-value="{x:.6f}" style="background:hsl({hue},62%,90%)">{pct(x)}</td>'


def delta_cell(a: float | None, b: float | None) -> str:
    """b - a in percentage points, with an arrow."""
    if a is None or b is None:
        return '<td class="num na">—</td>'
    d = 100.0 * (b - a)
    cls, arrow = ("up", "▲") if d > 0.05 else (("down", "▼") if d < -0.05 else ("flat", "="))
    return f'<td class="num delta {cls}">{arrow} {d:+.1f} pp</td>'


def table(headers: Iterable[str], rows: Iterable[str], cls: str = "", id_: str = "") -> str:
    head = "".join(f"<th>{h}</th>" for h in headers)
    attrs = (f' class="{cls}"' if cls else "") + (f' id="{id_}"' if id_ else "")
    return f"<table{attrs}><thead><tr>{head}</tr></thead><tbody>{''.join(rows)}</tbody></table>"


def verdict(r: RunReport) -> str:
    """One sentence answering: does refinement fix comfort and feasibility, and what does it cost?"""
    raw_c, raw_f = r.pass_rate("raw", "comfortable"), r.pass_rate("raw", "feasible")
    if not r.plans("raw"):
        return "No plans to check: every scenario of this run failed or has no rollout."
    if r.refined_present:
        ref_c, ref_f = r.pass_rate("refined", "comfortable"), r.pass_rate("refined", "feasible")
        d = r.displacement()
        text = (
            f"Refinement takes comfortable plans from <b>{pct(raw_c)}</b> to <b>{pct(ref_c)}</b> and feasible plans "
            f"from <b>{pct(raw_f)}</b> to <b>{pct(ref_f)}</b>, moving plans by <b>{num(d['mean_m'], 2, 'm')}</b> "
            f"on average (largest {num(d['max_m'], 2, 'm')})."
        )
    else:
        text = (
            f"This run tracked its plans without refinement: <b>{pct(raw_c)}</b> comfortable, "
            f"<b>{pct(raw_f)}</b> feasible."
        )
    if r.expert_present:
        text += (
            f" The logged expert's plans: {pct(r.pass_rate('expert', 'comfortable'))} comfortable, "
            f"{pct(r.pass_rate('expert', 'feasible'))} feasible."
        )
    return text


def _status_chips(counts: dict[str, int]) -> str:
    total = sum(counts.values())
    if not total:
        return '<span class="muted">—</span>'
    chips = []
    for status, n in sorted(counts.items(), key=lambda kv: -kv[1]):
        cls = {"solved": "good", "solved_relaxed": "warn", "fallback_clamp": "bad"}.get(status, "neutral")
        chips.append(f'<span class="chip {cls}">{esc(status)} <b>{n:,}</b> ({pct(n / total)})</span>')
    return " ".join(chips)


def headline(r: RunReport) -> str:
    """The run's first-screen card: the headline table, the cost table and the verdict."""
    kinds = r.kinds
    headers = [""] + [f'<span class="kind {k}">{KIND_TITLES[k]}</span>' for k in kinds]
    if r.refined_present:
        headers.append("refined − raw")
    rows = []
    for key in OVERALL:
        cells = "".join(rate_cell(r.pass_rate(k, key)) for k in kinds)
        if r.refined_present:
            cells += delta_cell(r.pass_rate("raw", key), r.pass_rate("refined", key))
        rows.append(f'<tr data-check="{key}"><th scope="row">{OVERALL_TITLES[key]}</th>{cells}</tr>')
    counts = "".join(f'<td class="num">{r.plans(k):,}</td>' for k in kinds) + (
        "<td></td>" if r.refined_present else ""
    )
    rows.append(f'<tr class="muted" data-check="plans"><th scope="row">plans checked</th>{counts}</tr>')
    d = r.displacement()
    cost = []
    if r.refined_present:
        cost.append(("Mean displacement (raw → refined)", num(d["mean_m"], 3, "m"), "displacement_mean"))
        cost.append(
            (
                "Mean of each plan's largest displacement",
                num(d["mean_max_m"], 3, "m"),
                "displacement_mean_max",
            )
        )
        cost.append(
            (
                "Largest displacement: 95th percentile / overall",
                f"{num(d['p95_max_m'], 2, 'm')} / {num(d['max_m'], 2, 'm')}",
                "displacement_extremes",
            )
        )
    cost.append(("Plan statuses", _status_chips(dict(r.statuses)), "statuses"))
    for field, title in (
        ("plan_ms_mean", "Planning time per step (mean)"),
        ("refine_ms_mean", "Refine time per step (mean)"),
    ):
        value = r.mean_of_rows(field)
        if value is not None:
            cost.append((title, num(value, 1, "ms"), field))
    cost_rows = [
        f'<tr data-cost="{k}"><th scope="row">{t}</th><td class="{"chips" if k == "statuses" else "num"}">{v}</td></tr>'
        for t, v, k in cost
    ]
    failed = len(r.failed)
    badges = [
        f'<span class="badge">{len(r.scenarios):,} scenarios</span>',
        f'<span class="badge {"bad" if failed else "good"}">{failed:,} failed</span>',
        f'<span class="badge">source {esc(r.run.source or "—")}</span>',
    ]
    return f"""
<article class="card headline" id="headline-{r.key}">
  <header><h2><a href="#run-{r.key}">{esc(r.label)}</a></h2><div class="path">{esc(r.run.path)}</div>
  <div class="badges">{"".join(badges)}</div></header>
  <p class="verdict">{verdict(r)}</p>
  <div class="two">
    <div>{table(headers, rows, "rates", f"pass-{r.key}")}</div>
    <div>{table(["What it costs", ""], cost_rows, "cost", f"cost-{r.key}")}</div>
  </div>
</article>"""


def comparison(runs: list[RunReport]) -> str:
    """summary.json scores side by side, plus the tracked plans' pass rates."""
    keys: list[str] = []
    for r in runs:
        keys += [k for k, v in r.run.summary.items() if is_number(v) and k not in keys]
    headers = ["metric"] + [f'<a href="#run-{r.key}">{esc(r.label)}</a>' for r in runs]
    rows = []
    for label, check in (
        ("tracked plans comfortable", "comfortable"),
        ("tracked plans feasible", "feasible"),
    ):
        cells = "".join(rate_cell(r.pass_rate(r.ranked_kind, check)) for r in runs)
        rows.append(f'<tr data-metric="{check}"><th scope="row">{label}</th>{cells}</tr>')
    for k in keys:
        values = [r.run.summary.get(k) for r in runs]
        digits = 0 if k in ("scenarios", "ok", "failed") else (1 if k.endswith(("_m", "_ms_mean")) else 3)
        cells = "".join(f'<td class="num">{num(v, digits)}</td>' for v in values)
        rows.append(f'<tr data-metric="{esc(k)}"><th scope="row">{esc(k)}</th>{cells}</tr>')
    return f"""
<section class="card" id="comparison"><h2>Runs compared</h2>
<p class="muted">Scores from each run's summary.json (means over its ok scenarios); pass rates over every plan tracked.</p>
{table(headers, rows, "compare", "compare")}</section>"""


def checks_table(r: RunReport) -> str:
    """Every bound: its limits and the share of plans of each kind within it."""
    kinds = r.kinds
    headers = ["group", "signal", "bound"] + [
        f'<span class="kind {k}">{KIND_TITLES[k]}</span>' for k in kinds
    ]
    rows = []
    for c in CHECKS:
        lower, upper = bounds(c, r.params, r.limits)
        bound = (
            f"{lower:.3g} … {upper:.3g} {c.unit}"
            if abs(lower) != abs(upper)
            else f"|x| {'<' if c.group == 'comfort' else '≤'} {upper:.3g} {c.unit}"
        )
        cells = "".join(rate_cell(r.pass_rate(k, c.key)) for k in kinds)
        rows.append(
            f'<tr data-check="{c.key}"><td>{c.group}</td><td>{c.label}</td><td class="num">{esc(bound)}</td>{cells}</tr>'
        )
    return table(headers, rows, "rates checks", f"checks-{r.key}")


def _kind_cells(s: ScenarioReport, kinds: tuple[str, ...], field: str) -> str:
    return "".join(
        rate_cell(getattr(s.kinds[k], field)) if k in s.kinds else '<td class="num na">—</td>' for k in kinds
    )


def scenarios_table(r: RunReport) -> str:
    kinds = r.kinds
    has_score = any(s.score is not None for s in r.scenarios)
    headers = ["#", "scenario", "status", "plans"]
    headers += [f'comfortable<br><span class="kind {k}">{k}</span>' for k in kinds]
    headers += [f'feasible<br><span class="kind {k}">{k}</span>' for k in kinds]
    headers += (["displacement"] if r.refined_present else []) + ["worst check", "peak / bound"]
    headers += (["CLS"] if has_score else []) + ["plan statuses"]
    rows = []
    for s in r.scenarios:
        ok = s.status == "ok"
        status = (
            '<span class="chip good">ok</span>'
            if ok
            else f'<span class="chip bad">failed</span><div class="error">{esc(s.error)}</div>'
        )
        cells = [
            f'<td class="num">{s.index}</td>',
            f'<td class="sid">{esc(s.scenario_id)}</td>',
            f"<td>{status}</td>",
        ]
        cells.append(f'<td class="num">{s.plans:,}</td>' if ok else '<td class="num na">—</td>')
        cells.append(_kind_cells(s, kinds, "comfortable"))
        cells.append(_kind_cells(s, kinds, "feasible"))
        if r.refined_present:
            cells.append(f'<td class="num">{num(s.displacement_mean, 3, "m")}</td>')
        check = CHECK_BY_KEY.get(s.worst_check)
        cells.append(f"<td>{esc(f'{check.group}: {check.label.lower()}') if check else '—'}</td>")
        sev = s.worst_severity
        cells.append(
            f'<td class="num {"over" if sev is not None and sev > 1 else ""}">{num(sev, 2) if sev is not None and math.isfinite(sev) else ("non-finite" if sev is not None else "—")}</td>'
        )
        if has_score:
            cells.append(f'<td class="num">{num(s.score, 3)}</td>')
        statuses = dict(s.statuses) if ok else {}
        cells.append(f"<td>{_status_chips(statuses) if statuses else '—'}</td>")
        rows.append(
            f'<tr class="{"" if ok else "failed"}" data-index="{s.index}" data-status="{esc(s.status)}">{"".join(cells)}</tr>'
        )
    return f'<div class="scroll">{table(headers, rows, "scenarios", f"scenarios-{r.key}")}</div>'


def worst_block(r: RunReport, worst: list[tuple[ScenarioReport, str | None]], rank_by: str) -> str:
    """The worst scenarios, each with its figure (None when its rollout could not be drawn)."""
    if not worst:
        return '<p class="muted">No scenario with plans to rank.</p>'
    how = (
        "lowest closed-loop score"
        if rank_by == "score"
        else f"share of {r.ranked_kind} plans failing a check, then the worst peak over its bound"
    )
    items = []
    for rank, (s, figure) in enumerate(worst, 1):
        check = CHECK_BY_KEY.get(s.worst_check)
        facts = [
            ("plans failing", pct(s.violation_share)),
            ("worst plan", f"{s.worst_plan}"),
            ("worst check", f"{check.group}: {check.label.lower()}" if check else "—"),
            ("peak / bound", num(s.worst_severity, 2)),
        ]
        if s.score is not None:
            facts.append(("CLS", num(s.score, 3)))
        dl = "".join(f"<div><dt>{esc(k)}</dt><dd>{esc(v)}</dd></div>" for k, v in facts)
        img = f'<img alt="scenario {s.index}" src="{figure}">' if figure else '<p class="muted">no figure</p>'
        items.append(
            f'<div class="worst" data-index="{s.index}"><h4><span class="rank">{rank}</span> #{s.index} '
            f'<span class="sid">{esc(s.scenario_id)}</span></h4><dl class="facts">{dl}</dl>{img}</div>'
        )
    return (
        f'<p class="muted">Ranked by {how}. Left: the scene at that plan’s step (agents’ boxes, map); right: the signal along the plan against its bounds.</p>'
        + "".join(items)
    )


def run_section(
    r: RunReport, figures: dict[str, str], worst: list[tuple[ScenarioReport, str | None]], rank_by: str
) -> str:
    parts = [
        f'<section class="card run" id="run-{r.key}"><h2>{esc(r.label)} <span class="muted small">{esc(r.run.path)}</span></h2>'
    ]
    parts.append("<h3>Pass rates per check</h3>")
    parts.append(
        '<p class="muted">Share of plans whose every step is within the bound. Comfort: nuPlan’s filtered signals '
        "(strict bounds); feasibility: unfiltered signals against the vehicle’s limits.</p>"
    )
    parts.append(checks_table(r))
    if "hist" in figures:
        parts.append("<h3>Distributions</h3>")
        parts.append('<p class="muted">Every step of every plan; bounds dashed.</p>')
        parts.append(f'<img class="wide" alt="distributions" src="{figures["hist"]}">')
    if r.refined_present:
        d = r.displacement()
        parts.append("<h3>What refinement moves</h3>")
        parts.append(
            f"<p>Over {d['plans']:,} plans the refined poses lie <b>{num(d['mean_m'], 3, 'm')}</b> from the raw ones on "
            f"average; each plan’s largest shift averages {num(d['mean_max_m'], 3, 'm')} "
            f"(95th percentile {num(d['p95_max_m'], 2, 'm')}, largest {num(d['max_m'], 2, 'm')}).</p>"
        )
        if "displacement" in figures:
            parts.append(f'<img class="half" alt="displacement" src="{figures["displacement"]}">')
    parts.append(f"<h3>Worst scenarios</h3>{worst_block(r, worst, rank_by)}")
    parts.append(
        f"<h3>All scenarios ({len(r.scenarios):,}, {len(r.failed):,} failed)</h3>{scenarios_table(r)}"
    )
    parts.append("</section>")
    return "\n".join(parts)


CSS = """
:root{--fg:#1d2330;--muted:#6b7385;--line:#e3e6ec;--bg:#f6f7f9;--card:#fff;--raw:#e8702a;--refined:#1f6fb2;--expert:#2a9d5c}
*{box-sizing:border-box}
body{margin:0;background:var(--bg);color:var(--fg);font:14px/1.5 -apple-system,BlinkMacSystemFont,"Segoe UI",Roboto,Helvetica,Arial,sans-serif}
main{max-width:1240px;margin:0 auto;padding:20px 24px 60px}
header.page{display:flex;justify-content:space-between;align-items:baseline;flex-wrap:wrap;gap:8px;margin-bottom:12px}
h1{font-size:22px;margin:0}
h2{font-size:18px;margin:0 0 6px}
h3{font-size:15px;margin:22px 0 6px;border-bottom:1px solid var(--line);padding-bottom:4px}
h4{font-size:14px;margin:16px 0 4px}
a{color:var(--refined);text-decoration:none}
a:hover{text-decoration:underline}
nav a{margin-right:14px}
.card{background:var(--card);border:1px solid var(--line);border-radius:10px;padding:16px 20px;margin:14px 0;box-shadow:0 1px 2px rgba(0,0,0,.03)}
.muted{color:var(--muted)}
.small{font-size:12px;font-weight:normal}
.path{color:var(--muted);font-size:12px;word-break:break-all}
.badges{margin-top:6px}
.badge{display:inline-block;background:#eef1f6;border-radius:999px;padding:1px 10px;margin:0 6px 4px 0;font-size:12px}
.badge.bad{background:#fde2e1;color:#9b1c1c}.badge.good{background:#e3f4e8;color:#1e6b3a}
.verdict{font-size:15px;margin:10px 0 12px}
.two{display:grid;grid-template-columns:minmax(0,1.15fr) minmax(0,1fr);gap:20px}
@media (max-width:900px){.two{grid-template-columns:1fr}}
table{border-collapse:collapse;width:100%;font-variant-numeric:tabular-nums}
th,td{padding:5px 9px;border-bottom:1px solid var(--line);text-align:left;vertical-align:top}
thead th{font-size:12px;color:var(--muted);font-weight:600;background:#fafbfc;position:sticky;top:0}
tbody tr:hover{background:#fafbfd}
td.num{text-align:right;white-space:nowrap}
td.na{color:#b0b6c3}
td.rate{font-weight:600}
td.delta.up{color:#1e6b3a}td.delta.down{color:#9b1c1c}td.delta.flat{color:var(--muted)}
td.over{color:#9b1c1c;font-weight:600}
.kind{font-weight:700}.kind.raw{color:var(--raw)}.kind.refined{color:var(--refined)}.kind.expert{color:var(--expert)}
.chip{display:inline-block;border-radius:6px;padding:0 7px;margin:1px 4px 1px 0;font-size:12px;background:#eef1f6;white-space:nowrap}
.chip.good{background:#e3f4e8;color:#1e6b3a}.chip.warn{background:#fff2d6;color:#8a5a00}.chip.bad{background:#fde2e1;color:#9b1c1c}
tr.failed td{background:#fff7f7}
.error{color:#9b1c1c;font-size:12px;max-width:420px;white-space:pre-wrap;word-break:break-word}
.sid{font-family:ui-monospace,SFMono-Regular,Menlo,Consolas,monospace;font-size:12px;word-break:break-all}
.scroll{max-height:560px;overflow:auto;border:1px solid var(--line);border-radius:8px}
img{display:block;max-width:100%;height:auto;margin:8px 0}
img.wide{width:100%;max-width:1180px}img.half{width:100%;max-width:700px}
.worst{border-top:1px dashed var(--line);padding-top:6px}
.rank{display:inline-block;width:22px;height:22px;border-radius:50%;background:var(--fg);color:#fff;text-align:center;font-size:12px;line-height:22px;margin-right:6px}
dl.facts{display:flex;flex-wrap:wrap;gap:4px 22px;margin:4px 0}
dl.facts div{display:flex;gap:6px}dl.facts dt{color:var(--muted)}dl.facts dd{margin:0;font-weight:600}
footer{color:var(--muted);font-size:12px;margin-top:30px}
footer li{margin:3px 0}
"""

NOTES = """
<ul>
<li><b>raw</b>: the policy’s plan before refinement; <b>refined</b>: the plan the tracker followed (present when the
run refined its plans); <b>expert</b>: the logged ego’s next poses at that step (where the whole horizon is logged).</li>
<li>Each plan is checked from the state it was planned at (raw and refined: the driven ego; expert: the logged ego),
its speed and acceleration taken from the last poses up to that step. Plans are at 0.1 s steps.</li>
<li>Comfort is nuPlan’s <code>ego_is_comfortable</code> (Savitzky-Golay filtered signals, strict bounds); feasibility is
<code>kinematic_feasibility</code> (unfiltered speed, acceleration, jerk, lateral acceleration, curvature and steering
rate, inclusive limits). A non-finite plan fails every check.</li>
<li>Pass rates are shares of all plans checked, not means over scenarios. Failed scenarios and scenarios whose rollout is
missing or unreadable are listed as failed and add no plans.</li>
</ul>
"""


def page(runs: list[RunReport], sections: list[str], title: str = "boxplan: comfort and feasibility") -> str:
    """The whole page: headline cards first, then the comparison (several runs), then each run's section."""
    when = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    nav = "".join(f'<a href="#run-{r.key}">{esc(r.label)}</a>' for r in runs)
    if len(runs) > 1:
        nav = '<a href="#comparison">comparison</a>' + nav
    body = "".join(headline(r) for r in runs)
    if len(runs) > 1:
        body += comparison(runs)
    body += "".join(sections)
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>{esc(title)}</title><style>{CSS}</style></head>
<body><main>
<header class="page"><h1>{esc(title)}</h1><span class="muted">generated {when} · <nav>{nav}</nav></span></header>
<p class="muted">Does refinement make plans comfortable and drivable, and what does it cost?</p>
{body}
<footer><h3>How to read this</h3>{NOTES}</footer>
</main></body></html>
"""
