"""`boxplan evaluate`: open-loop evaluation of one policy on logged (or highway-env recorded) scenarios.

Open loop means the ego is replayed from the log: at each sampled time t0 the policy plans from the
logged past, and its plan is compared with the logged expert future; nothing it plans moves the ego.

Which t0 are sampled (nuPlan samples at 1 Hz): every `SAMPLE_PERIOD` (1 s) from the first step with a
full 2 s history (`SampleConfig.history_steps`), wherever the ego is valid over that history and over
at least the first horizon (1 s) of its future. A sample is scored at every horizon of `HORIZONS` that
its valid logged future reaches, so near a log's end the short horizons have more samples than the
long ones; the `samples_<h>` fields count them. nuPlan's OLS needs all of 3, 5 and 8 s, so it is
computed per scenario over the samples with the full 8 s future (None for a scenario without one).

Errors per sample and horizon h come from `boxplan.eval.metrics.open_loop` (nuPlan's definitions, 1 Hz
poses, centre of the box): ADE, FDE, AHE, FHE, and a miss when the largest displacement up to h
exceeds `MISS_THRESHOLDS[h]` (nuPlan's 6 / 8 / 16 m at 3 / 5 / 8 s; nuPlan defines no 1 s miss, and
2 m is this project's choice there). A scenario's figure is the mean over its samples; the overall
figure is the mean over all samples of all scenarios (the OLS: the mean over scenarios, as nuPlan).

The constant-velocity baseline here is `ConstantVelocityPolicy(window_s=CV_WINDOW_S)`: the velocity of
the last 0.5 s of the logged ego track, straight on along that displacement, heading held.

Logs are listed first and read one at a time inside their own row (`runner.scenario_sources`), so a
corrupt file, or a log whose steps are not the samples' 0.1 s (`simulate.check_sample_rate`: the
samples count steps), fails its row and the others are still scored. A highway-env source is recorded
first, as a whole, with highway-env's expert driving.

Output folder::

    evaluation.json             what ran: policy, refine flag, scenarios source (written first)
    results.csv, results.json   one row per scenario (status ok | failed and its error, figures, counts)
    summary.json                the overall figures, printed at the end
    samples.csv                 one row per sample (scenario, t0, future reached, errors per horizon)

The out folder must be missing, empty, or an earlier evaluation of the same policy, refine flag and
scenarios source (its evaluation.json says so), whose files are replaced. Anything else is refused
(`RunFolderError`), a `boxplan simulate` folder (run.json) by name: the two never share a folder.
"""

from __future__ import annotations

import csv
import io
import json
import math
import time
import traceback
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from boxplan.eval.metrics.open_loop import SAMPLE_PERIOD, open_loop_metrics
from boxplan.eval.policies import ConstantVelocityPolicy, ExpertPolicy, Policy
from boxplan.eval.runner import (
    BASELINES,
    PolicySpec,
    RunFolderError,
    ScenarioSource,
    _comparable,
    _describe,
    _earlier_run,
    _error_text,
    _listing,
    _written_name,
    make_policy,
    run_identity,
    scenario_sources,
    write_rows,
)
from boxplan.eval.simulate import check_sample_rate
from boxplan.scene.cache import write_bytes_atomic, write_json_atomic
from boxplan.scene.samples import MapIndex, SampleConfig, build_sample
from boxplan.scene.scenario import Scenario
from boxplan.scene.sources import HIGHWAY_PREFIX, load_scenarios, parse_highway

HORIZONS = (1.0, 3.0, 5.0, 8.0)
MISS_THRESHOLDS = (2.0, 6.0, 8.0, 16.0)
"""Largest displacement (m) up to each horizon of HORIZONS above which a sample is a miss."""
CV_WINDOW_S = 0.5
"""The constant-velocity baseline's velocity is the ego's displacement over this many seconds."""
SAMPLE = SampleConfig()
"""History (2 s), future (8 s) and step (0.1 s) of the scored samples and their expert futures (a
checkpoint planner builds its own inputs from its checkpoint's feature config)."""
EVALUATION_FILE = "evaluation.json"
WRITTEN_FILES = (EVALUATION_FILE, "results.csv", "results.json", "summary.json", "samples.csv")
"""Everything an evaluation writes into its out folder (each through a temporary)."""


