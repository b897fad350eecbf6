"""Lockstep log replay: K scenarios stepped together, their plans made in one `Planner.plan_batch` call.

Each step, every run still going hands its observation to the planner; the plans come back in one
batch (the runs' t0 boxes projected in one call, `PlannerPolicy.observe_many`; the samples, detector
draws, trackers and features each run's own; the refiner solving them all at once) and each run
drives its own for one step. A run that ends leaves the batch, so the batch shrinks at the end of a group.

network_batch (Planner.plan_batch): 0 puts the whole batch through the network at once, the fastest,
but the network's float matmuls round differently with the batch size, so plans move by about 1e-5 m
from those planned one by one; 1 runs the network observation by observation and keeps every row bit
for bit that of a serial run (the refiner solves a plan alike in any batch).
"""

from __future__ import annotations

from collections.abc import Sequence

from boxplan.eval.policies import PlannerPolicy, Policy, PolicyOutput
from boxplan.eval.simulate import LogReplay, Rollout
from boxplan.guard import objects_in_view


def plan_together(policies: Sequence[Policy], runs: Sequence[LogReplay], network_batch: int = 0) -> list[PolicyOutput]:
    """One plan per run at its current step: the planner policies sharing the first one's Planner in
    one plan_batch call, any other policy on its own."""
    outputs: list[PolicyOutput | None] = [None] * len(runs)
    shared = next((p.planner for p in policies if isinstance(p, PlannerPolicy)), None)
    together = [i for i, p in enumerate(policies) if isinstance(p, PlannerPolicy) and p.planner is shared]
    if together:
        asked = PlannerPolicy.observe_many(
            [policies[i] for i in together], [runs[i].scene for i in together], [runs[i].step for i in together]
        )  # type: ignore[arg-type]
        plans = shared.plan_batch(
            [o for o, _ in asked], controls=False, ego_states=[runs[i].now for i in together],
            agents=[a for _, a in asked], network_batch=network_batch,
            objects=[objects_in_view(runs[i].scene, runs[i].step) for i in together],
            resume=[policies[i].resume(runs[i].now) for i in together],  # type: ignore[attr-defined]
        )  # fmt: skip
        for i, plan in zip(together, plans):
            outputs[i] = PlannerPolicy.output(plan)
    for i, policy in enumerate(policies):
        if outputs[i] is None:
            outputs[i] = policy.plan(runs[i].scene, runs[i].step, runs[i].now)
    return outputs  # type: ignore[return-value]


def simulate_lockstep(policies: Sequence[Policy], runs: Sequence[LogReplay], network_batch: int = 0) -> list[Rollout]:
    """Step every run to its end, all together; the rollouts in the order of `runs`."""
    while True:
        going = [i for i, r in enumerate(runs) if not r.done]
        if not going:
            return [r.rollout(p.name) for p, r in zip(policies, runs)]
        outputs = plan_together([policies[i] for i in going], [runs[i] for i in going], network_batch)
        for i, out in zip(going, outputs):
            runs[i].advance(out)
