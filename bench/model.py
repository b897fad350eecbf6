"""Planner network, losses and the whole planning cycle on CPU.

    python bench/model.py [--repeats 50] [--threads 1]

On one torch thread by default, as simulate's workers plan (boxplan.eval.pool.one_core_process), and
on numba's work-queue threading layer, as they do: on a 2-core machine shared with other work, two
threads wait on each other at every parallel region of a batch-1 forward.

1. batch-1 inference: 1 ego + 64 agents x 21 steps + 128 map elements x 20 points, every element valid,
   with the fitted network (below: the recipe's) in float32 and with bf16 GNN matmuls (the Planner's
   default on CPUs with AMX), timed in turns, and how far the bf16 plan is from the float32 one;
2. training throughput: batch 64, forward and backward with all four losses;
3. collision loss forward and backward at B = 64, T = 80, 64 agents (its screened path against the dense
   evaluation of every circle-box pair, the baseline);
4. the whole Planner.plan cycle on a real log (features, network, yield guard, refiner, controls),
   against nuPlan's 1 s planning budget per step, with the deployed network: configs/train.toml's
   [model] on its [features] (hidden 128, the route prior, tracked image boxes), fitted to the logs
   (`_common.fitted_checkpoint`, once; or `--checkpoint`): an untrained one plans
   impossible stops, which no working planner does. Timed on
   a second pass over the log's times, after a first (printed too) in which oneDNN compiles its bf16
   kernels for each new element count.
5. batch-1 float32 inference on each local-GNN reading (ModelConfig.gnn: pool, learned_edges), timed in
   turns;
6. the closed loop's cycle with perception, each step as the simulator's planner runs it: the sample
   from the world, the perception pipeline on that step's projected boxes (detector model, one
   ByteTrack update, the tracks), the guard's objects, then Planner.plan on the sample and its tracks,
   in float32 and in the Planner's default precision; the stages in wall time, the whole step also in
   CPU time (time.process_time: steadier on a shared machine), and the load average around it; then
   the float32 network alone on the cycle's own batches, its inference chain against the
   module-by-module no-grad forward it replaced, in turns (CPU time).
Last line: `plan cycle: <ms> ms median (network <ms>, refine <ms>); with perception, fp32: <ms> ms median,
CPU <ms> ms`.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

from boxplan.eval.pool import workqueue_numba
from boxplan.kinematics import VehicleParams
from boxplan.losses import LossWeights, PlanningLoss, collision_loss
from boxplan.model import ModelConfig, PlannerNet, describe
from boxplan.model.data import random_batch
from boxplan.model.network import fast_bf16_matmul
from boxplan.model.perf import keep_freed_memory

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import RECIPE, SHARED, bench_logs, planner_for  # noqa: E402


def timed(fn, repeats: int, warmup: int = 3) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def ms(values: list[float]) -> tuple[float, float]:
    """(median, p90) in milliseconds."""
    v = sorted(values)
    return statistics.median(v) * 1e3, v[min(len(v) - 1, int(0.9 * len(v)))] * 1e3


def full_batch(batch_size: int, agent_repr: str = "image_boxes", map_features: int = 4) -> torch.Tensor:
    """Every slot valid; with map_features 5, a route flag on every other map element."""
    b = random_batch(batch_size=batch_size, agents=64, map_elements=128, agent_repr=agent_repr, seed=1)
    b.agents_mask[:] = True
    b.map_mask[:] = True
    b.ego_history_mask[:] = True
    if map_features > b.map_points.shape[-1]:
        flag = (torch.arange(b.map_points.shape[1]) % 2).float()[None, :, None, None].expand(*b.map_points.shape[:-1], 1)
        b.map_points = torch.cat([b.map_points, flag], dim=-1)
    return b


def bench_inference(model: PlannerNet, repeats: int) -> tuple[dict[str, tuple[float, float]], float]:
    """(median, p90) ms per inference precision, the two timed in turns; and the largest difference
    of the bf16 plan from the fp32 one, in m."""
    batch = full_batch(1, model.config.agent_repr, model.config.map_features)
    times: dict[str, list[float]] = {"fp32": [], "bf16": []}
    plans = {}
    with torch.inference_mode():
        for precision in times:
            plans[precision] = model.set_inference_precision(precision)(batch)
            timed(lambda: model(batch), 0, warmup=3)
        for _ in range(repeats):  # in turns, so both see the same machine
            for precision, out in times.items():
                model.set_inference_precision(precision)
                out.extend(timed(lambda: model(batch), 1, warmup=0))
    model.set_inference_precision("fp32")
    diff = float((plans["bf16"] - plans["fp32"]).abs().max())
    return {precision: ms(v) for precision, v in times.items()}, diff


def bench_gnn_readings(repeats: int) -> dict[str, tuple[float, float]]:
    """(median, p90) ms of batch-1 float32 inference of the default-size network on each
    ModelConfig.gnn reading (untrained weights: the time does not depend on them), timed in turns."""
    batch = full_batch(1)
    nets = {g: PlannerNet(ModelConfig(gnn=g)).eval() for g in ("pool", "learned_edges")}
    times: dict[str, list[float]] = {g: [] for g in nets}
    with torch.inference_mode():
        for net in nets.values():
            timed(lambda net=net: net(batch), 0, warmup=3)
        for _ in range(repeats):
            for g, net in nets.items():
                times[g].extend(timed(lambda net=net: net(batch), 1, warmup=0))
    return {g: ms(v) for g, v in times.items()}


def bench_training(model: PlannerNet, repeats: int) -> float:
    batch = full_batch(64, model.config.agent_repr)
    loss_fn = PlanningLoss(LossWeights(imitation=1.0, jerk=1e-5, curvature=1e-3, collision=1.0))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def step():
        opt.zero_grad(set_to_none=True)
        loss_fn(model(batch), batch).total.backward()
        opt.step()

    times = timed(step, max(3, repeats // 10), warmup=1)
    return 64 / statistics.median(times)


def bench_collision(repeats: int) -> dict[str, tuple[float, float]]:
    rng = np.random.default_rng(0)
    b, t, n = 64, 80, 64
    s = torch.linspace(0.5, 40.0, t)
    plan = torch.stack([s.expand(b, t), torch.zeros(b, t), torch.zeros(b, t)], -1).clone().requires_grad_(True)
    agents = torch.zeros(b, n, t, 5)
    agents[..., 0] = torch.from_numpy(rng.uniform(-40, 40, (b, n, 1))).float() + s
    agents[..., 1] = torch.from_numpy(rng.uniform(-10, 10, (b, n, 1))).float()
    agents[..., 2] = torch.from_numpy(rng.uniform(-np.pi, np.pi, (b, n, 1))).float()
    agents[..., 3], agents[..., 4] = 4.5, 1.9
    mask = torch.ones(b, n, t, dtype=torch.bool)
    params = VehicleParams()
    out = {}
    for strategy in ("auto", "dense"):
        def run(strategy=strategy):
            plan.grad = None
            value, _ = collision_loss(plan, agents, mask, params, strategy=strategy)
            value.backward()

        out[strategy] = ms(timed(run, repeats))
    return out


def bench_plan_cycle(planner, logs: list, repeats: int) -> tuple[dict[str, float], dict[str, float], str]:  # noqa: ANN001
    """Median stage times of Planner.plan over `repeats` times of a real log: a first pass, then the
    timed pass over the same times (warm). oneDNN compiles its bf16 kernels once per new matrix shape
    (the element count changes from step to step: 19 counts in 60 steps of scene-0061, about 7 ms each
    the first time), a one-off cost per process that the first pass shows and a running stack pays once."""
    from boxplan.scene.readers import read_scenarios

    scenario = read_scenarios(SHARED / "nuscenes_0")[0] if SHARED.exists() else logs[0]
    where = f"{scenario.scenario_id} ({scenario.num_agents} agents), network precision {planner.model.inference_precision}"
    times = np.arange(2.0, min(scenario.timestamps[-1] - scenario.timestamps[0] - 8.0, 12.0), 0.1) + scenario.timestamps[0]
    times = [float(times[k % len(times)]) for k in range(repeats)]
    statuses: dict[str, int] = {}
    passes = []
    for _ in range(2):
        stages: dict[str, list[float]] = {"features": [], "network": [], "guard": [], "refine": [], "control": [], "total": []}
        for t in times:
            plan = planner.plan((scenario, t))
            for key in stages:
                stages[key].append(plan.timings[key])
            statuses[plan.status] = statuses.get(plan.status, 0) + 1
        passes.append({k: statistics.median(v) * 1e3 for k, v in stages.items()})
    return passes[1], passes[0], f"{where}; refiner status {statuses}"


def bench_perception_cycle(planner, logs: list, repeats: int) -> tuple[dict[str, float], str, list]:  # noqa: ANN001
    """Median stage times of the closed loop's cycle, each 0.1 s step as the simulator's planner runs
    it (boxplan.eval.policies.PlannerPolicy): the sample from the world (`sample`), the perception
    pipeline (`boxplan.perception.PerceptionPipeline`: that step's projected boxes, the detector model,
    one ByteTrack update, the window's tracks), the objects the yield guard watches, then Planner.plan
    on the sample and its tracks (features, network, guard with the log's speeds to resume to, refine,
    control; the start state estimated from the poses); over consecutive steps of
    a real log (a first pass untimed, as in `bench_plan_cycle`). Also the network's input batches of
    the timed pass, for `bench_network`."""
    from boxplan.guard import objects_in_view
    from boxplan.perception import PerceptionPipeline
    from boxplan.perception.classes import CLASS_TO_AGENT_TYPE
    from boxplan.scene.image_boxes import boxes_in_step_frames, keep_tracks
    from boxplan.scene.readers import read_scenarios

    scenario = read_scenarios(SHARED / "nuscenes_0")[0] if SHARED.exists() else logs[0]
    f = planner.features
    start = scenario.timestamps[0] + 2.0
    steps = max(1, min(repeats, int((scenario.timestamps[-1] - scenario.timestamps[0] - 10.0) / 0.1)))
    times = [float(start + 0.1 * k) for k in range(steps)]
    stages: dict[str, list[float]] = {}
    batches: list = []
    network = planner._network

    def keep_batch(batch, arrays, network_batch):  # noqa: ANN001, ANN202
        batches.append(batch)
        return network(batch, arrays, network_batch)

    for timed_pass in (False, True):
        pipe = PerceptionPipeline(frames=f.sample.history_steps + 1, model=f.detector, tracker=f.tracker, seed=f.noise_seed)
        planner._network = keep_batch if timed_pass else network
        for t in times:
            t0, c0 = time.perf_counter(), time.process_time()
            sample = planner.sample((scenario, t))  # what a car's stack holds of the world at t
            t1, c1 = time.perf_counter(), time.process_time()
            boxes = boxes_in_step_frames(sample)[:, -1]  # the step's 3D boxes (a car's would come from its cameras)
            valid = sample.agents_history_valid[:, -1] & sample.ego_history_valid[-1]
            rows = pipe.step(boxes, valid)
            feats, vis, cls = keep_tracks(rows.features, rows.visible, rows.classes, f.sample.max_agents)
            t2, c2 = time.perf_counter(), time.process_time()
            step = scenario.index_at(t)
            objects = objects_in_view(scenario, step)
            plan = planner.plan(sample, agents=(feats, vis, CLASS_TO_AGENT_TYPE[cls]), objects=objects,
                                resume=resume_speed(planner, scenario, step))
            c3 = time.process_time()
            if timed_pass:
                timings = {"sample": t1 - t0, "perception": t2 - t1, **plan.timings, "cycle": time.perf_counter() - t0,
                           "cycle_cpu": c3 - c0, "sample_cpu": c1 - c0, "perception_cpu": c2 - c1, "plan_cpu": c3 - c2}
                for key, value in timings.items():
                    stages.setdefault(key, []).append(value)
    planner._network = network
    medians = {k: statistics.median(v) * 1e3 for k, v in stages.items()}
    return medians, f"{scenario.scenario_id}, {steps} consecutive steps", batches


def resume_speed(planner, scenario, step: int) -> float:  # noqa: ANN001
    """The logged ego's fastest speed over the guard's resume window up to `step` (what
    PlannerPolicy.resume hands the guard from the car's own speeds)."""
    guard = planner.guard
    if guard is None or guard.resume_window <= 0:
        return 0.0
    first = max(0, step + 1 - int(round(guard.resume_window / planner.dt)))
    return float(np.hypot(*scenario.ego[first : step + 1, 3:5].T).max())


def bench_network(model: PlannerNet, batches: list, repeats: int) -> dict[str, float]:
    """Median CPU ms of the network alone on the closed loop's batches: the inference chain
    (boxplan.model.inference, what PlannerNet.forward runs without a gradient) and, as the baseline,
    the module-by-module no-grad forward it replaced, timed in turns call by call; and the largest
    difference of their plans (m)."""
    times: dict[str, list[float]] = {"chain": [], "modules": []}

    def modules(batch):  # noqa: ANN001, ANN202
        model.packed_inference = lambda batch: False  # the instance's, for this call only
        try:
            return model(batch)
        finally:
            del model.packed_inference

    runs = {"chain": model, "modules": modules}
    with torch.inference_mode():
        diff = max(float((model(b) - modules(b)).abs().max()) for b in batches)
        for _ in range(max(1, repeats // len(batches) + 1)):
            for b in batches:
                for name, run in runs.items():
                    c = time.process_time()
                    run(b)
                    times[name].append(time.process_time() - c)
    out = {name: statistics.median(v) * 1e3 for name, v in times.items()}
    out["diff"] = diff
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--checkpoint", default=None, help="trained checkpoint for the plan cycle (default: fit one)")
    args = parser.parse_args()
    workqueue_numba()
    torch.set_num_threads(args.threads)
    keep_freed_memory()
    torch.manual_seed(0)
    logs, name = bench_logs()
    planner, path = planner_for(args.checkpoint, logs, recipe=RECIPE)
    model = planner.model
    print(describe(model))
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, CPU; network {path}")
    inf, diff = bench_inference(model, args.repeats)
    print(f"{'batch-1 inference, fp32':<44}{inf['fp32'][0]:8.2f} ms median, p90 {inf['fp32'][1]:.2f} ms")
    bf16 = "bf16 GNN matmuls" + (" (AMX)" if fast_bf16_matmul() else " (no AMX here: emulated)")
    print(f"{'batch-1 inference, ' + bf16:<44}{inf['bf16'][0]:8.2f} ms median, p90 {inf['bf16'][1]:.2f} ms   "
          f"(target <= 5 ms; plan within {diff * 100:.1f} cm of fp32)")
    readings = bench_gnn_readings(args.repeats)
    print(f"{'batch-1 inference fp32, gnn = pool':<44}{readings['pool'][0]:8.2f} ms median (untrained weights)")
    print(f"{'batch-1 inference fp32, gnn = learned_edges':<44}{readings['learned_edges'][0]:8.2f} ms median   "
          f"({readings['learned_edges'][0] / readings['pool'][0]:.2f}x pool)")
    throughput = bench_training(PlannerNet(ModelConfig()).train(), args.repeats)
    print(f"{'training, batch 64, all losses':<44}{throughput:8.0f} samples/s")
    col = bench_collision(args.repeats)
    print(f"{'collision loss fwd+bwd B64 T80 N64':<44}{col['auto'][0]:8.2f} ms median, p90 {col['auto'][1]:.2f} ms   (target <= 20 ms)")
    print(f"{'  baseline: dense, every pair':<44}{col['dense'][0]:8.2f} ms median   ({col['dense'][0] / col['auto'][0]:.1f}x slower)")
    planner.model.set_inference_precision("auto")  # the Planner's default
    cycle, first, where = bench_plan_cycle(planner, logs, args.repeats)
    print(f"plan cycle on {where}")
    print(f"{'  first pass over the times (new shapes)':<44}{first['total']:8.2f} ms median (network {first['network']:.2f}); then warm:")
    for key in ("features", "network", "guard", "refine", "control"):
        print(f"  {key:<42}{cycle[key]:8.2f} ms median")
    print(f"{'  total':<44}{cycle['total']:8.2f} ms median   ({1000.0 / cycle['total']:.0f}x inside nuPlan's 1 s step)")
    loop = {}
    load = os.getloadavg()[0]
    for precision in ("fp32", "auto"):
        planner.model.set_inference_precision(precision)
        loop[precision], where, batches = bench_perception_cycle(planner, logs, args.repeats)
        if precision == "fp32":
            alone = bench_network(planner.model, batches, args.repeats)
    print(f"closed-loop cycle with perception (sample -> pipeline on projected boxes -> tracks -> plan) on {where}; "
          f"load average {load:.2f} before, {os.getloadavg()[0]:.2f} after")
    for precision, c in loop.items():
        name = "fp32" if precision == "fp32" else planner.model.inference_precision + " GNN matmuls"
        print(f"  {name:<42}{c['cycle']:8.2f} ms median (sample {c['sample']:.2f}, perception {c['perception']:.2f}, "
              f"features {c['features']:.2f}, network {c['network']:.2f}, guard {c['guard']:.2f}, refine {c['refine']:.2f}, "
              f"control {c['control']:.2f}); CPU {c['cycle_cpu']:.2f} ms (sample {c['sample_cpu']:.2f}, perception "
              f"{c['perception_cpu']:.2f}, plan {c['plan_cpu']:.2f})")
    print(f"  {'network alone on those batches, fp32, CPU':<42}{alone['chain']:8.2f} ms median, against "
          f"{alone['modules']:.2f} ms module by module ({alone['chain'] / alone['modules']:.2f}x; plans within "
          f"{alone['diff'] * 1e6:.1f} um)")
    print(f"plan cycle: {cycle['total']:.2f} ms median (network {cycle['network']:.2f}, refine {cycle['refine']:.2f}); "
          f"with perception, fp32: {loop['fp32']['cycle']:.2f} ms median, CPU {loop['fp32']['cycle_cpu']:.2f} ms (target <= 10 ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