@dataclass
class ScenarioErrors:
    """Open-loop errors of the S samples of one scenario, H = len(HORIZONS).

    t0: [S] seconds from the scenario's first step; reach: [S] seconds of valid logged future each
    sample has (capped at the plan length); ade, fde, ahe, fhe: [S, H] (m, rad), NaN at horizons the
    sample does not reach; miss: [S, H] 1.0 / 0.0, NaN likewise; ols: nuPlan's OLS over the samples that
    reach the last horizon (None without one); statuses: [S] plan statuses; seconds: [S] planning time.
    """

    t0: np.ndarray
    reach: np.ndarray
    ade: np.ndarray
    fde: np.ndarray
    ahe: np.ndarray
    fhe: np.ndarray
    miss: np.ndarray
    ols: float | None
    statuses: list[str]
    seconds: np.ndarray


def _steps(seconds: float, dt: float) -> int:
    return int(round(seconds / dt))


def _name(h: float) -> str:
    return f"{h:g}s"


def candidate_steps(scenario: Scenario, config: SampleConfig = SAMPLE) -> np.ndarray:
    """t0 step indices on the 1 Hz grid that have a valid ego over the whole history, t0 and the first
    horizon of future: [S] int64."""
    period = _steps(SAMPLE_PERIOD, config.dt)
    first_future = _steps(HORIZONS[0], config.dt)
    grid = np.arange(config.history_steps, scenario.num_steps - first_future, period)
    valid = scenario.ego_valid
    keep = [t for t in grid if valid[t - config.history_steps : t + first_future + 1].all()]
    return np.asarray(keep, dtype=np.int64)


def _leading_valid(valid: np.ndarray) -> int:
    """How many steps of `valid` [T] are valid before the first invalid one."""
    bad = np.flatnonzero(~valid)
    return int(bad[0]) if len(bad) else len(valid)


def plan_samples(policy: Policy, scenario: Scenario, steps: np.ndarray, config: SampleConfig = SAMPLE):
    """The policy's plans and the logged expert futures at `steps` [S], in the ego frame at each t0.

    Returns plans [S, T, 3], expert [S, T, 3], reach [S] steps of valid expert future (at most T),
    statuses [S], seconds [S]; T = the shorter of the plan and the sample future.
    """
    map_index = MapIndex.build(scenario, config.map_types)
    plans, experts, reach, statuses, seconds = [], [], [], [], []
    for step in steps:
        sample = build_sample(scenario, int(step), config, map_index)
        start = time.perf_counter()
        out = policy.plan(scenario, int(step))
        seconds.append(time.perf_counter() - start)
        plan = np.asarray(out.trajectory, dtype=np.float64)
        if plan.ndim != 2 or plan.shape[1] != 3 or not np.all(np.isfinite(plan)):
            raise ValueError(f"policy {policy.name!r} at step {step}: plan must be finite [T, 3], got {plan.shape}")
        plans.append(plan)
        experts.append(sample.expert_future)
        reach.append(_leading_valid(sample.expert_future_valid))
        statuses.append(out.status)
    length = min(min(len(p) for p in plans), config.future_steps)
    plans_arr = np.stack([p[:length] for p in plans])
    expert_arr = np.stack([e[:length] for e in experts])
    return plans_arr, expert_arr, np.minimum(reach, length), statuses, np.asarray(seconds)


def horizon_errors(plans: np.ndarray, expert: np.ndarray, reach: np.ndarray, dt: float) -> dict[str, np.ndarray]:
    """Per sample and horizon of HORIZONS: ade, fde, ahe, fhe, miss, each [S, H], NaN where `reach` [S]
    (steps of valid expert future) falls short of the horizon. plans, expert: [S, T, 3]."""
    out = {k: np.full((len(plans), len(HORIZONS)), np.nan) for k in ("ade", "fde", "ahe", "fhe", "miss")}
    for j, (h, threshold) in enumerate(zip(HORIZONS, MISS_THRESHOLDS)):
        n = _steps(h, dt)
        sel = reach >= n
        if not sel.any():
            continue
        r = open_loop_metrics(plans[sel, :n], expert[sel, :n], dt, horizons=(h,), miss_thresholds=(threshold,))
        for k in ("ade", "fde", "ahe", "fhe"):
            out[k][sel, j] = getattr(r, k)[:, 0]
        out["miss"][sel, j] = (r.max_displacement[:, 0] > threshold).astype(np.float64)
    return out


