"""The agent's core: what one robot knows and decides, with no I/O (no asyncio, bridge, LCM or clock of its own).

`AgentCore` holds the planner state, the goal, the mode and what is known of each neighbour (`Link`: the newest
valid belief summary, counts, clock offset). Every method takes the time (`now`, this robot's wall clock) and the
pose (x, y) it needs as arguments, so the timing-sensitive logic (staleness, neighbour selection, the warm-start
shift, arrival, tracking) is tested by calling it with chosen times, without sockets or an event loop. The shell,
`agent.agent.Agent`, moves bytes and time: bridge services and topics, neighbour connections and clock
synchronization, the planner and tracker loops, fault injection.

Per control step the shell calls `control_step` (shift to the measured pose), then `iterate` `planner.iterations`
times (each returns the summary to publish), then `finish_step`; between control steps the tracker loop calls
`command`.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from agent import summary as sm
from agent.config import AgentConfig
from agent.controller import Tracker, guard, limit_accel
from agent.errors import AgentError, SummaryError
from agent.metrics import ROBOT_RADIUS
from agent.neighbourhood import changes, select_neighbourhood
from agent.route import Router
from runtime.mpc import MPCConfig, NeighbourData, PlanState, StallWatch, make_planner
from runtime.problem import CostWeights, Obstacles

Point = tuple[float, float]


def mpc_config(cfg: AgentConfig) -> MPCConfig:
    """The planner settings of an agent config, in velocity space as on the real robots (single integrator,
    velocity cost 0: the control is the velocity; the speed and control bounds are the robot's max speed)."""
    p = cfg.planner
    costs = CostWeights(
        goal_running=p.goal_running,
        goal_terminal=p.goal_terminal,
        velocity=0.0,
        control=p.control,
        control_rate=p.control_rate,
        max_speed=cfg.max_speed,
        max_control=cfg.max_speed,
        collision_radius=p.collision_radius,
        obstacle_margin=p.obstacle_margin,
        obstacle_weight=(p.obstacle_weight, p.obstacle_weight * 5 / 6),
        obstacle_power=p.obstacle_power,
        collision_swirl=p.swirl,
        obstacle_swirl=p.obstacle_swirl,
    )
    return MPCConfig(
        particles=p.particles,
        iterations=p.iterations,
        init_iterations=p.init_iterations,
        horizon=p.horizon,
        dt=p.dt,
        dynamics="single",
        step_size=p.lr,
        estimate=p.estimate,
        estimate_bandwidth=p.estimate_bandwidth,
        init_std=p.init_std,
        reseed=p.reseed,
        bandwidth_scale=p.bandwidth_scale,
        stall_bandwidth_scale=p.stall_bandwidth_scale,
        score_clip=p.score_clip,
        score_clip_hold=p.score_clip_hold,
        costs=costs,
    )


HELD_CLEARANCE = 0.15  # m between a held (standing) robot's body and ours where the obstacle cost begins
GOAL_BLOCK_DISTANCE = 2 * ROBOT_RADIUS + HELD_CLEARANCE  # m: a held robot this near a goal may block it
# s a dead agent's robot may drive on after its connection closed: on its latched command until its watchdog
# stops it (0.4 s in the loopback swarm's --watchdog mode; the watchdog's bound is 0.5 s)
HELD_COAST = 0.5
HELD_SPACING = 0.1  # m between the circles along the stretch where a dead robot may stand
# a connection that closed while the robot was still talking (within its next message's due time plus
# HELD_PROMPT s of the newest plan's start: an agent's process dying closes its sockets at once) says when the
# robot was last driven: the stretch then begins HELD_LEAD s before the close (clock offset, the tracker's lag)
# instead of where that plan began, which the robot had left. A close after a silence (power or network lost:
# found by a ping timeout) keeps the whole stretch from the plan's start.
HELD_PROMPT = 0.5  # s
HELD_LEAD = 0.1  # s
# making way (`planner.make_way`, `AgentCore.update_make_way`): a robot parked at its goal steps
# MAKE_WAY_STEP aside, away from a stalled neighbour whose position lies within MAKE_WAY_RANGE of that goal, and
# returns MAKE_WAY_HOLD s after the last summary of a stalled neighbour near it (the passing one has moved on), or
# after MAKE_WAY_MAX s aside (the stalled one found no way through)
MAKE_WAY_RANGE = 1.5  # m
MAKE_WAY_STEP = 0.4  # m: below the stall test's distance (0.5 m), so a robot aside never counts as stalled itself
MAKE_WAY_HOLD = 3.0  # s
MAKE_WAY_MAX = 15.0  # s
# the route round obstacles (`agent.route`): cells whose centre comes within this of an obstacle (a held robot's
# circle: 0.1 m is touching) are blocked; the waypoint lies at most ROUTE_REACH of the horizon's reach ahead
ROUTE_CLEARANCE = ROBOT_RADIUS + 0.05
ROUTE_REACH = 0.8
# m: a neighbour whose plan spans less over its horizon (about 0.1 m/s) stands or creeps, and the route goes
# round it too, at ROUTE_NEIGHBOUR of the collision factor's radius (where the two robots' repulsion is strong)
ROUTE_STANDING = 0.3
ROUTE_NEIGHBOUR = 0.8
# s a starting robot (a restarted one above all) stands at most while a neighbour still holds it as standing (the
# `held` ids of its summaries and `plan` messages): that neighbour avoids it only where it died. Bounded, for a
# neighbour that never lets go (one running other software, or one that cannot reach it).
JOIN_TIMEOUT = 3.0
# control steps after which a neighbourhood robot's summary is late (one comes every step; 1.5 leaves room for the
# sender's phase and the bridge's latency): until a newer one comes, the guard also brakes for the states its plan
# passed since it began (`AgentCore.update_neighbourhood`), where it stands if its process stalled; not while this
# robot hears nobody at all within that time (then it is the one cut off)
LATE_SUMMARY = 1.5


@dataclass
class Link:
    """What this robot knows about one neighbour (its connection is the shell's)."""

    id: int
    url: str
    latest: sm.BeliefSummary | None = None
    track: sm.Track | None = None  # its newest tracked plan (`plan` topic, every `comm.plan_period`)
    received_at: float = -math.inf  # our clock
    received: int = 0
    invalid: int = 0
    injected_drops: int = 0
    last_error: str | None = None
    offset: float = 0.0  # s, neighbour clock - our clock
    rtt: float | None = None
    sync_samples: deque = field(default_factory=lambda: deque(maxlen=8))
    used: bool = False
    near: bool = False  # in this robot's neighbourhood (full-rate summaries); else the throttled view
    distance: float | None = None  # m, closest approach of its plan to ours over the horizon (last update)
    joined: int = 0  # times it entered the neighbourhood
    left: int = 0  # times it left
    expected: bool = False  # listed by the config or the fleet file (not discovered): comm.require_neighbours
    lost: bool = False  # its connection closed (`AgentCore.set_lost`): under stale_policy "hold", held at once
    lost_at: float = math.inf  # our clock: when its connection was found closed
    near_since: float = -math.inf  # our clock: when it last joined the neighbourhood

    def newest(self) -> sm.BeliefSummary | sm.Track | None:
        """Its newer message that says where it goes: the last summary, or the tracked plan when that began later
        (a far robot's plans come every `comm.plan_period`, its summaries every `comm.far_period`)."""
        s, tr = self.latest, self.track
        return tr if s is None or (tr is not None and tr.t0 > s.t0) else s

    def add_clock_sample(self, rtt: float, offset: float) -> None:
        """One `time` call: round trip and offset estimate; the lowest-RTT sample of the last 8 is kept, since it
        bounds the offset most tightly."""
        self.sync_samples.append((rtt, offset))
        self.rtt, self.offset = min(self.sync_samples)


class Others(NamedTuple):
    """Where the other robots are, from one neighbourhood update (`AgentCore.update_neighbourhood`), for the
    tracker's guard: the moving ones' plans on our grid `t0 + k dt` and the points where robots stand."""

    t0: float  # our clock: the grid's first time
    paths: np.ndarray  # L T+1 2: the moving robots' plans (`BeliefSummary.path`)
    still: np.ndarray  # S 2: held robots' places, where moving ones began their last control step, the states a
    # late one's plan passed since (`LATE_SUMMARY`)


class CommandStats:
    """RMS acceleration and jerk of the velocity commands: finite differences of consecutive commands over the
    tracker's period (the motors get one command per tick; the loop's timing jitter is left out), counted while
    the robot is commanded to move: how smooth what the motors are asked to do is."""

    def __init__(self, period: float) -> None:
        self.period = period
        self.last: tuple[np.ndarray, np.ndarray | None] | None = None  # (v, a)
        self.sum_a2 = self.sum_j2 = 0.0
        self.n_a = self.n_j = 0

    def add(self, v: np.ndarray) -> None:
        dt = self.period
        if self.last is not None:
            v0, a0 = self.last
            a = (v - v0) / dt
            if np.any(v) or np.any(v0):
                self.sum_a2 += float(a @ a)
                self.n_a += 1
                if a0 is not None:
                    j = (a - a0) / dt
                    self.sum_j2 += float(j @ j)
                    self.n_j += 1
            self.last = (v, a)
        else:
            self.last = (v, None)

    def report(self) -> dict[str, float | None]:
        rms = lambda s, n: math.sqrt(s / n) if n else None  # noqa: E731
        return {"command_accel_rms": rms(self.sum_a2, self.n_a), "command_jerk_rms": rms(self.sum_j2, self.n_j)}


class AgentCore:
    """One robot's planning and decisions. Pure apart from the random generator it owns."""

    def __init__(self, config: AgentConfig) -> None:
        self.config = config
        self.mpc_config = mpc_config(config)
        self.obstacles = Obstacles.from_specs(config.obstacles)  # the config's (the arena's)
        self.planner = make_planner(self.mpc_config, self.obstacles, config.planner.backend)
        self._held: list[tuple[tuple[float, float], float]] = []  # held robots the planner avoids as obstacles
        self._others: Others | None = None  # where the other robots are, for the tracker's guard
        self.guarded = 0
        self._last_command: tuple[float, np.ndarray] = (-math.inf, np.zeros(2))  # (time, world velocity)
        self.rng = np.random.default_rng(config.planner.seed * 1000 + config.robot_id)
        self.tracker = Tracker(
            gain=config.tracker.gain, max_speed=config.max_speed, goal_tolerance=config.tracker.goal_tolerance
        )
        if config.goal is not None:
            self.check_goal(*config.goal)  # a config whose goal lies outside its own arena is refused at start
        self.goal: Point | None = config.goal
        self.enabled = config.autostart
        self.links = [Link(nb.id, nb.url, expected=True) for nb in config.neighbours]
        self.near: frozenset[int] = frozenset()  # the neighbourhood: ids of the links with full-rate summaries
        self.chosen: frozenset[int] = frozenset()  # of those, the ones this robot chose (its k nearest)
        self._estimate: tuple[PlanState, np.ndarray] | None = None  # a planner state and its trajectory
        self.lost_near: list[int] = []  # neighbourhood robots gone silent under stale_policy "absent": stand
        self.state: PlanState | None = None
        self.state_ids: list[int] = []  # neighbour ids of state.log_in's rows
        self.t0 = 0.0  # time of the state's first position (our clock)
        self.seq = 0
        self.summary: sm.BeliefSummary | None = None
        self.plan: tuple[np.ndarray, float] | None = None  # (T+1 2 positions, t0)
        self.step_ms: deque[float] = deque(maxlen=4000)
        self.commands = CommandStats(1.0 / config.tracker.rate_hz)
        self.steps = 0
        self.missed_deadlines = 0
        self.shed_steps = 0  # control steps run with one SVBP iteration after a slow one (`step_iterations`)
        self.iterations = 0
        self.arrived_at: float | None = None
        self._router: Router | None = None
        # the last `neighbour_data`: its key (t0, the summaries' identities, offsets, predict), the summaries (held,
        # so that no identity is reused while cached) and the aligned data
        self._aligned: tuple | None = None
        self.waypoint: Point | None = None  # the planner's goal this step (`Router.waypoint`; None: no goal)
        self.join_until: float | None = None  # our clock: the end of the join (`update_join`; None: not started)
        self.joining: list[int] = []  # neighbours that still hold this robot as standing (`update_join`): stand
        self.held_ids: list[int] = []  # the robots held as standing this step (sent with the summary and plan)
        self.stalled = False  # stalled short of the goal this step (`StallWatch`; sent with the summary)
        self.aside: Point | None = None  # where this robot stands aside while it makes way (None: at its goal)
        self.making_way_for: list[int] = []  # the stalled neighbours it makes way for (`update_make_way`)
        self.goal_blocked_by: list[int] = []  # held robots that may block the goal (`_blocking`)
        self._aside_since = self._stalled_seen = -math.inf  # our clock: stepped aside; a stalled neighbour last seen
        self._make_way_spent = False  # gave up making way (`MAKE_WAY_MAX`) while stalled neighbours stay near
        self.has_arrived = False  # arrived at the goal since it was set

    # ------------------------------------------------------------------ commands and mode

    def check_goal(self, x: float, y: float) -> None:
        """Refuse (AgentError, saying why) a goal that is not finite, outside the arena (the robot's centre must
        stay a radius inside it) or within a radius of an obstacle."""
        if not (math.isfinite(x) and math.isfinite(y)):
            raise AgentError(f"goal ({x}, {y}) is not finite")
        r = ROBOT_RADIUS
        if self.config.arena is not None:
            x0, x1, y0, y1 = self.config.arena
            if not (x0 + r <= x <= x1 - r and y0 + r <= y <= y1 - r):
                raise AgentError(
                    f"goal ({x:g}, {y:g}) is outside the arena: the robot's centre must stay within x {x0 + r:.2f} "
                    f"to {x1 - r:.2f} and y {y0 + r:.2f} to {y1 - r:.2f} m"
                )
        if self.config.obstacles:
            # in `Obstacles.from_specs`'s order (rectangles, then circles), to name the one hit
            specs = sorted(self.config.obstacles, key=lambda o: o.shape != "rectangle")
            sd = Obstacles.from_specs(specs, np.float64).signed_distance((x, y))  # O
            if (sd < r).any():
                o = specs[int(np.argmin(sd))]
                raise AgentError(
                    f"goal ({x:g}, {y:g}) is within the robot's radius ({r} m) of the {o.shape} at "
                    f"({o.center[0]:g}, {o.center[1]:g})"
                )

    def set_goal(self, x: float, y: float) -> Point:
        """Set a new goal (checked: `check_goal`)."""
        self.check_goal(float(x), float(y))
        self.goal = (float(x), float(y))
        self.arrived_at = None
        self.aside, self.making_way_for, self.has_arrived, self._make_way_spent = None, [], False, False
        return self.goal

    def stop(self) -> None:
        self.enabled = False

    def resume(self) -> None:
        self.enabled = True

    @property
    def mode(self) -> str:
        """stopped | no goal | initializing | waiting (for an expected neighbour) | making way (standing aside
        for a stalled neighbour, `update_make_way`) | running | arrived."""
        if not self.enabled:
            return "stopped"
        if self.goal is None:
            return "no goal"
        if self.plan is None:
            return "initializing"
        if self.held_back:
            return "waiting"
        if self.aside is not None:
            return "making way"
        return "arrived" if self.arrived_at is not None else "running"

    @property
    def held_back(self) -> bool:
        """Made to stand by the neighbours: an expected one never heard, one lost under "absent", or one that
        still holds this robot where it died while it joins (mode `waiting`)."""
        return bool(self.missing_neighbours() or self.lost_near or self.joining)

    def missing_neighbours(self) -> list[int]:
        """Expected neighbours never heard from (no belief summary and no answer to a clock-sync call: an idle
        neighbour without a goal answers the latter), while `comm.require_neighbours` holds the robot still."""
        if not self.config.comm.require_neighbours:
            return []
        return [ln.id for ln in self.links if ln.expected and ln.received == 0 and ln.rtt is None]

    def stand_reason(self) -> str:
        """Why `command` returns None (for the robot's stop reason)."""
        if not self.enabled:
            return "stopped"
        missing = self.missing_neighbours()
        if missing:
            return f"waiting for neighbour(s) {', '.join(map(str, missing))} (never heard; comm.require_neighbours)"
        if self.lost_near:
            ids = ", ".join(map(str, self.lost_near))
            return f"waiting: neighbour(s) {ids} nearby went silent (stale_policy absent)"
        if self.joining:
            ids = ", ".join(map(str, self.joining))
            return f"joining: neighbour(s) {ids} still hold this robot where it stood (at most {JOIN_TIMEOUT:g} s)"
        return "no plan"

    # ------------------------------------------------------------------ neighbours

    def accept(self, link: Link, msg: Any, now: float) -> bool:
        """Validate and keep the newest summary of a neighbour (True when kept); a bad one is counted and dropped,
        an older one than the kept one is ignored."""
        try:
            s = sm.decode(msg, expect_particles=self.mpc_config.particles)
            if s.robot_id != link.id:
                raise SummaryError(f"belief on robot {link.id}'s bridge claims robot id {s.robot_id}")
        except SummaryError as exc:
            link.invalid += 1
            link.last_error = str(exc)
            return False
        if link.latest is not None and s.t0 < link.latest.t0:
            return False  # out of order
        link.latest = s
        link.received += 1
        link.received_at = now
        return True

    def accept_track(self, link: Link, msg: Any) -> bool:
        """Validate and keep the newest tracked plan of a neighbour (True when kept): where it is when it dies,
        also while its summaries come throttled. A bad one is counted and dropped, an older one ignored."""
        try:
            tr = sm.decode_track(msg, link.id)
        except SummaryError as exc:
            link.invalid += 1
            link.last_error = str(exc)
            return False
        if link.track is not None and tr.t0 < link.track.t0:
            return False
        link.track = tr
        return True

    def select_neighbours(
        self, now: float, position: Point | None
    ) -> tuple[list[sm.BeliefSummary], list[float], list[bool]]:
        """The neighbours to plan with through the collision factor: the robots in the neighbourhood
        (`update_neighbourhood`, once per control step) whose summary is fresh or, when stale, predictable
        (`_stale_use`), nearest first: (summaries, their clock offsets, which are to be extrapolated). A held
        neighbour is an obstacle instead (`held_obstacles`). With `position` None (unknown) every usable summary
        is taken (at most `comm.max_neighbours`). Marks each link's `used`."""
        c = self.config.comm
        chosen = []
        for ln in self.links:
            ln.used = False
            s = ln.latest
            if s is None or (position is not None and not ln.near):
                continue
            use = self._stale_use(ln, now)
            if use is None or use == "hold":
                continue
            chosen.append((0.0 if position is None else ln.distance, ln.id, ln, use))
        chosen.sort(key=lambda x: x[:2])
        if position is None and c.max_neighbours:
            chosen = chosen[: c.max_neighbours]
        for *_, ln, _ in chosen:
            ln.used = True
        sums = [ln.latest for *_, ln, _ in chosen]
        return sums, [ln.offset for *_, ln, _ in chosen], [use == "predict" for *_, use in chosen]

    def held_obstacles(self, now: float) -> list[tuple[tuple[float, float], float]]:
        """The neighbourhood's silent and dead robots under `stale_policy = "hold"`, as circles (center, radius)
        for the planner's obstacle cost: one where a silent robot's last summary began (the start its particles
        share: its measured position then), a row along the stretch where a dead one may stand (`_held_at`), each
        of `held_radius`. A stopped robot does not dodge, so it is avoided as an obstacle rather than shared
        through the collision factor."""
        return self._circles([self._held_at(ln) for ln in self.links if self._standing(ln, now)])

    def _circles(self, spots: list[list[Point]]) -> list[tuple[tuple[float, float], float]]:
        """The obstacle circles at the places the held links may stand (`_held_at` of each)."""
        r = self.held_radius
        return [(c, r) for at in spots for c in at]

    @property
    def held_radius(self) -> float:
        """The circle a held robot becomes: the obstacle cost begins `HELD_CLEARANCE` beyond touching it (centres
        2 robot radii apart), so that a goal next to a stopped robot stays reachable."""
        return max(2 * ROBOT_RADIUS + HELD_CLEARANCE - self.config.planner.obstacle_margin, 1e-3)

    def _held_at(self, ln: Link) -> list[Point]:
        """Where a held robot may stand, as circle centres `HELD_SPACING` apart on its newest plan (its last
        summary's plan, or its tracked plan when that is newer: a far robot's summaries come every
        `comm.far_period` s, its tracked plan every `comm.plan_period` s), from where that plan began (or, when
        its connection closed before its next message was `HELD_PROMPT` s late, from `HELD_LEAD` s before the
        close): until `HELD_COAST` s after its connection closed (its agent died somewhere after that plan, and its
        robot may coast on until its watchdog stops it); or, for a silent robot, to the plan's end (a partitioned
        robot drives on)."""
        m = ln.newest()
        if isinstance(m, sm.BeliefSummary):
            t0, last, at = m.t0, m.t0 + m.horizon * m.dt, m.path_at
        else:
            t0, last, at = m.t0, m.t0 + (len(m.positions) - 1) * m.dt, m.at
        if ln.lost and math.isfinite(ln.lost_at):
            died = ln.lost_at + ln.offset  # its clock
            end = max(died + HELD_COAST, t0)
            due = max(self.mpc_config.dt, self.config.comm.plan_period)  # its next summary or plan by then
            if died - t0 <= due + HELD_PROMPT:  # closed while it was still talking: it was about there
                t0 = min(max(t0, died - HELD_LEAD), end)
        elif ln.lost:  # closed, time unknown
            return [tuple(at(np.array([t0]))[0].tolist())]
        else:
            end = last
        path = at(np.linspace(t0, end, 64))  # 64 2
        along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])  # 64: arc length
        first = np.flatnonzero(np.diff(np.floor(along / HELD_SPACING), prepend=-1.0))  # first sample of each bin
        keep = path[first] if along[-1] - along[first[-1]] <= 1e-3 else np.vstack([path[first], path[-1:]])
        return [(float(x), float(y)) for x, y in keep]

    def set_lost(self, ln: Link, lost: bool, now: float) -> None:
        """The shell's word on a link's connection: closed (`lost`) or open, at `now` (our clock)."""
        if lost and not ln.lost:
            ln.lost_at = now
        elif not lost:
            ln.lost_at = math.inf
        ln.lost = lost

    def _standing(self, ln: Link, now: float) -> bool:
        """A neighbourhood robot held as standing still (`stale_policy = "hold"`)."""
        return ln.near and self._stale_use(ln, now) == "hold"

    def _stale_use(self, ln: Link, now: float) -> str | None:
        """How a link's latest summary is used: "fresh" (at most `comm.max_summary_age` old), or once stale, by
        `comm.stale_policy`: "hold" (also at once when its connection closed: the robot is taken to stand where
        its last summary began, `held_obstacles`; a silent robot is most likely a stopped one, its watchdog
        having zeroed its motors), "predict" (extrapolated, for `_predict_window`), or None (absent: not planned
        with)."""
        s, c = ln.latest, self.config.comm
        if s is None or s.horizon != self.mpc_config.horizon:
            return None
        age = now - (s.t0 - ln.offset)
        if c.stale_policy == "hold" and ln.lost:  # its connection closed (a dead agent's socket): not waited for
            return "hold"
        if age <= c.max_summary_age:
            return "fresh"
        if c.stale_policy == "hold" and now - ln.near_since <= c.max_summary_age and age <= self._predict_window(s):
            return "predict"  # just joined: its last summary is a throttled one, old by design; full rate is coming
        if c.stale_policy == "predict" and age <= self._predict_window(s):
            return "predict"
        return "hold" if c.stale_policy == "hold" else None

    def _update_obstacles(self, now: float) -> None:
        """The planner's obstacles: the config's and the held robots' (re-prepared only when they change)."""
        standing = [ln for ln in self.links if self._standing(ln, now)]
        self.held_ids = [ln.id for ln in standing]
        spots = [self._held_at(ln) for ln in standing]  # once per link: the circles and the goal check share them
        held = self._circles(spots)
        self.goal_blocked_by = self._blocking(standing, spots)
        if held != self._held:
            self._held = held
            self.planner.set_obstacles(self.obstacles.with_circles(held))

    def _blocking(self, standing: list[Link], spots: list[list[Point]]) -> list[int]:
        """The held robots that may block the goal: one of the places it may stand (`spots`, its `_held_at`) is
        nearer the goal than where its obstacle cost begins (`GOAL_BLOCK_DISTANCE`: touching plus
        `HELD_CLEARANCE`), so the cost may keep this robot from reaching its goal until that robot is heard again
        or moved away."""
        if self.goal is None:
            return []
        g = np.asarray(self.goal, dtype=np.float64)
        return [
            ln.id
            for ln, at in zip(standing, spots, strict=True)
            if np.hypot(*(np.asarray(at) - g).T).min() < GOAL_BLOCK_DISTANCE
        ]

    def _predict_window(self, s: sm.BeliefSummary) -> float:
        """s: how old a summary may get and still be extrapolated (3 x max age + its horizon)."""
        return 3 * self.config.comm.max_summary_age + s.dt * s.horizon

    def update_neighbourhood(self, now: float, position: Point) -> tuple[list[int], list[int]]:
        """Recompute the neighbourhood (`agent.neighbourhood.select_neighbourhood`: comm radius with hysteresis,
        the k nearest). A robot's distance is the closest approach over the horizon (`now + k dt`) of its mean
        plan to ours (our tracked plan, or `position` held before there is one): a robot heading for us counts
        as near before it is, one driving alongside as far as it will stay. Links with no summary or one too old
        to predict are no members. Returns (joined, left) and counts them on the links."""
        c, mc = self.config.comm, self.mpc_config
        times = now + mc.dt * np.arange(mc.horizon + 1)  # T+1, our clock
        if self.plan is not None:
            ours = sm.interp_path(self.plan[0], self.plan[1], mc.dt, times)  # T+1 2
        else:
            ours = np.broadcast_to(np.asarray(position, dtype=np.float64), (len(times), 2))
        known, holds = [], []
        for ln in self.links:
            s, ln.distance = ln.latest, None
            if s is None or s.horizon != mc.horizon:
                continue
            within = now - (s.t0 - ln.offset) <= self._predict_window(s)
            # held: a neighbourhood robot gone silent, or any whose connection closed (a far robot's throttled
            # summaries are old by design: their plans place it)
            held = (ln.near or ln.lost) and self._stale_use(ln, now) == "hold"
            if within or held:
                known.append(ln)
                holds.append(held)
        distances = {}
        if known:  # all at once: their plans on our grid (L T+1 2), closest approach to ours
            paths = np.stack([ln.latest.path for ln in known])[:, None]  # L 1 J 2
            t0s = np.array([ln.latest.t0 - ln.offset for ln in known])  # L, our clock
            dts = np.array([ln.latest.dt for ln in known])  # L
            theirs = sm.align(paths, t0s, dts, now, mc.dt, mc.horizon + 1)[:, 0]  # L T+1 2
            gap = theirs - ours  # L T+1 2
            points = []
            for ln, d, held in zip(known, np.sqrt((gap**2).sum(-1).min(-1)).tolist(), holds, strict=True):
                if held:  # a robot taken to stand still: the nearest of the places it may stand (`_held_at`)
                    spots = np.asarray(self._held_at(ln))  # H 2
                    d = float(np.sqrt(((spots[:, None] - ours[None]) ** 2).sum(-1).min()))
                    points.append(spots)
                ln.distance = distances[ln.id] = d
            moving = np.array([not h for h in holds])
            # a moving robot also where it was at its last control step (its summary's first state, when that is
            # at most two steps old): one that stopped short of its plan (its own guard, a crowd ahead) is not
            # where the plan says. A neighbourhood robot whose summary is late (its process stalled, the loopback
            # swarm's on an overloaded CPU) may stand anywhere its plan took it since it began: each of those
            # states too. Only while this robot hears others: when it hears nobody, the silence is its own (a
            # partition), the others drive on, and braking for their trails would take it off the plan they hold
            # it to
            late = LATE_SUMMARY * mc.dt
            hearing = any(now - ln.received_at <= late for ln in self.links)
            for ln, h, t0 in zip(known, holds, t0s.tolist(), strict=True):
                age = now - t0
                first = 0 if age <= 2 * mc.dt else 1
                last = min(math.ceil(age / mc.dt), mc.horizon) + 1 if hearing and ln.near and age > late else 1
                if not h and first < last:
                    points.append(ln.latest.path[first:last])
            still = np.concatenate(points) if points else np.zeros((0, 2))
            self._others = Others(now, theirs[moving], still)
        else:
            self._others = None
        standing = [ln.id for ln, held in zip(known, holds, strict=True) if held]  # obstacles: no place of the k
        self.chosen = select_neighbourhood(
            distances, self.chosen, c.radius, c.hysteresis, c.max_neighbours, c.rank_margin, uncounted=standing
        )
        new = self.chosen
        if c.mutual:  # and the robots that chose this one (outside the k: by the radius alone)
            me = self.config.robot_id
            mutual = {
                ln.id: distances[ln.id] for ln, h in zip(known, holds, strict=True) if not h and me in ln.latest.chosen
            }
            new = new | select_neighbourhood(mutual, self.near, c.radius, c.hysteresis)
        joined, left = changes(self.near, new)
        self.near = new
        # under "absent" a robot does not drive on blind next to a silent one: it waits until it is heard again
        # or has left the neighbourhood (its last plan too old to place it: `_predict_window`)
        self.lost_near = sorted(
            ln.id
            for ln in self.links
            if c.stale_policy == "absent" and ln.id in new and (ln.lost or self._stale_use(ln, now) is None)
        )
        for ln in self.links:
            ln.near = ln.id in new
            if ln.id in joined:
                ln.near_since = now
            ln.joined += ln.id in joined
            ln.left += ln.id in left
        return joined, left

    def update_join(self, now: float) -> list[int]:
        """A starting robot stands (`joining`) while a neighbour whose connection is open holds it as standing
        (`held` of its newest summary or tracked plan, when that is fresh: within `comm.max_summary_age`, or
        `comm.plan_period` more for a far robot's throttled plans), for at most `JOIN_TIMEOUT` s from its first
        plan. That is a restarted robot: until the others have its summaries, they avoid it where it died
        (measured on the 8-robot circle: about 1.4 s, with one collision when the restarted robot drove at
        once). Robots that start together hold nobody and do not wait."""
        self.joining = []
        if self.join_until is not None and now < self.join_until:
            me, c = self.config.robot_id, self.config.comm
            for ln in self.links:
                m = ln.newest()
                if ln.lost or m is None or me not in m.held:
                    continue
                if now - (m.t0 - ln.offset) <= c.max_summary_age + (c.plan_period if m is ln.track else 0.0):
                    self.joining.append(ln.id)
        return self.joining

    def neighbour_data(self, now: float, position: Point | None) -> tuple[NeighbourData, list[int]]:
        """The selected neighbours' summaries time-aligned onto this robot's grid, with the divide-out. The
        iterations of one control step mostly plan with the same summaries: then the last alignment serves."""
        sums, offsets, predict = self.select_neighbours(now, position)
        key = (self.t0, tuple(map(id, sums)), tuple(offsets), tuple(predict))
        if self._aligned is None or self._aligned[0] != key:
            c = self.mpc_config
            nd = sm.neighbour_data(self.config.robot_id, sums, self.t0, c.dt, c.horizon, offsets, predict)
            self._aligned = (key, sums, nd)
        return self._aligned[2], [s.robot_id for s in sums]

    def add_link(self, robot_id: int, url: str) -> Link:
        """A new neighbour (a discovered robot); outside the neighbourhood until the next update."""
        if robot_id == self.config.robot_id or any(ln.id == robot_id for ln in self.links):
            raise AgentError(f"robot {robot_id} is this robot or already a neighbour")
        link = Link(robot_id, url)
        self.links.append(link)
        return link

    def remove_link(self, robot_id: int) -> None:
        """Forget a neighbour (a robot that went away): no longer planned with."""
        self.links = [ln for ln in self.links if ln.id != robot_id]
        self.near, self.chosen = self.near - {robot_id}, self.chosen - {robot_id}

    # ------------------------------------------------------------------ planning

    def _row(self, point: Point) -> np.ndarray:
        return np.array([point], dtype=self.planner.dtype)

    def initialize(self, now: float, position: Point) -> None:
        """Fresh particles from `position` towards the goal (the shell then runs `init_iterations` iterations)."""
        if self.goal is None:
            raise AgentError("cannot initialize the planner without a goal")
        self.t0 = now
        if self.join_until is None:
            self.join_until = now + JOIN_TIMEOUT
        self.update_neighbourhood(now, position)
        self._update_obstacles(now)
        self.update_join(now)
        goal = self._row(self._planner_goal(position, now))
        self.state = self.planner.init(self._row(position), goal, self.rng, neighbour_slots=0)
        self.stall = StallWatch.of(self.mpc_config)
        self.state_ids = []

    def iterate(self, now: float, position: Point | None, summarize: bool = True) -> sm.BeliefSummary | None:
        """One SVBP iteration with the neighbours at hand; returns this robot's new summary (to publish), or None
        with `summarize` False (an iteration whose summary nobody is sent: `summary` stays the last one made)."""
        nd, ids = self.neighbour_data(now, position)
        self.state, _ = self.planner.robot_step(self.state, nd)
        self.state_ids = ids
        self.iterations += 1
        return self.make_summary() if summarize else None

    def make_summary(self) -> sm.BeliefSummary:
        summ = self.planner.summary(self.state)
        self.seq += 1
        self.summary = sm.BeliefSummary(
            self.config.robot_id,
            self.seq,
            self.t0,
            self.mpc_config.dt,
            summ.positions.astype(np.float32),
            summ.log_unary.astype(np.float32),
            summ.log_in.reshape(len(self.state_ids), self.mpc_config.particles).astype(np.float32),
            np.array(self.state_ids, dtype=np.int64),
            frozenset(self.held_ids),
            self.stalled,
            self.chosen,
            self._trajectory().astype(np.float32),
        )
        return self.summary

    def _trajectory(self) -> np.ndarray:
        """The planner's estimate of the current state `(T+1, 2)` (what the summary says this robot will drive and
        `update_plan` then tracks), computed once per state."""
        if self._estimate is None or self._estimate[0] is not self.state:
            self._estimate = (self.state, self.planner.trajectory(self.state)[0].copy())
        return self._estimate[1]

    def control_step(self, now: float, position: Point) -> int:
        """Warm start for a new control step: shift by the number of dt since the state's first position (at most
        the horizon), re-roll from `position` (and towards a new goal), and update the neighbourhood; returns the
        steps shifted."""
        self.update_neighbourhood(now, position)
        self._update_obstacles(now)
        self.update_join(now)
        c = self.mpc_config
        steps = min(max(round((now - self.t0) / c.dt), 0), c.horizon)
        self.update_make_way(now, position)
        goal = None if self.goal is None else self._row(self._planner_goal(position, now))
        # a robot made to stand (stopped, an expected neighbour missing or lost, one holding it while it joins) is
        # not stalled, and its stay begins when it may drive again
        standing = not self.enabled or self.held_back
        if standing:
            self.stall = StallWatch.of(self.mpc_config)
        stalled = self.stall.update(self._row(position), self._row(self.target), now - self.t0)
        self.stalled = bool(stalled[0]) and not standing
        wide = self.stall.recent & (not standing)
        clipped = self.stall.quiet(c.score_clip_hold) | standing
        self.state = self.planner.shift(
            self.state, self._row(position), goal, steps, self.rng, [self.stalled], wide, clipped
        )
        self.t0 = now
        return steps

    @property
    def target(self) -> Point | None:
        """Where the robot drives: its goal, or the spot aside while it makes way (`update_make_way`)."""
        return self.goal if self.aside is None else self.aside

    def update_make_way(self, now: float, position: Point) -> None:
        """`planner.make_way`: a robot that has arrived at its goal (and stands within twice the goal tolerance of
        it) while its neighbourhood holds a robot that says it is stalled (a fresh summary with `stalled`) within
        `MAKE_WAY_RANGE` of that goal steps `MAKE_WAY_STEP` aside, straight away from the nearest such robot, to a
        spot that is a valid goal (in the arena, clear of obstacles). It goes back `MAKE_WAY_HOLD` s after the
        last such summary, or after `MAKE_WAY_MAX` s aside; then it makes way again only once no stalled robot
        has been near. A parked robot beside a gap so opens it to a robot that must pass, which the costs (its
        collision factor plus the gap's other side) would otherwise close."""
        self.making_way_for = []
        if not self.config.planner.make_way or self.goal is None:
            self.aside = None
            return
        g = np.asarray(self.goal, dtype=np.float64)
        parked = self.has_arrived and math.dist(position, self.goal) <= 2 * self.config.tracker.goal_tolerance
        if self.aside is None and not parked:
            return
        near = []
        for ln in self.links:
            s = ln.latest
            if ln.near and s is not None and s.stalled and self._stale_use(ln, now) == "fresh":
                p = s.position_now(now + ln.offset)
                d = float(np.hypot(*(p - g)))
                if d <= MAKE_WAY_RANGE:
                    near.append((d, ln.id, p))
        ids = sorted(i for _, i, _ in near)
        if near:
            self._stalled_seen = now
        if self.aside is not None:
            if now - self._stalled_seen >= MAKE_WAY_HOLD or now - self._aside_since >= MAKE_WAY_MAX:
                self.aside, self._make_way_spent = None, bool(near)
            else:
                self.making_way_for = ids
            return
        if not near:
            self._make_way_spent = False
            return
        if self._make_way_spent:
            return
        d, _, p = min(near, key=lambda x: x[:2])
        away = (g - p) / max(d, 1e-6)
        spot = (float(g[0] + MAKE_WAY_STEP * away[0]), float(g[1] + MAKE_WAY_STEP * away[1]))
        try:
            self.check_goal(*spot)
        except AgentError:
            return  # no room there: stay
        self.aside, self._aside_since, self.making_way_for = spot, now, ids

    def _planner_goal(self, position: Point, now: float) -> Point:
        """The goal the planner is given this step: with `planner.route` and obstacles (the config's or held
        robots), a waypoint on the route round them and round the neighbourhood robots that stand or creep (at
        their goals: their plans span under `ROUTE_STANDING` m; the planner avoids them through the collision
        factor as before), `agent.route`; else the goal (or, making way, the spot aside: `target`)."""
        obs, target = self.planner.obstacles, self.target
        self.waypoint = target
        if not self.config.planner.route or not len(obs):
            return target
        standing = []
        radius = ROUTE_NEIGHBOUR * self.config.planner.collision_radius - ROUTE_CLEARANCE
        for ln in self.links:
            if ln.near and ln.latest is not None and self._stale_use(ln, now) == "fresh":
                path = ln.latest.path
                if np.ptp(path, 0).max() < ROUTE_STANDING:
                    standing.append((tuple(ln.latest.position_now(now + ln.offset).tolist()), radius))
        route_obs = obs.with_circles(standing)
        r = self._router
        if r is None or not r.covers(position) or not r.covers(target):
            r = self._router = Router(self._route_bounds(position, route_obs), ROUTE_CLEARANCE)
        c = self.mpc_config
        reach = ROUTE_REACH * self.config.max_speed * c.horizon * c.dt
        self.waypoint = r.waypoint(route_obs, position, target, reach)
        return self.waypoint

    def _route_bounds(self, position: Point, obs: Obstacles) -> tuple[float, float, float, float]:
        """The route's grid: the arena, or without one the box round the robot, its goal and the obstacles, 1 m
        wider each way."""
        if self.config.arena is not None:
            return self.config.arena
        ext = np.abs(obs.half).max(-1) + obs.radius  # O
        lo = np.min([position, self.goal, *(obs.center - ext[:, None])], 0) - 1.0
        hi = np.max([position, self.goal, *(obs.center + ext[:, None])], 0) + 1.0
        return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])

    def update_plan(self) -> None:
        """Track the planner's estimate from now on (`planner.estimate`: the mean of the best mode by default)."""
        self.plan = (self._trajectory(), self.t0)

    def plan_message(self) -> dict[str, Any]:
        """The tracked trajectory as sent on the `plan` topic: `positions` `(T+1, 2)` float32 from `t0` every `dt`,
        and `held`: the robots this one holds as standing (a restarted one waits until it is not among them:
        `update_join`)."""
        plan, t0 = self.plan
        return {
            "t0": t0,
            "dt": self.mpc_config.dt,
            "positions": plan.astype(np.float32),
            "seq": self.seq,
            "held": self.held_ids,
        }

    def step_iterations(self) -> int:
        """SVBP iterations for the control step about to run: `planner.iterations`, or 1 when the last step took
        longer than `planner.shed_after` x dt (wall clock; counted in `shed_steps`)."""
        shed_after = self.config.planner.shed_after
        if shed_after > 0 and self.step_ms and self.step_ms[-1] > shed_after * self.mpc_config.dt * 1000:
            self.shed_steps += 1
            return 1
        return self.mpc_config.iterations

    def finish_step(self, ms: float, now: float, position: Point) -> None:
        """After a control step that took `ms`: new plan, timing counts, arrival (within the goal tolerance;
        left again only beyond twice it)."""
        self.update_plan()
        self.step_ms.append(ms)
        self.steps += 1
        if ms > self.mpc_config.dt * 1000:
            self.missed_deadlines += 1
        d = math.hypot(position[0] - self.goal[0], position[1] - self.goal[1])
        tol = self.config.tracker.goal_tolerance
        if d < tol:
            self.has_arrived = True
            if self.arrived_at is None:
                self.arrived_at = now
        elif d > 2 * tol:
            self.arrived_at = None

    def _others_at(self, now: float) -> np.ndarray:
        """`(L, 2)`: the other robots' places at `now`, from the plans of the last neighbourhood update
        (linear between its grid points, the last held past its end) and the places where held robots stand."""
        t0, paths, still = self._others
        tau = min(max((now - t0) / self.mpc_config.dt, 0.0), paths.shape[1] - 1.0)
        i = min(int(tau), paths.shape[1] - 2)
        moving = paths[:, i] + (tau - i) * (paths[:, i + 1] - paths[:, i])  # L 2
        return np.concatenate([moving, still])

    def command(self, now: float, position: Point | None) -> np.ndarray | None:
        """The tracker's world-frame velocity `(2,)` at `now`, or None when the robot must stand still (stopped,
        no goal, no plan, no pose, an expected neighbour never heard, joining)."""
        if not self.enabled or self.plan is None or position is None or self.goal is None or self.held_back:
            self._last_command = (now, np.zeros(2))  # the robot is stopped
            return None
        plan, t0 = self.plan
        v = self.tracker.command(plan, t0, self.mpc_config.dt, now, position, self.target)
        ts = self.config.tracker
        if ts.max_accel > 0:
            t_last, last = self._last_command
            v = limit_accel(v, last, min(max(now - t_last, 0.0), 2.0 / ts.rate_hz), ts.max_accel)
        if ts.guard_clearance > 0 and self._others is not None:
            safe = guard(v, np.asarray(position[:2]), self._others_at(now), ts.guard_clearance, ts.guard_tau)
            self.guarded += safe is not v
            v = safe
        self.commands.add(v)
        self._last_command = (now, np.asarray(v, dtype=np.float64))
        return v

    # ------------------------------------------------------------------ status

    def status(self, now: float, position: Point | None) -> dict[str, Any]:
        """Mode, goal, neighbours and loop timing (the shell adds pose, connections and the robot's last command)."""
        steps = np.array(self.step_ms) if self.step_ms else np.zeros(1)
        dist = None
        if position is not None and self.goal is not None:
            dist = math.hypot(position[0] - self.goal[0], position[1] - self.goal[1])
        return {
            "robot_id": self.config.robot_id,
            "mode": self.mode,
            "missing_neighbours": self.missing_neighbours(),
            "lost_neighbours": self.lost_near,
            "joining_neighbours": self.joining,
            "goal": None if self.goal is None else list(self.goal),
            "distance_to_goal": dist,
            "seq": self.seq,
            "initialized": self.plan is not None,
            "neighbourhood": sorted(self.near),
            "held_obstacles": [[*c, r] for c, r in self._held],
            "waypoint": None if self.waypoint is None or self.waypoint == self.goal else list(self.waypoint),
            "stalled": self.stalled,
            "making_way_for": self.making_way_for,  # stalled neighbours it stands aside for (at `aside`)
            "aside": None if self.aside is None else list(self.aside),
            "goal_blocked_by": self.goal_blocked_by,  # held robots that may block the goal (`_blocking`)
            "neighbours": [
                {
                    "id": ln.id,
                    "url": ln.url,
                    "summary_age_s": None if ln.latest is None else now - (ln.latest.t0 - ln.offset),
                    "used": ln.used,
                    "held": self._standing(ln, now),  # avoided as a stopped robot
                    "near": ln.near,
                    "distance": ln.distance,
                    "joined": ln.joined,
                    "left": ln.left,
                    "received": ln.received,
                    "invalid": ln.invalid,
                    "injected_drops": ln.injected_drops,
                    "last_error": ln.last_error,
                    "clock_offset_s": ln.offset,
                    "clock_rtt_s": ln.rtt,
                }
                for ln in self.links
            ],
            "loop": {
                "steps": self.steps,
                "iterations": self.iterations,
                "step_ms_median": float(np.median(steps)),
                "step_ms_p95": float(np.percentile(steps, 95)),
                "step_ms_max": float(steps.max()),
                "missed_deadlines": self.missed_deadlines,
                "shed_steps": self.shed_steps,  # steps run with one iteration after a slow one
                "guarded": self.guarded,  # tracker ticks whose command the guard changed
                "dt": self.mpc_config.dt,
                **self.commands.report(),
            },
        }


__all__ = ["AgentCore", "Link", "mpc_config"]
