"""The loopback swarm's agents without the runtime: every robot's `AgentCore` in one process, on simulated time.

What this separates: whether a crowd's collisions come from the planning (the cores' decisions, with ideal links
and as much CPU as they need) or from the runtime (steps late on a saturated CPU, message latency, pose age).
Every robot has the config `steinswarm swarm` gives its agent (`agent.launcher.agent_configs`, the fleet as its
neighbours). Per control step of `dt` of simulated time:

1. every core takes its control step and its SVBP iterations (`planner.iterations`), all with the summaries
   delivered at the end of the step before (as if each arrived just before the next step began);
2. the new summaries are delivered as the bridge delivers them: at full rate to the robots whose neighbourhood
   holds the sender, once per `comm.far_period` to the others; the tracked plans once per `comm.plan_period`;
3. the tracker runs its `tracker.rate_hz` ticks: each core's command (acceleration limit and guard included)
   moves its robot exactly (an ideal omni robot), and every tick is checked for contact.

No sockets, no event loop, no missed deadlines; the same seed gives the same run. The comm settings' fault
injection (latency, drops, clock offsets) does not apply here. `benchmarks/ideal_swarm.py` runs it over seeds.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from agent import summary as sm
from agent.config import CommSettings, PlannerSettings, TrackerSettings
from agent.core import AgentCore
from agent.fleet import apply_fleet
from agent.launcher import agent_configs, start_poses, swarm_fleet
from agent.metrics import GOAL_TOLERANCE, ROBOT_RADIUS
from agent.scene import SwarmScene


class IdealSwarm:
    """The cores of a swarm, their true positions `pos` `(R, 2)` and the simulated time `now`."""

    def __init__(
        self,
        scene: SwarmScene,
        seed: int = 0,
        planner: PlannerSettings | None = None,
        comm: CommSettings | None = None,
        tracker: TrackerSettings | None = None,
    ) -> None:
        n = len(scene.starts)
        ports = list(range(20000, 20000 + n))  # never opened: the fleet needs URLs
        fleet = swarm_fleet(scene, ports, start_poses(scene))
        planner = replace(planner or PlannerSettings(), seed=seed)
        self.comm = comm or CommSettings()
        cfgs = agent_configs(scene, ports, "0" * 16, planner, self.comm)
        cfgs = [apply_fleet(replace(c, autostart=True), fleet) for c in cfgs]
        if tracker is not None:
            cfgs = [replace(c, tracker=tracker) for c in cfgs]
        self.cores = [AgentCore(c) for c in cfgs]
        self.links = [{ln.id: ln for ln in core.links} for core in self.cores]  # receiver: sender id -> link
        self.pos = np.array(scene.starts, dtype=np.float64)  # R 2
        self.goals = np.array(scene.goals, dtype=np.float64)  # R 2
        self.now = 0.0
        self._last_far = np.full((n, n), -math.inf)  # receiver, sender: the last throttled summary
        self._last_plan = -math.inf
        self.step_ms: list[float] = []  # CPU per robot and control step

    def deliver(self) -> None:
        """Every core's newest summary to the others (full rate to a neighbourhood, throttled otherwise), and the
        tracked plans when a `plan_period` has passed."""
        n, now, c = len(self.cores), self.now, self.comm
        msgs = [sm.encode(core.summary) for core in self.cores]
        for j, core in enumerate(self.cores):
            for i in range(n):
                if i == j:
                    continue
                if i not in core.near:
                    if now - self._last_far[j, i] < c.far_period - 1e-9:
                        continue
                    self._last_far[j, i] = now
                core.accept(self.links[j][i], msgs[i], now)
        if now - self._last_plan >= c.plan_period - 1e-9:
            self._last_plan = now
            plans = [core.plan_message() for core in self.cores]
            for j, core in enumerate(self.cores):
                for i in range(n):
                    if i != j:
                        core.accept_track(self.links[j][i], plans[i])

    def start(self) -> None:
        """Initialize every planner at its start (`planner.init_iterations` iterations) and deliver."""
        for i, core in enumerate(self.cores):
            core.initialize(self.now, tuple(self.pos[i]))
            for _ in range(max(1, core.mpc_config.init_iterations)):
                core.iterate(self.now, tuple(self.pos[i]))
            core.update_plan()
        self.deliver()

    def step(self) -> np.ndarray:
        """One control step of every robot, the delivery, then the tracker ticks up to the next step; returns the
        positions at the ticks `(ticks, R, 2)`."""
        cores, now = self.cores, self.now
        t = time.perf_counter()
        for i, core in enumerate(cores):
            core.control_step(now, tuple(self.pos[i]))
        for _ in range(cores[0].mpc_config.iterations):
            for i, core in enumerate(cores):
                core.iterate(now, tuple(self.pos[i]))
        for i, core in enumerate(cores):
            core.finish_step(0.0, now, tuple(self.pos[i]))
        self.step_ms.append((time.perf_counter() - t) * 1000 / len(cores))
        self.deliver()
        rate = cores[0].config.tracker.rate_hz
        dt = cores[0].mpc_config.dt
        out = []
        for k in range(round(dt * rate)):
            v = np.zeros_like(self.pos)
            for i, core in enumerate(cores):
                cmd = core.command(now + k / rate, tuple(self.pos[i]))
                if cmd is not None:
                    v[i] = cmd
            self.pos = self.pos + v / rate
            out.append(self.pos)
        self.now = now + dt
        return np.stack(out)


def run_ideal(
    scene: SwarmScene,
    seed: int = 0,
    timeout: float = 60.0,
    planner: PlannerSettings | None = None,
    comm: CommSettings | None = None,
    tracker: TrackerSettings | None = None,
    on_contact: Callable[[float, int, int, IdealSwarm, np.ndarray], None] | None = None,
) -> dict[str, Any]:
    """One run until every robot is within `GOAL_TOLERANCE` of its goal or `timeout` simulated s; the result:
    seed, robots, all_reached, pairs_in_contact [[a, b], ...], collided (robot ids), closest (centre distance,
    m), time_to_goal per robot (None: not reached), last_arrival, step_ms (median CPU per robot and control
    step), guarded (ticks the guard changed a command, all robots). `on_contact(t, a, b, swarm, pos)` is called at
    the onset of each contact (a < b)."""
    swarm = IdealSwarm(scene, seed, planner, comm, tracker)
    n = len(swarm.cores)
    rate = swarm.cores[0].config.tracker.rate_hz
    swarm.start()
    min_sep = np.full((n, n), math.inf)
    contacts: set[tuple[int, int]] = set()
    ttg: list[float | None] = [None] * n
    while swarm.now < timeout:
        t0 = swarm.now
        for k, pos in enumerate(swarm.step()):
            t = t0 + (k + 1) / rate
            d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)  # R R
            d[np.arange(n), np.arange(n)] = math.inf
            min_sep = np.minimum(min_sep, d)
            for a, b in zip(*np.nonzero(np.triu(d < 2 * ROBOT_RADIUS)), strict=True):
                if (int(a), int(b)) not in contacts and on_contact is not None:
                    on_contact(t, int(a), int(b), swarm, pos)
                contacts.add((int(a), int(b)))
            for i in np.flatnonzero(np.linalg.norm(pos - swarm.goals, axis=-1) < GOAL_TOLERANCE):
                if ttg[i] is None:
                    ttg[i] = round(t, 3)
        if np.all(np.linalg.norm(swarm.pos - swarm.goals, axis=-1) < GOAL_TOLERANCE):
            break
    reached = [x for x in ttg if x is not None]
    return {
        "seed": seed,
        "robots": n,
        "all_reached": len(reached) == n,
        "pairs_in_contact": [list(p) for p in sorted(contacts)],
        "collided": sorted({r for p in contacts for r in p}),
        "closest": float(min_sep.min()) if n > 1 else None,
        "time_to_goal": ttg,
        "last_arrival": max(reached, default=None),
        "step_ms": float(np.median(swarm.step_ms)) if swarm.step_ms else None,
        "guarded": sum(core.guarded for core in swarm.cores),
    }