def scenario_ols(plans: np.ndarray, expert: np.ndarray, reach: np.ndarray, dt: float) -> float | None:
    """nuPlan's OLS (horizons 3, 5, 8 s) over the samples whose expert future reaches 8 s."""
    n = _steps(HORIZONS[-1], dt)
    full = reach >= n
    if not full.any():
        return None
    return float(open_loop_metrics(plans[full, :n], expert[full, :n], dt).score)


def evaluate_scenario(policy: Policy, scenario: Scenario, config: SampleConfig = SAMPLE) -> ScenarioErrors:
    """Open-loop errors of `policy` on every sampled t0 of `scenario` (raises on a scenario it cannot score:
    one whose steps are not `config.dt`, since samples count steps, or one with no t0 to sample)."""
    check_sample_rate(scenario, config.dt)
    steps = candidate_steps(scenario, config)
    if not len(steps):
        raise ValueError(
            f"scenario {scenario.scenario_id!r}: no t0 with a valid {config.history_steps * config.dt:g} s "
            f"history and {HORIZONS[0]:g} s future ({scenario.num_steps} steps)"
        )
    plans, expert, reach, statuses, seconds = plan_samples(policy, scenario, steps, config)
    errors = horizon_errors(plans, expert, reach, config.dt)
    return ScenarioErrors(
        t0=scenario.timestamps[steps] - scenario.timestamps[0],
        reach=reach * config.dt,
        ols=scenario_ols(plans, expert, reach, config.dt),
        statuses=statuses,
        seconds=seconds,
        **errors,
    )


def open_loop_policy(spec: PolicySpec, scenario: Scenario, planner_cache: dict) -> Policy:
    """The policy `spec` names for open loop on `scenario` (the planner gets highway-env's vehicle there)."""
    if spec.name == "constant-velocity":
        return ConstantVelocityPolicy(window_s=CV_WINDOW_S)
    if spec.name == "expert":  # the target itself, as logged
        return ExpertPolicy(scenario, measured=False)
    # make_policy gives the planner highway-env's vehicle when told there is no log; the expert replays
    # the recording itself.
    highway = scenario.source.startswith(HIGHWAY_PREFIX)
    return make_policy(spec, None if highway and spec.is_planner else scenario, planner_cache)


def _mean(values: np.ndarray) -> float | None:
    values = values[np.isfinite(values)]
    return float(values.mean()) if len(values) else None


def figures(errors: list[ScenarioErrors]) -> dict[str, Any]:
    """Means over all samples of `errors` per horizon (ade_8s, miss_rate_8s, samples_8s, ...)."""
    out: dict[str, Any] = {"samples": int(sum(len(e.t0) for e in errors))}
    stacked = {k: np.concatenate([getattr(e, k) for e in errors]) for k in ("ade", "fde", "ahe", "fhe", "miss")}
    for j, h in enumerate(HORIZONS):
        out[f"samples_{_name(h)}"] = int(np.isfinite(stacked["ade"][:, j]).sum())
        for k, values in stacked.items():
            out[f"{'miss_rate' if k == 'miss' else k}_{_name(h)}"] = _mean(values[:, j])
    return out


def _logged(source: ScenarioSource) -> Scenario:
    """The scenario a source loads; evaluate scores logs (and recordings), never live episodes."""
    kind, item = source()
    if kind != "log":
        raise ValueError(f"{source.where}: open loop needs a log or a recording, not a {kind} episode")
    return item


