"""Benchmark of the QP refiner: the deployed refiner (the planner's, default SQP passes), one QP on the interior-point hot path, the OSQP and piqp back ends, cvxpy (DPP and rebuilt), qpsolvers.

Pinned to one core (os.sched_setaffinity to one CPU, and torch / BLAS threads = 1) so that the
numbers are single-core. Plans come from `boxplan.refine.samples.random_plans(harsh=True)`, a set
where many limits are active (active rows per plan at T = 80 are counted on the reference solution of
the first pass and printed; the regime that matters is >= 30).

Two comparisons:
- Deployed: `QPRefiner(horizon=T)` as `Planner` runs it (every SQP pass it takes), against cvxpy DPP
  solving the same QPs, every pass's, each plan's time the sum over its passes
  (`refine(..., trace=...)` records them). "max err" is the largest position difference, over all
  those QPs, of our solution from a tight-tolerance (1e-10) Clarabel solve of the same QP.
- One QP (sqp_passes=1): every solver on the first-pass QP of each plan, the table's rows.
The cvxpy reference states the QP independently (p, v, a with integration rows, the tracking errors
along and across each knot's path frame). cvxpy's Clarabel runs at the interior point's own
tolerances (rows 1e-5, gap 1e-6: `SAME_TOLERANCE`), its error printed beside ours.
"refine()" rows time the whole call (validation, values, solve, outputs; the measured violations are
computed when first read and are not included). The machine may be shared: compare rows of one run.

Usage: .venv/bin/python bench/refine.py [--plans N] [--slow-plans N] [--batch 64]
Last line: refine T=80: <ms> ms median, <X>x faster than cvxpy-DPP, max err <m> m   (the deployed
refiner; the one-QP figures and the OSQP and piqp back ends' lines come before it). Its times come
from refine() and the cvxpy DPP re-solves of the same QPs timed in turns, by blocks of 10 plans each
after one untimed call, so that both see the same machine speed and both run warm; the table's rows
are timed one solver after another.
"""

from __future__ import annotations

import argparse
import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import time  # noqa: E402
import warnings  # noqa: E402
from collections import Counter  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402

from boxplan.refine.comparisons import available_backends, solve_backend  # noqa: E402
from boxplan.refine.passes import PassQP  # noqa: E402
from boxplan.refine.qp import INTERIOR_TOLERANCES, QPRefiner, initial_state  # noqa: E402
from boxplan.refine.reference import CvxpyRefineQP, one_plan, solve_rebuilt  # noqa: E402
from boxplan.refine.samples import random_plans  # noqa: E402

TIGHT = dict(tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10, tol_ktratio=1e-8)
SAME_TOLERANCE = dict(
    tol_feas=INTERIOR_TOLERANCES["tol_p"], tol_gap_abs=INTERIOR_TOLERANCES["tol_gap"], tol_gap_rel=INTERIOR_TOLERANCES["tol_gap"]
)
"""Clarabel at the interior point's own stopping tolerances (rows, gap), for the timed comparisons."""
ACTIVE_TOL = 1e-5
"""A row within this (compliance-scaled units) of its bound at the reference solution is active."""


def pin_one_core() -> str:
    torch.set_num_threads(1)
    if hasattr(os, "sched_setaffinity"):
        cpu = sorted(os.sched_getaffinity(0))[0]
        os.sched_setaffinity(0, {cpu})
        return f"pinned to CPU {cpu} (sched_setaffinity), torch/BLAS threads = 1"
    return "torch/BLAS threads = 1 (no sched_setaffinity on this OS)"


def stats(times: list[float]) -> tuple[float, float]:
    a = np.asarray(times) * 1e3
    return float(np.median(a)), float(np.percentile(a, 90))


def positions_of(refiner: QPRefiner, vals, b: int, x: np.ndarray) -> np.ndarray:  # noqa: ANN001
    pb = refiner.problem
    return pb.knot_signals(pb.control_points(x[None], vals.points[b : b + 1]))["positions"][0]


def active_rows(refiner: QPRefiner, sol, x0: np.ndarray, theta: np.ndarray, vref: np.ndarray) -> int:  # noqa: ANN001
    """Limit rows at their bound in a reference solution (each two-sided row counted once)."""
    pb = refiner.problem
    bnd = pb.limits.bounds(vref[None], pb.inside)
    r_up, r_lo = pb.limit_values(sol.velocity[None], sol.accel[None], x0[None], theta[None], bnd.beta)
    at_hi = np.abs(r_up - bnd.hi) * pb.scale <= ACTIVE_TOL
    at_lo = np.abs(r_lo - bnd.lo) * pb.scale <= ACTIVE_TOL
    return int(np.sum(at_hi | at_lo))


