"""Per-call time of the planner's steps on fixed particles (the wrapper overhead around the fused kernels).

One robot with two neighbours, 50 particles, horizon 10, velocity space; the controls are drawn once from a fixed
seed, so every run (and every version of the planner) times the same arithmetic. Prints the minimum and median of
2000 calls each of `robot_step`, `shift` and `summary`.

    PYTHONPATH=. python benchmarks/bench_planner_calls.py [--backend numba|torch]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from runtime.mpc import BACKENDS, MPCConfig, PlanState, make_planner, warm_up


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--backend", choices=BACKENDS, default="numba")
    ap.add_argument("--calls", type=int, default=2000)
    args = ap.parse_args()
    if args.backend == "torch":
        import torch

        torch.set_num_threads(1)
    warm_up()
    planner = make_planner(MPCConfig(particles=50, horizon=10, dynamics="single", dt=0.25), None, args.backend)
    starts = np.array([[0.0, 0.0], [0.5, 0.2], [0.2, 0.6]])
    goals = np.array([[2.0, 2.0], [-1.0, 0.0], [0.0, -2.0]])
    state = planner.init(starts, goals, np.random.default_rng(0))
    controls = (np.random.default_rng(0).standard_normal((3, 50, 20)) * 0.5).astype(np.float32)
    state = planner.shift(state._replace(controls=controls), state.start, steps=0)
    for _ in range(3):
        state, _ = planner.swarm_step(state)
    nb = planner.neighbour_data(state, 0, [1, 2])
    one = PlanState(*(x[:1] for x in state[:7]), state.log_in[:1, 1:], None)
    calls = {
        "robot_step": lambda: planner.robot_step(one, nb),
        "shift": lambda: planner.shift(one, one.start, steps=1),
        "summary": lambda: planner.summary(one),
    }
    for name, call in calls.items():
        times = []
        for _ in range(args.calls):
            t0 = time.perf_counter()
            call()
            times.append((time.perf_counter() - t0) * 1e6)
        print(f"{args.backend} {name:10s}: min {np.min(times):7.0f} us, median {np.median(times):7.0f} us")


if __name__ == "__main__":
    main()
