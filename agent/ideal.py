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

With `phases`, each robot instead takes its control steps at its own phase, a whole number of tracker ticks
into the step (drawn from the seed), as the agents of a loopback swarm do (each starts its loop when its process
is up): a summary is then delivered at the end of the tick its sender stepped in, or `latency` ticks later, and
the robots stepping later in the same `dt` plan with it. With `resubscribe`, a change of a robot's neighbourhood
reaches the senders that many ticks later (a re-subscription's trip to their bridges): until then they deliver
at the old rate. With `stall = (p, n)`, each robot's process stalls at each tick with probability p for n ticks,
as an agent's does on a CPU its swarm overloads: its tracker does not run, and a control step due meanwhile is
taken when it wakes. Its robot moves as the agent's in-process world moves it (`sim_hw.world.World.run`): a stall
of at most `COAST_TICKS` is caught up, the robot driving through it on the latched command; in a longer one the
world drops the ticks it could not run, and the robot stands.

No sockets, no event loop, no missed deadlines; the same seed gives the same run. The comm settings' fault
injection (latency, drops, clock offsets) does not apply here. `benchmarks/ideal_swarm.py` runs it over seeds.
"""

from __future__ import annotations

import math
import time
from collections import deque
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

COAST_TICKS = 4  # the longest stall (tracker ticks) that `World.run` catches up: 5 world ticks of 40 ms


def check_timing(latency: int, resubscribe: int, stall: tuple[float, int], coast: int) -> None:
    """ValueError naming what was expected unless the timing options of `IdealSwarm` are valid."""
    if not (0 <= stall[0] <= 1 and stall[1] >= 0 and stall[1] == int(stall[1])):
        raise ValueError(f"stall must be (probability per tick in [0, 1], whole ticks >= 0), got {stall}")
    if min(latency, resubscribe, coast) < 0:
        raise ValueError(
            "latency and resubscribe, and coast, must be whole numbers of ticks >= 0, got "
            f"{latency}, {resubscribe}, {coast}"
        )


class IdealSwarm:
    """The cores of a swarm, their true positions `pos` `(R, 2)` and the simulated time `now`."""

    def __init__(
        self,
        scene: SwarmScene,
        seed: int = 0,
        planner: PlannerSettings | None = None,
        comm: CommSettings | None = None,
        tracker: TrackerSettings | None = None,
        phases: bool = False,
        latency: int = 0,
        resubscribe: int = 0,
        stall: tuple[float, int] = (0.0, 0),
        coast: int = COAST_TICKS,
    ) -> None:
        check_timing(latency, resubscribe, stall, coast)
        stall = (float(stall[0]), int(stall[1]))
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
        c0 = self.cores[0]
        self.rate = c0.config.tracker.rate_hz
        self.ticks = max(1, round(c0.mpc_config.dt * self.rate))  # tracker ticks per control step
        rng = np.random.default_rng([seed, 1])
        self.phase = rng.integers(0, self.ticks, n) if phases else np.zeros(n, dtype=np.int64)  # R: tick of step
        self.latency, self.resubscribe = latency, resubscribe
        self._tick = 0
        self._queue: list[tuple[int, list[int]]] = []  # (tick due, senders) of summaries on their way
        # each core's neighbourhood as its senders know it: `resubscribe` ticks after it changed
        self._near_log: deque[list[frozenset[int]]] = deque(maxlen=resubscribe + 1)
        self.stall, self.coast = stall, coast
        self._stall_rng = np.random.default_rng([seed, 2])
        self._stalled = np.full((n, 2), -1, dtype=np.int64)  # R: (first tick, end tick) of the last stall
        self._pending = np.zeros(n, dtype=bool)  # a control step came due while stalled
        self._latched = np.zeros((n, 2))  # R 2: the last command each robot's board got
        self.stalls = 0

    def last_stall(self, robot: int) -> tuple[float, float] | None:
        """Robot `robot`'s last stall as (s since it began, its length in s), or None if it never stalled."""
        first, end = self._stalled[robot].tolist()
        return None if first < 0 else ((self._tick - first) / self.rate, (end - first) / self.rate)

    def deliver(self, senders: list[int] | None = None) -> None:
        """The newest summary of each of `senders` (default: every core) to the others (full rate to a
        neighbourhood, throttled otherwise), and the tracked plans when a `plan_period` has passed."""
        n, now, c = len(self.cores), self.now, self.comm
        senders = list(range(n)) if senders is None else senders
        msgs = {i: sm.encode(self.cores[i].summary) for i in senders}
        nears = self._near_log[0] if self.resubscribe and self._near_log else [core.near for core in self.cores]
        for j, core in enumerate(self.cores):
            for i in senders:
                if i == j:
                    continue
                if i not in nears[j]:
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
        """One control step's worth of tracker ticks (`dt`): at each tick the robots whose phase it is take their
        control step and SVBP iterations, their summaries go out (now, or `latency` ticks later), and every robot
        moves by its tracker's command. Returns the positions at the ticks `(ticks, R, 2)`."""
        cores, rate, out = self.cores, self.rate, []
        for _ in range(self.ticks):
            k, self.now = self._tick % self.ticks, self._tick / rate
            due = [d for d in self._queue if d[0] <= self._tick]
            self._queue = [d for d in self._queue if d[0] > self._tick]
            self._near_log.append([core.near for core in cores])
            for _, senders in due:
                self.deliver(senders)
            p, length = self.stall
            if p > 0 and length > 0:
                start = (self._stalled[:, 1] <= self._tick) & (self._stall_rng.random(len(cores)) < p)
                self._stalled[start] = (self._tick, self._tick + length)
                self.stalls += int(start.sum())
            stalled = self._stalled[:, 1] > self._tick  # R
            self._pending |= stalled & (self.phase == k)
            stepping = [i for i in range(len(cores)) if not stalled[i] and (self.phase[i] == k or self._pending[i])]
            self._pending[stepping] = False
            if stepping:
                self._control_step(stepping)
                if self.latency:
                    self._queue.append((self._tick + self.latency, stepping))
                else:
                    self.deliver(stepping)
            v = np.zeros_like(self.pos)
            for i, core in enumerate(cores):
                if stalled[i]:  # caught up on the latched command, or dropped: the robot stands
                    if self._stalled[i, 1] - self._stalled[i, 0] <= self.coast:
                        v[i] = self._latched[i]
                    continue
                cmd = core.command(self.now, tuple(self.pos[i]))
                if cmd is not None:
                    v[i] = cmd
            self._latched = np.where(stalled[:, None], self._latched, v)
            self.pos = self.pos + v / rate
            out.append(self.pos)
            self._tick += 1
        self.now = self._tick / rate
        return np.stack(out)

    def _control_step(self, robots: list[int]) -> None:
        """The control step of `robots` at `now`: each shifts, iterates `planner.iterations` times with the
        summaries delivered so far, and takes its new plan."""
        cores, now = self.cores, self.now
        t = time.perf_counter()
        for i in robots:
            cores[i].control_step(now, tuple(self.pos[i]))
        for _ in range(cores[0].mpc_config.iterations):
            for i in robots:
                cores[i].iterate(now, tuple(self.pos[i]))
        for i in robots:
            cores[i].finish_step(0.0, now, tuple(self.pos[i]))
        self.step_ms.append((time.perf_counter() - t) * 1000 / len(robots))


def run_ideal(
    scene: SwarmScene,
    seed: int = 0,
    timeout: float = 60.0,
    planner: PlannerSettings | None = None,
    comm: CommSettings | None = None,
    tracker: TrackerSettings | None = None,
    on_contact: Callable[[float, int, int, IdealSwarm, np.ndarray], None] | None = None,
    phases: bool = False,
    latency: int = 0,
    resubscribe: int = 0,
    stall: tuple[float, int] = (0.0, 0),
    coast: int = COAST_TICKS,
) -> dict[str, Any]:
    """One run until every robot is within `GOAL_TOLERANCE` of its goal or `timeout` simulated s; the result:
    seed, robots, all_reached, pairs_in_contact [[a, b], ...], collided (robot ids), closest (centre distance,
    m), time_to_goal per robot (None: not reached), last_arrival, step_ms (median CPU per robot and control
    step), guarded (ticks the guard changed a command, all robots), stalls (with `stall`: how many began).
    `on_contact(t, a, b, swarm, pos)` is called at
    the onset of each contact (a < b)."""
    swarm = IdealSwarm(scene, seed, planner, comm, tracker, phases, latency, resubscribe, stall, coast)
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
        "stalls": swarm.stalls,
    }