def time_refine(refiner: QPRefiner, raw: np.ndarray, ego: np.ndarray, tight: list | None, n: int) -> tuple[list[float], list[float], list]:
    """refine() one plan per call: wall times, position errors against the reference, outputs."""
    refiner.refine(raw[0], ego[0])  # warm the process
    times, errs, outs = [], [], []
    for b in range(n):
        t0 = time.perf_counter()
        out = refiner.refine(raw[b], ego[b])
        times.append(time.perf_counter() - t0)
        errs.append(float(np.abs(out.positions[0] - tight[b].positions).max()) if tight is not None else float("nan"))
        outs.append(out)
    return times, errs, outs


def head_to_head(ours_on, theirs_on, n: int, rounds: int = 2, block: int = 10) -> tuple[float, float, float, float]:  # noqa: ANN001
    """Median ms of ours_on(b) and theirs_on(b) over plans b < n, timed in turns by blocks of `block`
    plans (ours on a block, then theirs on the same block), each block after one untimed call:
    (ours, theirs) in wall time, then in this process's CPU time (time.process_time: on a shared
    machine the time it is descheduled is not its own). This machine's speed drifts by up to 2x
    within minutes: in turns both see the same drift. Warm: after the other's block, a first call
    finds its code and data evicted from the caches, as in the table."""
    wall: tuple[list[float], list[float]] = ([], [])
    cpu: tuple[list[float], list[float]] = ([], [])
    for _ in range(rounds):
        for start in range(0, n, block):
            plans = range(start, min(start + block, n))
            for i, solve in enumerate((ours_on, theirs_on)):
                solve(plans[0])  # untimed: reload the caches
                for b in plans:
                    t0, c0 = time.perf_counter(), time.process_time()
                    solve(b)
                    wall[i].append(time.perf_counter() - t0)
                    cpu[i].append(time.process_time() - c0)
    return stats(wall[0])[0], stats(wall[1])[0], stats(cpu[0])[0], stats(cpu[1])[0]


def deployed_qps(refiner: QPRefiner, raw: np.ndarray, ego: np.ndarray) -> list[list[tuple]]:
    """Per plan, the QPs the deployed refiner solves (every pass it takes, `refine(..., trace=...)`)
    as (x0 [6], tracking, theta, vref, coupling, positions of our solution [T, 2] or None, hard: the
    QP is the hard-braking refiner's, `QPRefiner.hard`)."""
    pb = refiner.problem
    out = []
    for b in range(len(raw)):
        trace: list[PassQP] = []
        refiner.refine(raw[b], ego[b], trace=trace)
        qps = []
        for p in trace:
            hard = p.problem is not None
            x0 = initial_state((refiner.hard if hard else refiner).planning_start(ego[b : b + 1]))[0]
            pos = pb.knot_signals(pb.control_points(p.x, p.points))["positions"][0] if p.ok[0] else None
            qps.append((x0, one_plan(p.tracking, 0), p.theta[0], p.vref[0], p.coupling[0], pos, hard))
        out.append(qps)
    return out


def deployed(T: int, raw: np.ndarray, ego: np.ndarray, ref_qp: CvxpyRefineQP, headline: bool) -> dict:
    """The deployed refiner against cvxpy DPP on the same QPs (every pass's): times, errors, passes."""
    refiner = QPRefiner(horizon=T)
    qps = deployed_qps(refiner, raw, ego)
    # plans that brake harder than comfort are the hard-braking refiner's QPs: their own cvxpy twin
    hard_qp = CvxpyRefineQP(refiner.hard.problem) if refiner.hard is not None and any(q[6] for p in qps for q in p) else None
    errs, cvx_errs = [], []
    for plan in qps:
        for x0, tracking, theta, vref, coupling, pos, hard in plan:
            qp = hard_qp if hard else ref_qp
            tight = qp.solve(x0, tracking, theta, vref, coupling, solver="CLARABEL", **TIGHT).positions
            same = qp.solve(x0, tracking, theta, vref, coupling, solver="CLARABEL", **SAME_TOLERANCE).positions
            errs.append(float(np.abs(pos - tight).max()) if pos is not None else float("inf"))
            cvx_errs.append(float(np.abs(same - tight).max()) if same is not None else float("inf"))

    def ours_on(b: int) -> None:
        refiner.refine(raw[b], ego[b])

    def dpp_on(b: int) -> None:
        for x0, tracking, theta, vref, coupling, _, hard in qps[b]:
            (hard_qp if hard else ref_qp).solve(x0, tracking, theta, vref, coupling, solver="CLARABEL", **SAME_TOLERANCE)

    times, _, outs = time_refine(refiner, raw, ego, None, len(raw))
    info = dict(
        table=(*stats(times), max(errs)), err=max(errs), cvx_err=max(cvx_errs),
        passes=Counter(len(p) for p in qps), statuses=Counter(o.status[0].value for o in outs),
        hard=sum(any(q[6] for q in p) for p in qps),
    )
    info["in_turns"] = head_to_head(ours_on, dpp_on, len(raw)) if headline else None
    return info


