"""A planar world of simulated robots: true poses, robot-robot collisions, obstacle penetration, trajectories.

The world knows nothing about LCM. Robots are discs; each tick every attached controller (a `SimMBot`) sets
its body's true twist, the world integrates all bodies with the firmware's Euler update, then checks contacts
and lets the controllers publish. Contacts are detected and recorded, not resolved: robots pass through each
other and through obstacles, so a planner's collisions are counted as the paper's evaluation counts them.

Step it synchronously (`world.step()`, deterministic; what tests and the loopback swarm use) or in real time
(`await world.run()`, one tick per `dt` of wall time on the event loop).
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import numpy as np

from hw.kinematics import ZERO_TWIST, Twist, integrate_pose
from sim_hw.errors import SimConfigError

log = logging.getLogger(__name__)

MBOT_RADIUS = 0.1025  # m, half the ~0.205 m robot diameter


@dataclass(frozen=True)
class Rect:
    """Axis-aligned rectangular obstacle."""

    xmin: float
    ymin: float
    xmax: float
    ymax: float

    def __post_init__(self) -> None:
        if not (self.xmax > self.xmin and self.ymax > self.ymin):
            raise SimConfigError(f"rect needs xmax > xmin and ymax > ymin, got {self}")

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance from each point to the rectangle (negative inside)."""
        cx, cy = (self.xmin + self.xmax) / 2, (self.ymin + self.ymax) / 2
        hx, hy = (self.xmax - self.xmin) / 2, (self.ymax - self.ymin) / 2
        d = np.abs(points - np.array([cx, cy])) - np.array([hx, hy])  # N 2
        outside = np.linalg.norm(np.maximum(d, 0.0), axis=-1)  # N
        inside = np.minimum(np.max(d, axis=-1), 0.0)  # N
        return outside + inside


@dataclass(frozen=True)
class Circle:
    """Circular obstacle."""

    cx: float
    cy: float
    r: float

    def __post_init__(self) -> None:
        if not self.r > 0:
            raise SimConfigError(f"circle radius must be > 0, got {self.r!r}")

    def signed_distance(self, points: np.ndarray) -> np.ndarray:
        """Signed distance from each point to the circle (negative inside)."""
        return np.linalg.norm(points - np.array([self.cx, self.cy]), axis=-1) - self.r  # N


Obstacle = Rect | Circle


class Controller(Protocol):
    """What the world calls around each tick (implemented by `SimMBot`)."""

    def before_step(self, world: World, dt: float) -> None: ...

    def after_step(self, world: World, dt: float) -> None: ...

    def start_realtime(self) -> None:
        """Called by `World.run` on the event loop before the first real-time tick."""


@dataclass
class Body:
    """One robot's true state in the world."""

    robot_id: int
    x: float
    y: float
    theta: float
    radius: float = MBOT_RADIUS
    twist: Twist = ZERO_TWIST  # true body velocity applied during the next tick
    trajectory: list[tuple[float, float, float, float]] = field(default_factory=list)  # (t, x, y, theta)


class Contact(NamedTuple):
    """The onset of a contact: robot-robot (`other` is a robot id) or robot-obstacle (an obstacle index)."""

    t: float
    robot_id: int
    other: int
    kind: str  # "robot" or "obstacle"
    depth: float  # overlap in m at onset