def run_one(index: int, spec: PolicySpec, source: ScenarioSource, planner_cache: dict) -> tuple[dict[str, Any], ScenarioErrors | None]:
    """One scenario's row (and its errors); any exception, reading the log included, becomes a failed
    row, never an aborted run."""
    row: dict[str, Any] = {"index": index, "scenario_id": "", "source": source.where}
    row["policy"] = spec.name if not spec.is_planner else ("planner" if spec.refine else "planner-raw")
    wall = time.perf_counter()
    errors = None
    try:
        scenario = _logged(source)
        row["scenario_id"] = scenario.scenario_id
        errors = evaluate_scenario(open_loop_policy(spec, scenario, planner_cache), scenario)
        row.update(figures([errors]))
        row["ols"] = errors.ols
        row["plan_status"] = ";".join(f"{k}={v}" for k, v in sorted(Counter(errors.statuses).items()))
        row["plan_ms_mean"] = float(errors.seconds.mean() * 1e3)
        row["status"] = "ok"
    except Exception as e:  # a failing scenario is recorded, the run goes on
        row["status"] = "failed"
        row["error"] = _error_text(e, source.where)
        row["traceback"] = traceback.format_exc(limit=6)
    row["wall_s"] = time.perf_counter() - wall
    return row, errors


def summarise(rows: list[dict[str, Any]], errors: list[ScenarioErrors]) -> dict[str, Any]:
    """Overall figures: per-horizon means over all samples, the OLS as the mean over scenarios."""
    ok = [r for r in rows if r["status"] == "ok"]
    summary: dict[str, Any] = {"scenarios": len(rows), "ok": len(ok), "failed": len(rows) - len(ok)}
    if errors:
        summary.update(figures(errors))
    scored = [e.ols for e in errors if e.ols is not None]
    summary["ols"] = float(np.mean(scored)) if scored else None
    summary["ols_scenarios"] = len(scored)
    return summary


def write_samples(path: Path, rows: list[dict[str, Any]], errors: list[ScenarioErrors | None]) -> None:
    """One CSV row per sample: scenario, t0 (s), future reached (s), errors per horizon (empty where none)."""
    names = [f"{k}_{_name(h)}" for h in HORIZONS for k in ("ade", "fde", "ahe", "fhe", "miss")]
    text = io.StringIO()
    writer = csv.writer(text)
    writer.writerow(["scenario_id", "t0_s", "future_s", *names])
    for row, e in zip(rows, errors):
        if e is None:
            continue
        for i in range(len(e.t0)):
            values = [getattr(e, k)[i, j] for j in range(len(HORIZONS)) for k in ("ade", "fde", "ahe", "fhe", "miss")]
            cells = ["" if math.isnan(v) else f"{v:.6g}" for v in values]
            writer.writerow([row["scenario_id"], f"{e.t0[i]:.3f}", f"{e.reach[i]:.1f}", *cells])
    write_bytes_atomic(path, text.getvalue().encode())


def loaded(scenario: Scenario) -> ScenarioSource:
    """A source for a scenario already in memory (named by its `source`)."""
    return ScenarioSource(scenario.source, lambda: ("log", scenario))