def bench_horizon(T: int, n_plans: int, n_slow: int, batch: int, seed: int, headline: bool = False) -> dict:
    rng = np.random.default_rng(seed)
    raw, ego = random_plans(rng, n_plans, T, 0.1, harsh=True)
    # One QP (sqp_passes=1) for every solver, the problem cvxpy and qpsolvers solve too, at the comfort
    # bounds for every plan (hard braking would hand some to another problem, `QPRefiner.hard`); the
    # deployed refiner (default passes, hard braking) against cvxpy on all of its QPs in `deployed`.
    refiner = QPRefiner(horizon=T, sqp_passes=1, hard_braking=False)  # the hot path: backend="interior"
    osqp_refiner = QPRefiner(horizon=T, backend="osqp", sqp_passes=1, hard_braking=False)
    piqp_refiner = QPRefiner(horizon=T, backend="piqp", sqp_passes=1, hard_braking=False)
    pb = refiner.problem
    x0 = initial_state(refiner.planning_start(ego))
    tracking, theta, vref, coupling = refiner.reference(raw, ego)
    vals = pb.values(raw[..., :2], x0, tracking, theta, vref, coupling=coupling)
    ref_qp = CvxpyRefineQP(pb)
    tight = [ref_qp.solve(x0[b], one_plan(tracking, b), theta[b], vref[b], coupling[b], solver="CLARABEL", **TIGHT) for b in range(n_plans)]
    active = np.asarray([active_rows(refiner, tight[b], x0[b], theta[b], vref[b]) for b in range(n_plans)])
    rows: dict[str, tuple[float, float, float]] = {}

    times, errs, outs = time_refine(refiner, raw, ego, tight, n_plans)
    rows["interior point (ours, refine())"] = (*stats(times), max(errs))
    rows["interior point (ours, solver only)"] = (*stats([o.solve_time_s[0] for o in outs]), max(errs))
    info = dict(
        statuses=Counter(o.status[0].value for o in outs),
        solvers=Counter(o.solver[0] for o in outs),
        ip_iters=np.asarray([o.iterations[0] for o in outs if o.solver[0] == "interior"]),
    )
    times, errs, oouts = time_refine(osqp_refiner, raw, ego, tight, n_plans)
    rows["osqp (ours, refine())"] = (*stats(times), max(errs))
    osqp_only = [o.solve_time_s[0] for o in oouts if o.solver[0] == "osqp"]
    info["iters"] = np.asarray([o.iterations[0] for o in oouts if o.solver[0] == "osqp"])
    info["osqp_only"] = stats(osqp_only) if osqp_only else (float("nan"), float("nan"))
    times, errs, pouts = time_refine(piqp_refiner, raw, ego, tight, n_plans)
    rows["piqp back end (ours, refine())"] = (*stats(times), max(errs))
    info["piqp_iters"] = np.asarray([o.iterations[0] for o in pouts if o.solver[0] == "piqp"])

    def reference_rows(name: str, solve, n: int) -> None:  # noqa: ANN001
        times, errs = [], []
        for b in range(n):
            t0 = time.perf_counter()
            sol = solve(b)
            times.append(time.perf_counter() - t0)
            errs.append(float(np.abs(sol.positions - tight[b].positions).max()) if sol.positions is not None else float("inf"))
        rows[name] = (*stats(times), max(errs))

    reference_rows(
        "cvxpy DPP re-solve (clarabel, same tol.)",
        lambda b: ref_qp.solve(x0[b], one_plan(tracking, b), theta[b], vref[b], coupling[b], **SAME_TOLERANCE),
        n_slow,
    )
    dep = deployed(T, raw, ego, ref_qp, headline)
    rows["deployed refiner (interior, all passes)"] = dep["table"]

    def ours_on(b: int) -> None:
        refiner.refine(raw[b], ego[b])

    def dpp_on(b: int) -> None:
        ref_qp.solve(x0[b], one_plan(tracking, b), theta[b], vref[b], coupling[b], **SAME_TOLERANCE)

    one_qp = head_to_head(ours_on, dpp_on, n_plans) if headline else None
    reference_rows(
        "cvxpy rebuilt per call (clarabel)",
        lambda b: solve_rebuilt(pb, x0[b], one_plan(tracking, b), theta[b], vref[b], coupling[b]),
        max(3, n_slow // 3),
    )
    for name in available_backends():
        times, errs = [], []
        for b in range(n_slow):
            t0 = time.perf_counter()
            x = solve_backend(pb, vals, b, name)
            times.append(time.perf_counter() - t0)
            errs.append(float(np.abs(positions_of(refiner, vals, b, x) - tight[b].positions).max()) if x is not None else float("inf"))
        rows[f"qpsolvers -> {name} (new solver each call)"] = (*stats(times), max(errs))
    # A batch of plans in one refine() call.
    braw, bego = random_plans(np.random.default_rng(seed + 1), batch, T, 0.1, harsh=True)
    batch_ms = {}
    for name, r in (("interior point", refiner), ("osqp", osqp_refiner), ("piqp", piqp_refiner)):
        r.refine(braw[:2], bego[:2])
        t0 = time.perf_counter()
        bout = r.refine(braw, bego)
        batch_ms[name] = ((time.perf_counter() - t0) * 1e3, Counter(s.value for s in bout.status), Counter(bout.solver))
    return dict(rows=rows, active=active, batch=batch_ms, one_qp=one_qp, deployed=dep, **info)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plans", type=int, default=60, help="plans per horizon for our paths")
    parser.add_argument("--slow-plans", type=int, default=20, help="plans for the slower solvers")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    warnings.simplefilter("ignore", UserWarning)
    print(pin_one_core())
    results = {}
    for T in (16, 80):
        r = bench_horizon(T, args.plans, min(args.slow_plans, args.plans), args.batch, args.seed, headline=T == 80)
        results[T] = r
        a, it = r["active"], r["iters"]
        print(
            f"\n== T = {T}: {args.plans} plans; active limit rows per plan median {np.median(a):.0f} "
            f"(min {a.min()}, max {a.max()}; {np.mean(a >= 30):.0%} with >= 30)"
        )
        print(f"   statuses {dict(r['statuses'])}; produced by {dict(r['solvers'])}")
        ip_it = r["ip_iters"]
        if len(ip_it):
            print(f"   interior-point iterations median {np.median(ip_it):.0f}, p90 {np.percentile(ip_it, 90):.0f}, max {ip_it.max()}")
        if len(it):
            print(
                f"   OSQP iterations median {np.median(it):.0f}, p90 {np.percentile(it, 90):.0f}; plans OSQP solved: "
                f"median {r['osqp_only'][0]:.2f} ms, p90 {r['osqp_only'][1]:.2f} ms; piqp iterations median {np.median(r['piqp_iters']):.0f}"
            )
        print(f"{'solver':46s} {'median ms':>10s} {'p90 ms':>10s} {'max err m':>12s}")
        for name, (med, p90, e) in r["rows"].items():
            print(f"{name:46s} {med:10.2f} {p90:10.2f} {e:12.2e}")
        for name, (ms, st, sv) in r["batch"].items():
            print(f"batch of {args.batch} in one refine() ({name}): {ms:.1f} ms ({ms / args.batch:.2f} ms per plan); {dict(st)}; {dict(sv)}")
    r = results[80]
    dep = r["deployed"]
    dpp_table = r["rows"]["cvxpy DPP re-solve (clarabel, same tol.)"][0]
    print(
        f"deployed refiner T=80: passes per plan {dict(sorted(dep['passes'].items()))}; statuses {dict(dep['statuses'])}; "
        f"{dep['hard']} of {sum(dep['passes'].values())} plans at the hard braking bounds; cvxpy at the same tolerance: max err {dep['cvx_err']:.2e} m"
    )
    for label, key in (("piqp back end", "piqp back end (ours, refine())"), ("OSQP back end", "osqp (ours, refine())")):
        med, _, e = r["rows"][key]
        print(f"refine T=80, one QP ({label}): {med:.2f} ms median, {dpp_table / med:.1f}x faster than cvxpy-DPP (table rows), max err {e:.2e} m")
    ours, dpp, _, _ = r["one_qp"]
    e = r["rows"]["interior point (ours, refine())"][2]
    print(f"refine T=80, one QP (interior point), in turns: {ours:.2f} ms median, {dpp / ours:.1f}x faster than cvxpy-DPP, max err {e:.2e} m")
    ours, dpp, ours_cpu, dpp_cpu = dep["in_turns"]
    print(f"in turns, by blocks of 10 of the {args.plans} plans: deployed refine() {ours:.2f} ms median, cvxpy DPP re-solves of its QPs {dpp:.2f} ms median")
    print(f"the same in CPU time (process_time): deployed refine() {ours_cpu:.2f} ms median, cvxpy {dpp_cpu:.2f} ms median, {dpp_cpu / ours_cpu:.1f}x")
    print(f"refine T=80: {ours:.2f} ms median, {dpp / ours:.1f}x faster than cvxpy-DPP, max err {dep['err']:.2e} m")


if __name__ == "__main__":
    main()
