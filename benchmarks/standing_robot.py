"""A robot's goal next to a standing robot: how often it arrives, how long it takes, how close it comes.

One agent core (no sockets, no LCM) drives a point robot that follows its tracker's commands at 20 Hz, towards
(2, 0). A neighbour whose connection closed stands still (held as an obstacle, `agent.core.AgentCore.set_lost`).
Cases:
- beyond 0.4: the robot starts 0.45 m past its goal, the standing robot 0.4 m before the goal on the line;
- through D (D = 0.3, 0.4, 1.0): the robot starts at (-2, 0), the standing robot D m before the goal on its line.

    PYTHONPATH=. python benchmarks/standing_robot.py [--seeds 4] [--obstacle-weight W] [--clearance C]
        [--obstacle-swirl RAD] [--obstacle-power P] [--timeout 15]

Prints, per case: arrived (mode "arrived" within --timeout), arrival times, closest centre distance to the
standing robot (contact: 2 x 0.1025 m).
"""

from __future__ import annotations

import argparse
import math

import numpy as np

import agent.core
from agent import summary as sm
from agent.config import AgentConfig, CommSettings, Neighbour, PlannerSettings
from agent.core import AgentCore

GOAL = (2.0, 0.0)
CASES = {  # name: (robot start, standing robot)
    "beyond 0.4": ((2.45, 0.05), (1.6, 0.0)),
    "through 0.3": ((-2.0, 0.0), (1.7, 0.0)),
    "through 0.4": ((-2.0, 0.0), (1.6, 0.0)),
    "through 1.0": ((-2.0, 0.0), (1.0, 0.0)),
}


def run(seed: int, start, standing, timeout: float, planner: dict) -> tuple[float, float, float]:
    """(arrival time or inf, closest centre distance to the standing robot, the robot's y as it passed the
    standing robot's x, or nan)."""
    cfg = AgentConfig(
        robot_id=0,
        goal=GOAL,
        neighbours=(Neighbour(1, "ws://127.0.0.1:1"),),
        planner=PlannerSettings(seed=seed, **planner),
        comm=CommSettings(require_neighbours=False),
    )
    core = AgentCore(cfg)
    n, t, dt, sub = cfg.planner.particles, cfg.planner.horizon, cfg.planner.dt, 5
    at = np.asarray(standing, float)
    still = np.zeros((n, t + 1, 2), np.float32) + at.astype(np.float32)
    s = sm.BeliefSummary(1, 1, 0.0, dt, still, np.zeros(n, np.float32), np.zeros((0, n), np.float32), np.zeros(0))
    core.accept(core.links[0], sm.encode(s), 0.0)
    core.set_lost(core.links[0], True, 0.0)
    pos, now, closest, side = np.array(start, float), 0.0, math.inf, math.nan
    core.initialize(now, tuple(pos))
    for _ in range(cfg.planner.init_iterations):
        core.iterate(now, tuple(pos))
    core.update_plan()
    while now < timeout:
        core.control_step(now, tuple(pos))
        for _ in range(cfg.planner.iterations):
            core.iterate(now, tuple(pos))
        core.finish_step(1.0, now, tuple(pos))
        for k in range(sub):
            v = core.command(now + k * dt / sub, tuple(pos))
            was, pos = pos, pos + (0 if v is None else np.asarray(v) * dt / sub)
            closest = min(closest, float(np.hypot(*(pos - at))))
            if was[0] < at[0] <= pos[0] and math.isnan(side):
                side = float(pos[1])
        now += dt
        if core.mode == "arrived":
            return now, closest, side
    return math.inf, closest, side


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=4, help="runs per case, seeds 0..S-1 (default 4)")
    ap.add_argument("--obstacle-weight", type=float, help="planner.obstacle_weight (default: the config's)")
    ap.add_argument("--obstacle-swirl", type=float, help="planner.obstacle_swirl (default: the config's)")
    ap.add_argument("--obstacle-power", type=float, help="planner.obstacle_power (default: the config's)")
    ap.add_argument("--clearance", type=float, help="agent.core.HELD_CLEARANCE in m (default: the module's)")
    ap.add_argument("--timeout", type=float, default=15.0, help="s per run (default 15)")
    args = ap.parse_args()
    planner = {k: getattr(args, k) for k in ("obstacle_weight", "obstacle_swirl", "obstacle_power")}
    planner = {k: v for k, v in planner.items() if v is not None}
    if args.clearance is not None:
        agent.core.HELD_CLEARANCE = args.clearance
    print(f"planner {planner or 'defaults'}, held clearance {agent.core.HELD_CLEARANCE} m")
    print("| case | arrived | arrival times [s] | closest [m] |\n|---|---|---|---|")
    for name, (start, standing) in CASES.items():
        res = [run(seed, start, standing, args.timeout, planner) for seed in range(args.seeds)]
        times = ", ".join("-" if math.isinf(a) else f"{a:.1f}" for a, _, _ in res)
        arrived = sum(math.isfinite(a) for a, _, _ in res)
        print(f"| {name} | {arrived}/{len(res)} | {times} | {min(c for _, c, _ in res):.3f} |", flush=True)


if __name__ == "__main__":
    main()