def evaluate_sources(
    spec: PolicySpec, sources: list[ScenarioSource], out: str | Path, progress: bool = True, label: str = ""
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Evaluate `spec` open loop on every source, each read inside its own row; write results to `out`
    as they come (the folder as it is: `run_evaluation` applies the out-folder rule)."""
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, Any]] = []
    per_scenario: list[ScenarioErrors | None] = []
    cache: dict = {}
    bar = tqdm(sources, desc=f"evaluate {spec.name}", unit="scenario", disable=not progress)
    for i, source in enumerate(bar):
        row, errors = run_one(i, spec, source, cache)
        rows.append(row)
        per_scenario.append(errors)
        summary = summarise(rows, [e for e in per_scenario if e is not None])
        write_rows(out, rows, summary)
        bar.set_postfix(failed=summary["failed"], ade_8s=_metres(summary.get("ade_8s")))
    summary = summarise(rows, [e for e in per_scenario if e is not None])
    summary.update({"policy": rows[0]["policy"] if rows else spec.name, "scenarios_source": label,
                    "horizons_s": list(HORIZONS), "miss_thresholds_m": list(MISS_THRESHOLDS),
                    "constant_velocity_window_s": CV_WINDOW_S})  # fmt: skip
    write_rows(out, rows, summary)
    write_samples(out / "samples.csv", rows, per_scenario)
    return rows, summary


def evaluate_scenarios(
    spec: PolicySpec, scenarios: list[Scenario], out: str | Path, progress: bool = True, label: str = ""
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """`evaluate_sources` over scenarios already in memory."""
    return evaluate_sources(spec, [loaded(s) for s in scenarios], out, progress, label)


def _json_object(path: Path) -> dict[str, Any] | None:
    """The JSON object in `path`, or None where it is missing, unreadable or not an object."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _not_an_evaluation(out: Path) -> RunFolderError:
    """The refusal of a non-empty folder without a readable evaluation.json."""
    simulated = _earlier_run(out)
    if simulated is not None:
        return RunFolderError(
            f"--out {out}: holds a boxplan simulate run ({_describe(simulated)}; run.json), not an "
            "evaluation; pass another folder for evaluate"
        )
    held = _listing(sorted(p.name + ("/" if p.is_dir() else "") for p in out.iterdir()))
    return RunFolderError(
        f"--out {out}: not empty and not a boxplan evaluate run (no readable {EVALUATION_FILE}; it holds "
        f"{held}); pass a new or empty folder"
    )


def _differences(earlier: dict[str, Any], identity: dict[str, Any]) -> list[str]:
    """The identity keys in which an earlier evaluation differs (the refine flag only for the planner)."""
    keys = [k for k in identity if not (k == "refine" and identity["policy"] in BASELINES)]
    return [k for k in keys if _comparable(k, earlier.get(k)) != _comparable(k, identity[k])]


def _strangers(out: Path) -> list[str]:
    """What in `out` an evaluation did not write."""
    return sorted(
        p.name + ("/" if p.is_dir() else "")
        for p in out.iterdir()
        if not (p.is_file() and _written_name(p.name, lambda n: n in WRITTEN_FILES))
    )


def prepare_evaluation_folder(out: Path, identity: dict[str, Any]) -> None:
    """Make `out` ready for the evaluation `identity`: create it, or clear an earlier evaluation of the
    same identity (its files only). Raise RunFolderError, naming the folder and what is in it, for a
    file, a simulate run, another evaluation, or a folder of anything else."""
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"--out {out}: is a file, not a folder")
    if not out.exists() or not any(out.iterdir()):
        out.mkdir(parents=True, exist_ok=True)
        return
    earlier = _json_object(out / EVALUATION_FILE)
    if earlier is None:
        raise _not_an_evaluation(out)
    differs = _differences(earlier, identity)
    if differs:
        raise RunFolderError(
            f"--out {out}: holds an evaluation of {_describe(earlier)}, not of {_describe(identity)} "
            f"(differs in {', '.join(differs)}); pass another folder, or remove that one to replace it"
        )
    strangers = _strangers(out)
    if strangers:
        raise RunFolderError(
            f"--out {out}: an earlier evaluation of {_describe(identity)}, but it also holds "
            f"{_listing(strangers)}, which a rerun would not replace; move them away or pass another folder"
        )
    for path in out.iterdir():
        path.unlink()  # all of them the earlier evaluation's (_strangers found nothing else)


def run_evaluation(
    spec: PolicySpec, scenarios: str, out: str | Path, progress: bool = True
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Evaluate `spec` on `scenarios`: logs listed and read one per row, or, for
    highway-env:<env>:<episodes>, episodes recorded first with the expert driving.

    `out` is missing, empty, or an earlier evaluation of the same policy, refine flag and source, which
    is replaced (see the module doc); anything else raises RunFolderError before a scenario is read or
    recorded.
    """
    out = Path(out)
    recorded = parse_highway(scenarios) is not None
    sources = [] if recorded else scenario_sources(scenarios)
    identity = run_identity(spec, scenarios)  # what makes a folder this evaluation's own
    prepare_evaluation_folder(out, identity)
    write_json_atomic(out / EVALUATION_FILE, identity)
    if recorded:
        sources = [loaded(s) for s in load_scenarios(scenarios, progress=progress)]
    return evaluate_sources(spec, sources, out, progress, label=scenarios)


def last_line(summary: dict[str, Any]) -> str:
    """`open loop: ADE@8s <m> m, FDE@8s <m> m over <N> samples` (N: samples with the full 8 s future)."""
    h = _name(HORIZONS[-1])
    ade, fde = (_metres(summary.get(f"{k}_{h}")) for k in ("ade", "fde"))
    return f"open loop: ADE@{h} {ade} m, FDE@{h} {fde} m over {summary.get(f'samples_{h}', 0)} samples"


def _metres(value: float | None) -> str:
    return "nan" if value is None else f"{value:.3f}"
