"""One robot's control step, as the agent runs it: 2 neighbours, 50 particles, horizon 10, one thread.

A control step = warm-start shift + `iterations` x (time-align the neighbours' decoded summaries, build
NeighbourData with the divide-out, `Planner.robot_step`, build and encode the robot's own summary), as
`agent.core.AgentCore` does it. The robots
sit in a crossing configuration so that the collision factor is active (the expensive case).

    PYTHONPATH=. python benchmarks/bench_agent.py [--iterations 3] [--steps 400] [--particles 50] [--backend numba]

`--backend torch` times the readable torch planner (`runtime.mpc_torch`) on the same problem.
"""

from __future__ import annotations

import argparse
import math
import platform
import time

import numpy as np

from agent import summary as sm
from agent.config import AgentConfig, PlannerSettings
from agent.core import mpc_config
from bridge import protocol as bp
from runtime.mpc import BACKENDS, make_planner, warm_up


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--particles", type=int, default=50)
    ap.add_argument("--neighbours", type=int, default=2)
    ap.add_argument("--backend", choices=BACKENDS, default="numba")
    args = ap.parse_args()
    if args.backend == "torch":
        import torch

        torch.set_num_threads(1)
    warm_up()  # compile or load the fused kernels before timing
    cfg = AgentConfig(robot_id=0, planner=PlannerSettings(particles=args.particles, iterations=args.iterations))
    mc = mpc_config(cfg)
    planner = make_planner(mc, backend=args.backend)
    k = args.neighbours
    r = 0.6  # robots close together: every pair within the collision radius at some step
    ang = [math.pi / 2 + 2 * math.pi * i / (k + 1) for i in range(k + 1)]
    starts = np.array([[r * math.cos(a), r * math.sin(a)] for a in ang])
    goals = -starts
    gen = np.random.default_rng(0)
    swarm = planner.init(starts, goals, gen)  # the neighbours' beliefs come from a centralized state
    for _ in range(15):
        swarm, _ = planner.swarm_step(swarm)
    n = args.particles
    msgs = []
    for t in range(1, k + 1):
        others = [j for j in range(k + 1) if j != t]
        s = sm.BeliefSummary(
            t,
            1,
            0.0,
            mc.dt,
            swarm.pos[t].reshape(n, -1, 2),
            swarm.log_phi[t],
            swarm.log_in[t, others],
            np.array(others),
        )
        msgs.append(bp.decode(bp.encode({"op": "publish", "topic": "belief", "msg": sm.encode(s)}))["msg"])
    summaries = [sm.decode(m, n) for m in msgs]
    state = planner.init(starts[:1], goals[:1], gen, neighbour_slots=0)
    times = []
    t_now = 0.0
    for step in range(args.steps + 20):
        t0 = time.perf_counter()
        state = planner.shift(state, starts[:1], steps=1)
        t_now += mc.dt * 0.1  # neighbours' summaries a little older each step: alignment interpolates
        for _ in range(args.iterations):
            nd = sm.neighbour_data(0, summaries, t_now, mc.dt, mc.horizon)
            state, _ = planner.robot_step(state, nd)
            summ = planner.summary(state)
            own = sm.BeliefSummary(
                0,
                step,
                t_now,
                mc.dt,
                summ.positions,
                summ.log_unary,
                summ.log_in[0:k],
                np.arange(1, k + 1),
            )
            bp.encode({"op": "publish", "topic": "belief", "msg": sm.encode(own)})
        if step >= 20:
            times.append((time.perf_counter() - t0) * 1000)
        if step % 50 == 0:
            t_now = 0.0
    t = np.array(times)
    print(f"machine: {platform.processor() or platform.machine()}, planner backend {args.backend}, 1 thread")
    print(
        f"control step ({args.iterations} iterations, {k} neighbours, {n} particles, horizon {mc.horizon}): "
        f"median {np.median(t):.2f} ms, p90 {np.percentile(t, 90):.2f} ms, p99 {np.percentile(t, 99):.2f} ms "
        f"over {len(t)} steps; per iteration {np.median(t) / args.iterations:.2f} ms"
    )


if __name__ == "__main__":
    main()