class World:
    """Several simulated robots in one plane, stepped at a fixed `dt`. Each body's true trajectory is kept every
    `record_every` ticks (`trajectory`); `record_every=None` keeps only the start, for long runs."""

    def __init__(
        self,
        dt: float = 1 / 25,
        obstacles: Sequence[Obstacle] = (),
        *,
        epoch_utime: int | None = None,
        record_every: int | None = 1,
    ) -> None:
        if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
            raise SimConfigError(f"world dt must be a positive number of seconds, got {dt!r}")
        if record_every is not None and not (isinstance(record_every, int) and record_every >= 1):
            raise SimConfigError(f"record_every must be an int >= 1 or None (no trajectory), got {record_every!r}")
        for ob in obstacles:
            if not isinstance(ob, Rect | Circle):
                raise SimConfigError(f"obstacles must be Rect or Circle, got {type(ob).__name__}")
        self.dt = float(dt)
        self.obstacles = list(obstacles)
        self.tick = 0
        self.epoch_utime = epoch_utime if epoch_utime is not None else time.time_ns() // 1000
        self.record_every = record_every
        self.bodies: dict[int, Body] = {}
        self.controllers: list[Controller] = []
        self.contacts: list[Contact] = []  # onsets, in time order
        self.max_penetration: dict[tuple[int, int], float] = {}  # (robot, obstacle index) -> deepest overlap
        self._pair_ids: list[int] = []
        self._min_gap = np.zeros(0)  # P: smallest gap seen per robot pair (negative = overlap)
        self._touching: set[tuple[str, int, int]] = set()

    # ---- setup ---------------------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Simulated seconds since the start (tick * dt, no accumulated rounding)."""
        return self.tick * self.dt

    def utime(self) -> int:
        """The simulated time as LCM utime (epoch + t)."""
        return self.epoch_utime + round(self.t * 1e6)

    def add_body(
        self, robot_id: int, pose: tuple[float, float, float] = (0.0, 0.0, 0.0), radius: float = MBOT_RADIUS
    ) -> Body:
        if robot_id in self.bodies:
            raise SimConfigError(f"robot id {robot_id} is already in the world")
        if len(pose) != 3 or not all(math.isfinite(v) for v in pose):
            raise SimConfigError(f"start pose must be three finite numbers (x, y, theta), got {pose!r}")
        if not radius > 0:
            raise SimConfigError(f"robot radius must be > 0, got {radius!r}")
        body = Body(robot_id, float(pose[0]), float(pose[1]), float(pose[2]), float(radius))
        body.trajectory.append((self.t, body.x, body.y, body.theta))
        self.bodies[robot_id] = body
        return body

    def attach(self, controller: Controller) -> None:
        self.controllers.append(controller)

    # ---- stepping ------------------------------------------------------------------------------------------
    def step(self, n: int = 1) -> None:
        """Advance `n` ticks of `dt`: controllers set twists, bodies integrate, contacts are checked."""
        for _ in range(n):
            for c in self.controllers:
                c.before_step(self, self.dt)
            for body in self.bodies.values():
                body.x, body.y, body.theta = integrate_pose(body.x, body.y, body.theta, body.twist, self.dt)
            self.tick += 1
            if self.record_every is not None and self.tick % self.record_every == 0:
                for body in self.bodies.values():
                    body.trajectory.append((self.t, body.x, body.y, body.theta))
            self._check_contacts()
            for c in self.controllers:
                c.after_step(self, self.dt)

    def _check_contacts(self) -> None:
        if not self.bodies:
            return
        ids = list(self.bodies)
        pos = np.array([[self.bodies[i].x, self.bodies[i].y] for i in ids])  # R 2
        rad = np.array([self.bodies[i].radius for i in ids])  # R
        touching: set[tuple[str, int, int]] = set()
        if len(ids) > 1:
            gap = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1) - (rad[:, None] + rad[None, :])  # R R
            a_idx, b_idx = np.triu_indices(len(ids), k=1)  # P, P
            pair_gap = gap[a_idx, b_idx]  # P
            if self._pair_ids != ids:
                self._pair_ids, self._min_gap = ids, np.full(len(pair_gap), math.inf)
            self._min_gap = np.minimum(self._min_gap, pair_gap)  # P
            for p in np.nonzero(pair_gap < 0)[0]:  # only pairs in contact: few
                touching.add(("robot", ids[a_idx[p]], ids[b_idx[p]]))
        for k, ob in enumerate(self.obstacles):
            depth = rad - ob.signed_distance(pos)  # R
            for r in np.nonzero(depth > 0)[0]:
                key = (ids[r], k)
                self.max_penetration[key] = max(self.max_penetration.get(key, 0.0), float(depth[r]))
                touching.add(("obstacle", *key))
        for kind, a, b in sorted(touching - self._touching):
            if kind == "robot":
                pa, pb = self.bodies[a], self.bodies[b]
                depth = pa.radius + pb.radius - math.hypot(pa.x - pb.x, pa.y - pb.y)
            else:
                depth = self.max_penetration[(a, b)]
            self.contacts.append(Contact(self.t, a, b, kind, depth))
        self._touching = touching

    @property
    def min_separation(self) -> dict[tuple[int, int], float]:
        """Smallest surface gap seen per robot pair (a, b), a added before b; negative means overlap."""
        ids = self._pair_ids
        a_idx, b_idx = np.triu_indices(len(ids), k=1)
        return {(ids[a], ids[b]): float(g) for a, b, g in zip(a_idx, b_idx, self._min_gap, strict=True)}

    async def run(self, duration: float | None = None, stop: asyncio.Event | None = None, max_catchup: int = 5) -> None:
        """Step in real time on the event loop until `duration` seconds passed or `stop` is set.

        Ticks are scheduled on absolute deadlines, so the rate does not drift. If the loop falls more than
        `max_catchup` ticks behind, the missed ticks are dropped (and logged) rather than run in a burst.
        """
        loop = asyncio.get_running_loop()
        for c in self.controllers:
            c.start_realtime()
        self.epoch_utime = time.time_ns() // 1000 - round(self.t * 1e6)  # utimes track the wall clock
        start, start_tick = loop.time(), self.tick
        end_tick = None if duration is None else start_tick + round(duration / self.dt)
        while (stop is None or not stop.is_set()) and (end_tick is None or self.tick < end_tick):
            due = start + (self.tick + 1 - start_tick) * self.dt
            delay = due - loop.time()
            if delay > 0:
                if stop is None:
                    await asyncio.sleep(delay)
                else:
                    try:
                        async with asyncio.timeout(delay):  # cheaper than wait_for: no task per tick
                            await stop.wait()
                        break
                    except TimeoutError:
                        pass
            elif -delay > max_catchup * self.dt:
                log.warning("simulation fell %.3f s behind real time; dropping ticks", -delay)
                start, start_tick = loop.time(), self.tick
                self.epoch_utime = time.time_ns() // 1000 - round(self.t * 1e6)
            self.step()

    # ---- results -------------------------------------------------------------------------------------------
    def trajectory(self, robot_id: int) -> np.ndarray:
        """True trajectory of one robot as an array of rows (t, x, y, theta)."""
        return np.array(self.bodies[robot_id].trajectory)  # K 4

    def pose(self, robot_id: int) -> tuple[float, float, float]:
        b = self.bodies[robot_id]
        return b.x, b.y, b.theta

    def summary(self) -> dict[str, object]:
        """Counts for reports: robot-robot and obstacle contacts, deepest penetration, closest approach."""
        return {
            "t": self.t,
            "robots": len(self.bodies),
            "robot_contacts": sum(c.kind == "robot" for c in self.contacts),
            "obstacle_contacts": sum(c.kind == "obstacle" for c in self.contacts),
            "max_penetration": max(self.max_penetration.values(), default=0.0),
            "min_separation": min(self.min_separation.values(), default=math.inf),
        }
