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

A control step runs at the first tracker tick at or after it is due (every `dt`), as an agent's timers on the
tracker's grid do (at 12 Hz, the default, every third tick; at 10 Hz 0.3 s and 0.2 s apart in turn). With
`phases`, each robot instead takes its control steps at its own phase, a whole number of tracker ticks into the
step (drawn from the seed), as the agents of a loopback swarm do (each starts its loop when its process is up): a
summary is then delivered at the end of the tick its sender stepped in, or `latency` ticks later, and the robots
stepping later in the same `dt` plan with it. With `resubscribe`, a change of a robot's neighbourhood
reaches the senders that many ticks later (a re-subscription's trip to their bridges): until then they deliver
at the old rate. With `stall = (p, n)`, each robot's process stalls at each tick with probability p for n ticks,
as an agent's does on a CPU its swarm overloads: its tracker does not run, and a control step due meanwhile is
taken when it wakes. Its robot moves as the agent's in-process world moves it (`sim_hw.world.World.run`): a stall
of at most `COAST_TICKS` is caught up, the robot driving through it on the latched command; in a longer one the
world drops the ticks it could not run, and the robot stands.

With `board_hz`, each robot is instead the loopback swarm's simulated MBot (`sim_hw.mbot.SimMBot`, 25 Hz): its
world ticks at its own times (a phase drawn from the seed), each moving the robot over the tick that just ended by
the command its board latched before the tick came due, so a command acts from the world tick before it.
The tracker and the control step then see the robot's pose as the agent does (`hw.robot.MBotInterface.pose_now`):
the latest pose sample received (SLAM at `slam_hz`, 10 Hz on the MBot, or every board tick with 0) carried
forward by the latest measured velocity over its age, at most `robot.pose_extrapolation`. A sample is received
after the board tick that made it: at the next tracker tick, or with `grid` (the agents' timers on the tracker's
grid, `comm.coalesce_timers`) at the tick after the grid point the board tick ran at.

No sockets, no event loop, no missed deadlines; the same seed gives the same run. The comm settings' fault
injection (latency, drops, clock offsets) does not apply here. `benchmarks/ideal_swarm.py` runs it over seeds.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from agent import summary as sm
from agent.config import CommSettings, PlannerSettings, TrackerSettings
from agent.core import AgentCore
from agent.fleet import apply_fleet
from agent.launcher import agent_configs, start_poses, swarm_fleet
from agent.metrics import GOAL_TOLERANCE, ROBOT_RADIUS
from agent.scene import SwarmScene

_EPS = 1e-9  # s: times this close are the same instant
COAST_TICKS = 4  # the longest stall (tracker ticks) that `World.run` catches up: 5 world ticks of 40 ms


@dataclass(frozen=True)
class Timing:
    """What of the loopback swarm's timing `IdealSwarm` models (the module docstring); the defaults: none of it."""

    phases: bool = False  # each robot takes its control steps at a phase of its own
    latency: int = 0  # tracker ticks a summary takes to arrive
    resubscribe: int = 0  # tracker ticks before a neighbourhood change reaches the senders
    stall: tuple[float, int] = (0.0, 0)  # (probability per tick, ticks) a robot's process stalls
    coast: int = COAST_TICKS  # the longest stall (ticks) driven through on the latched command
    board_hz: float = 0.0  # the simulated MBot's world ticks; 0: an ideal robot moved exactly by each command
    slam_hz: float = 0.0  # the pose samples with a board: SLAM at this rate; 0: every board tick
    grid: bool = False  # with a board: the agents' timers on the tracker's grid

    def __post_init__(self) -> None:
        p, n = self.stall
        if not (0 <= p <= 1 and n >= 0 and n == int(n)):
            raise ValueError(f"stall must be (probability per tick in [0, 1], whole ticks >= 0), got {self.stall}")
        if min(self.latency, self.resubscribe, self.coast) < 0:
            raise ValueError(
                "latency and resubscribe, and coast, must be whole numbers of ticks >= 0, got "
                f"{self.latency}, {self.resubscribe}, {self.coast}"
            )
        without_board = (self.slam_hz or self.grid) and not self.board_hz
        if not (self.board_hz >= 0 and 0 <= self.slam_hz <= self.board_hz) or without_board:
            raise ValueError(
                "board_hz must be >= 0 and slam_hz in [0, board_hz], and slam_hz and grid need a board "
                f"(board_hz > 0); got board_hz {self.board_hz}, slam_hz {self.slam_hz}, grid {self.grid}"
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
        timing: Timing = Timing(),
    ) -> None:
        n = len(scene.starts)
        ports = list(range(20000, 20000 + n))  # never opened: the fleet needs URLs
        fleet = swarm_fleet(scene, ports, start_poses(scene))
        planner = replace(planner or PlannerSettings(), seed=seed)
        self.comm = comm or CommSettings()
        cfgs = agent_configs(scene, ports, "0" * 16, planner, self.comm, tracker=tracker)
        cfgs = [apply_fleet(replace(c, autostart=True), fleet) for c in cfgs]
        self.cores = [AgentCore(c) for c in cfgs]
        self.links = [{ln.id: ln for ln in core.links} for core in self.cores]  # receiver: sender id -> link
        self.pos = np.array(scene.starts, dtype=np.float64)  # R 2
        self.goals = np.array(scene.goals, dtype=np.float64)  # R 2
        self.now = 0.0
        self._last_far = np.full((n, n), -math.inf)  # receiver, sender: the last throttled summary
        self._last_plan = -math.inf
        self.step_ms: list[float] = []  # CPU per robot and control step
        self.plan_gap: list[np.ndarray] = []  # per robot and control step (T+1,): |tracked plan - particle mean|
        self.sizes: list[np.ndarray] = []  # per control step (R,): each robot's neighbourhood size after it
        c0 = self.cores[0]
        self.rate = c0.config.tracker.rate_hz
        self.dt = c0.mpc_config.dt  # s between a robot's control steps
        self.ticks = max(1, math.ceil(self.dt * self.rate - 1e-9))  # tracker ticks per `step()`
        rng = np.random.default_rng([seed, 1])
        self.phase = rng.integers(0, self.ticks, n) if timing.phases else np.zeros(n, dtype=np.int64)  # R
        self._due = self.phase / self.rate  # R: when each robot's next control step is due (s)
        self.latency, self.resubscribe = timing.latency, timing.resubscribe
        self._tick = 0
        self._queue: list[tuple[int, list[int]]] = []  # (tick due, senders) of summaries on their way
        # each core's neighbourhood as its senders know it: `resubscribe` ticks after it changed
        self._near_log: deque[list[frozenset[int]]] = deque(maxlen=timing.resubscribe + 1)
        self.stall, self.coast = (float(timing.stall[0]), int(timing.stall[1])), timing.coast
        self._stall_rng = np.random.default_rng([seed, 2])
        self._stalled = np.full((n, 2), -1, dtype=np.int64)  # R: (first tick, end tick) of the last stall
        self._pending = np.zeros(n, dtype=bool)  # a control step came due while stalled
        self._latched = np.zeros((n, 2))  # R 2: the last command each robot's board got
        self.stalls = 0
        self._board = None  # an ideal robot, or the simulated MBots:
        if timing.board_hz:
            rng = np.random.default_rng([seed, 3])
            self._board = Boards(self.pos, timing, self.rate, c0.config.pose_extrapolation, rng)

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
            n = max(1, core.mpc_config.init_iterations)
            for k in range(n):
                core.iterate(self.now, tuple(self.pos[i]), summarize=k == n - 1)
            core.update_plan()
        self.deliver()

    def step(self) -> tuple[np.ndarray, np.ndarray]:
        """One control step's worth of tracker ticks (`dt`, rounded up to whole ticks): at each tick the robots
        whose control step is due (at their phase, every `dt`) take it and their SVBP iterations, their summaries
        go out (now, or `latency` ticks later), and every robot moves by its tracker's command. Returns the times
        `(ticks,)` and the true positions then `(ticks, R, 2)`: an ideal robot's after each tick's move, a
        board's at each tick (its next move depends on the next command)."""
        cores, rate, board = self.cores, self.rate, self._board
        out, times = [], []
        for _ in range(self.ticks):
            self.now = self._tick / rate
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
            seen = self.pos if board is None else board.poses(self.now)  # R 2: where each agent sees its robot
            step_due = self._due <= self.now + 1e-9  # R
            self._due[step_due] += self.dt
            self._pending |= stalled & step_due
            stepping = [i for i in range(len(cores)) if not stalled[i] and (step_due[i] or self._pending[i])]
            self._pending[stepping] = False
            if stepping:
                self._control_step(stepping, seen)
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
                cmd = core.command(self.now, tuple(seen[i]))
                if cmd is not None:
                    v[i] = cmd
            self._latched = np.where(stalled[:, None], self._latched, v)
            if board is None:
                self.pos = self.pos + v / rate
                times.append(self.now + 1 / rate)
            else:
                self.pos = board.truth(v, self.now)
                board.advance(v, self.now, np.where(stalled, self._stalled[:, 1] / rate, -math.inf))
                times.append(self.now)
            out.append(self.pos)
            self._tick += 1
        self.now = self._tick / rate
        self.sizes.append(np.array([len(core.near) for core in cores]))
        return np.array(times), np.stack(out)

    def _control_step(self, robots: list[int], seen: np.ndarray) -> None:
        """The control step of `robots` at `now` from the positions `seen` `(R, 2)`: each shifts, iterates
        `planner.iterations` times with the summaries delivered so far, and takes its new plan."""
        cores, now = self.cores, self.now
        t = time.perf_counter()
        for i in robots:
            cores[i].control_step(now, tuple(seen[i]))
        n = cores[0].mpc_config.iterations
        for k in range(n):
            for i in robots:  # the summary of the step's last iteration is the one published
                cores[i].iterate(now, tuple(seen[i]), summarize=k == n - 1)
        for i in robots:
            cores[i].finish_step(0.0, now, tuple(seen[i]))
        self.step_ms.append((time.perf_counter() - t) * 1000 / len(robots))
        for i in robots:  # how far the tracked plan is from the particles' mean (what a receiver without it takes)
            self.plan_gap.append(np.sqrt(((cores[i].plan[0] - cores[i].summary.mean_path) ** 2).sum(-1)))


class Boards:
    """The simulated MBots of an `IdealSwarm` with `Timing.board_hz`: each robot's world ticks, its true position
    and the pose its agent sees (the module docstring). Times are the swarm's simulated s."""

    def __init__(self, starts: np.ndarray, timing: Timing, rate: float, extrapolation: float, rng) -> None:
        n = len(starts)
        self.period, self.tick = 1.0 / timing.board_hz, 1.0 / rate
        self.slam = 1.0 / timing.slam_hz if timing.slam_hz else 0.0
        self.grid = self.tick if timing.grid else 0.0
        self.extrapolation = extrapolation
        self.next = (1.0 - rng.random(n)) * self.period  # R: each world's next tick, the first in (0, period]
        self.next_slam = self.next - self.period  # R: SLAM at the first tick at or after this (world t = 0)
        self.wpos = np.array(starts, dtype=np.float64)  # R 2: the position at the last world tick
        self.last = np.zeros(n)  # R: that tick's time
        # R: (time received, position) of the pose samples and (time received, velocity) of the measured ones,
        # oldest first; the first is always already received
        self.samples = [deque([(-math.inf, self.wpos[i].copy())]) for i in range(n)]
        self.velocities = [deque([(-math.inf, np.zeros(2))]) for i in range(n)]

    def poses(self, t: float) -> np.ndarray:
        """`(R, 2)`: each agent's pose at `t`: its latest pose sample received before `t`, carried forward by its
        latest measured velocity over the sample's age, at most `extrapolation` s."""
        out = np.empty_like(self.wpos)
        for i, (samples, velocities) in enumerate(zip(self.samples, self.velocities, strict=True)):
            for q in (samples, velocities):
                while len(q) > 1 and q[1][0] < t - _EPS:
                    q.popleft()
            received, p = samples[0]
            out[i] = p + min(t - received, self.extrapolation) * velocities[0][1]
        return out

    def truth(self, v: np.ndarray, t: float) -> np.ndarray:
        """`(R, 2)`: the true positions at `t`, a tracker tick, where the robots' commands are `v` `(R, 2)`: each
        world's next tick moves its robot by what its board has latched then, the command of the latest tracker
        tick before it."""
        return self.wpos + v * (t - self.last)[:, None]

    def advance(self, v: np.ndarray, t: float, hold: np.ndarray) -> None:
        """Run the world ticks due in (t, t + tracker tick] with the commands `v` `(R, 2)` of the tracker tick at
        `t`, and record their samples: received at the tracker tick after the tick ran (at its grid point with
        `grid`), not before `hold` `(R,)` (the end of a robot's stall)."""
        end = t + self.tick + _EPS
        for i in range(len(v)):
            while self.next[i] <= end:
                w = self.next[i]
                self.wpos[i] += v[i] * (w - self.last[i])
                self.last[i], self.next[i] = w, w + self.period
                received = max(math.ceil(w / self.grid - _EPS) * self.grid if self.grid else w, hold[i])
                self.velocities[i].append((received, v[i].copy()))
                if not self.slam or w + _EPS >= self.next_slam[i]:
                    self.next_slam[i] += self.slam
                    self.samples[i].append((received, self.wpos[i].copy()))


def run_ideal(
    scene: SwarmScene,
    seed: int = 0,
    timeout: float = 60.0,
    planner: PlannerSettings | None = None,
    comm: CommSettings | None = None,
    tracker: TrackerSettings | None = None,
    on_contact: Callable[[float, int, int, IdealSwarm, np.ndarray], None] | None = None,
    timing: Timing = Timing(),
) -> dict[str, Any]:
    """One run until every robot is within `GOAL_TOLERANCE` of its goal or `timeout` simulated s; the result:
    seed, robots, all_reached, pairs_in_contact [[a, b], ...], collided (robot ids), closest (centre distance,
    m), time_to_goal per robot (None: not reached), last_arrival, step_ms (median CPU per robot and control
    step), guarded (ticks the guard changed a command, all robots), stalls (with `stall`: how many began),
    plan_gap (how far the robots' tracked plans lie from their particles' mean, 1, 2 and 4 steps ahead:
    median, 90th and 99th percentile and max, m), neighbourhood (its size: the mean over robots and control steps,
    the most), changes (neighbourhood changes per robot and s).
    `on_contact(t, a, b, swarm, pos)` is called at the onset of each contact (a < b)."""
    swarm = IdealSwarm(scene, seed, planner, comm, tracker, timing)
    n = len(swarm.cores)
    swarm.start()
    min_sep = np.full((n, n), math.inf)
    contacts: set[tuple[int, int]] = set()
    ttg: list[float | None] = [None] * n
    while swarm.now < timeout:
        for t, pos in zip(*swarm.step(), strict=True):
            d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)  # R R
            d[np.arange(n), np.arange(n)] = math.inf
            min_sep = np.minimum(min_sep, d)
            for a, b in zip(*np.nonzero(np.triu(d < 2 * ROBOT_RADIUS)), strict=True):
                if (int(a), int(b)) not in contacts and on_contact is not None:
                    on_contact(t, int(a), int(b), swarm, pos)
                contacts.add((int(a), int(b)))
            for i in np.flatnonzero(np.linalg.norm(pos - swarm.goals, axis=-1) < GOAL_TOLERANCE):
                if ttg[i] is None:
                    ttg[i] = round(float(t), 3)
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
        # m between each robot's tracked plan and its particles' mean 1, 2 and 4 steps ahead: median, 90th and 99th
        # percentile, max over the robots' control steps
        "plan_gap": {
            k: np.percentile(np.array(swarm.plan_gap)[:, k], [50, 90, 99, 100]).round(4).tolist() for k in (1, 2, 4)
        },
        # robots in a neighbourhood: the mean over robots and control steps, and the most any robot had
        "neighbourhood": [float(np.mean(swarm.sizes)), int(np.max(swarm.sizes))] if swarm.sizes else None,
        # neighbourhood changes (a robot joined or left one) per robot and simulated s
        "changes": sum(ln.joined + ln.left for core in swarm.cores for ln in core.links) / n / swarm.now,
    }
