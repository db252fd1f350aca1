"""Benchmark: SVBP-MPC time per control step (paper settings: 50 particles, T = 20, 30 iterations, one thread).

Robots start on a circle of radius 4 m and swap to the antipodal points (everyone crosses the centre), around a
rectangle and a circle obstacle; the time of each `SVBPMPC.__call__` is measured over a simulated run, so the
numbers include the dense phase where all particle clouds overlap. Also times the per-robot `robot_step` with two
neighbours (what one agent computes).

    PYTHONPATH=. python benchmarks/bench_plan.py [--robots 3 8] [--steps 40] [--backend numba|torch]
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import time

import numpy as np


def circle_swap(r: int):
    ang = np.arange(r) * 2 * math.pi / r
    starts = np.stack([5 + 4 * np.cos(ang), 5 + 4 * np.sin(ang), 0 * ang, 0 * ang], -1)
    goals = np.stack([5 - 4 * np.cos(ang), 5 - 4 * np.sin(ang)], -1)
    return starts, goals


def bench_swarm(r: int, steps: int, particles: int, iterations: int, backend: str = "numba") -> dict:
    from experiments.planning.sim import step_double_integrator
    from runtime.mpc import SVBPMPC, MPCConfig
    from runtime.problem import Obstacles

    obs = Obstacles.make([((5.0, 7.5), (1.0, 1.0))], [((2.5, 5.0), 0.4)])
    mpc = SVBPMPC(MPCConfig(particles=particles, iterations=iterations), obs, seed=0, backend=backend)
    starts, goals = circle_swap(r)
    mpc.reset(starts, goals)
    x = starts.copy()
    times, slabs = [], []
    for _ in range(steps):
        t0 = time.perf_counter()
        u = mpc(x)
        times.append((time.perf_counter() - t0) * 1e3)
        slabs.append(mpc.last_info["slabs"] / iterations)
        x = step_double_integrator(x, u.astype(np.float64), 0.1)
    return {
        "robots": r,
        "median_ms": statistics.median(times),
        "p90_ms": float(np.percentile(times, 90)),
        "max_ms": max(times),
        "slabs_per_iteration_mean": statistics.mean(slabs),
    }


def bench_robot(particles: int, horizon: int, iterations: int, reps: int = 20, backend: str = "numba") -> dict:
    from runtime.mpc import MPCConfig, make_planner

    planner = make_planner(MPCConfig(particles=particles, horizon=horizon, dynamics="single", dt=0.25), None, backend)
    starts = np.array([[0.0, 0.0], [0.5, 0.2], [0.2, 0.6]])
    goals = np.array([[2.0, 2.0], [-1.0, 0.0], [0.0, -2.0]])
    swarm = planner.init(starts, goals, np.random.default_rng(0))
    for _ in range(3):
        swarm, _ = planner.swarm_step(swarm)
    nb = planner.neighbour_data(swarm, 0, [1, 2])
    one = swarm._replace(
        controls=swarm.controls[:1],
        start=swarm.start[:1],
        goal=swarm.goal[:1],
        pos=swarm.pos[:1],
        vel=swarm.vel[:1],
        log_phi=swarm.log_phi[:1],
        score_phi=swarm.score_phi[:1],
        log_in=swarm.log_in[:1, 1:],
        opt=None,
    )
    times = []
    for _ in range(reps):
        state = one
        t0 = time.perf_counter()
        for _ in range(iterations):
            state, _ = planner.robot_step(state, nb)
        times.append((time.perf_counter() - t0) * 1e3)
    return {"particles": particles, "horizon": horizon, "iterations": iterations, "median_ms": statistics.median(times)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", type=int, nargs="+", default=[3, 8])
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--particles", type=int, default=50)
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--backend", choices=("numba", "torch"), default="numba", help="planner backend (default numba)")
    args = ap.parse_args()
    from runtime.mpc import warm_up

    print(f"kernels ready in {warm_up():.1f} s (numba: compiled on the first run, then loaded from its cache)")
    if args.backend == "torch":
        import torch

        torch.set_num_threads(1)
    print(f"{args.backend} planner, 1 thread, load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    for r in args.robots:
        res = bench_swarm(r, args.steps, args.particles, args.iterations, args.backend)
        print(
            f"swarm  {r:2d} robots: median {res['median_ms']:7.1f} ms, p90 {res['p90_ms']:7.1f} ms, "
            f"max {res['max_ms']:7.1f} ms per control step ({res['slabs_per_iteration_mean']:.1f} slabs/iteration)"
        )
    res = bench_robot(50, 10, 1, backend=args.backend)
    print(f"robot_step, 2 neighbours, 50 particles, T = 10 (velocity space): {res['median_ms']:.2f} ms per iteration")


if __name__ == "__main__":
    main()
