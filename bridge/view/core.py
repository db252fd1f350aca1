"""The view server's pure core: what is known of each robot, and which fleet frame is due when.

No sockets, no event loop, no clock of its own (every method takes `now`, in seconds of the caller's clock).
The shell (`bridge.view.server`) feeds it what arrives from the robots (`on_pose`, `on_plan`, `on_belief`,
`on_status`, `on_info`, `on_link`) and publishes what `due(now)` returns on the view server's own topics:

| topic | content | at most |
|---|---|---|
| `fleet/state` | every robot's pose, goal, mode, connection and tracked plan | `STATE_HZ` |
| `fleet/particles` | every robot's belief particles' trajectories, in integer millimetres | `PARTICLES_HZ` |
| `fleet/status` | every robot's status (loop timing, neighbours, stop reason) and link counters | `STATUS_HZ` |

A frame goes out only when something in it changed since the last one (a connection change counts), and never
sooner than its period after the previous one, however many messages arrived: the rate a page sees is bounded
by the core, not by the robots. Every message from a robot is checked here; a bad one is counted in the robot's
`invalid` and its text kept in `last_error`, never raised.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from bridge.errors import BridgeError, ServiceError

STATE_HZ = 15.0
PARTICLES_HZ = 4.0
STATUS_HZ = 1.0
DEFAULT_RADIUS = 0.1025  # m, an MBot, until the robot's `info` says otherwise
MAX_PARTICLES = 200  # particle trajectories per robot kept for drawing (the first ones; more are left out)
MAX_PARTICLE_STATES = 64  # states per trajectory kept

# The status fields forwarded to pages (the rest of an agent's status stays on the robot).
HISTORY_S = 60.0  # the panel's plots: distance to goal and step time over the last minute, from each status

STATUS_KEYS = (
    "mode",
    "goal",
    "distance_to_goal",
    "initialized",
    "loop",
    "neighbours",
    "stop_reason",
    "pose_age_s",
    "goal_blocked_by",
)


class ViewError(ServiceError):
    """A command the view refuses before it reaches a robot (unknown robot, goal outside the arena)."""


@dataclass
class RobotState:
    """What the view knows of one robot. `id` is what pages see: the fleet's id, or the robot's own `robot_id`
    once its `info` arrived (its URL until then)."""

    key: str  # stable, internal
    id: int | str
    url: str
    connected: bool = False
    reconnects: int = 0
    link_error: str | None = None  # why the robot is not reachable
    pose: tuple[float, float, float] | None = None  # x, y, theta
    pose_at: float = -math.inf
    plan: np.ndarray | None = None  # T+1 2
    particles: np.ndarray | None = None  # M T+1 2, int32 millimetres
    status: dict[str, Any] = field(default_factory=dict)
    radius: float = DEFAULT_RADIUS
    obstacles: list[dict[str, Any]] = field(default_factory=list)
    received: dict[str, int] = field(default_factory=lambda: {"pose": 0, "plan": 0, "belief": 0, "status": 0})
    invalid: int = 0
    last_error: str | None = None  # the last bad message or failed command
    history: deque = field(default_factory=deque)  # (time, distance to goal, step ms median), last HISTORY_S

    @property
    def goal(self) -> list[float] | None:
        return self.status.get("goal")

    @property
    def mode(self) -> str:
        if not self.connected:
            return "disconnected"
        return str(self.status.get("mode", "unknown"))


def _finite(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _points(value: Any, where: str, ndim: int) -> np.ndarray:
    """A finite float array `(..., 2)` with `ndim` axes from an array or nested lists; BridgeError otherwise."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise BridgeError(f"{where}: expected numbers of shape (..., 2), got {type(value).__name__} ({exc})") from None
    if arr.ndim != ndim or arr.shape[-1] != 2 or arr.size == 0:
        raise BridgeError(f"{where}: expected an array of {ndim} axes ending in 2, got shape {list(arr.shape)}")
    if not np.isfinite(arr).all():
        raise BridgeError(f"{where}: holds NaN or inf, expected finite numbers")
    return arr


class ViewCore:
    """Per-robot state and the fleet frames' rate limits (see the module docstring).

    robots: `(id, url)` per robot, in display order; `id` None: learned from the robot's `info`.
    bounds: the arena `(xmin, xmax, ymin, ymax)` in metres, or None when unknown (goals are then not checked).
    obstacles: the scene's obstacles (`{shape, center, size, radius}` maps), shown with the robots' own.
    """

    def __init__(
        self,
        robots: list[tuple[int | str | None, str]],
        bounds: tuple[float, float, float, float] | None = None,
        obstacles: list[dict[str, Any]] | None = None,
        rates: tuple[float, float, float] = (STATE_HZ, PARTICLES_HZ, STATUS_HZ),
    ) -> None:
        if not robots:
            raise ViewError("no robots to view: give robot URLs, a fleet file or a replay folder")
        if bounds is not None:
            xmin, xmax, ymin, ymax = (float(v) for v in bounds)
            if not (all(map(math.isfinite, (xmin, xmax, ymin, ymax))) and xmin < xmax and ymin < ymax):
                raise ViewError(f"arena bounds must be finite with xmin < xmax and ymin < ymax, got {list(bounds)}")
            bounds = (xmin, xmax, ymin, ymax)
        self.bounds = bounds
        self.obstacles = list(obstacles or [])
        self.robots: dict[str, RobotState] = {}
        for i, (rid, url) in enumerate(robots):
            key = f"r{i}"
            self.robots[key] = RobotState(key, url if rid is None else rid, url)
        ids = [r.id for r in self.robots.values()]
        if len(set(map(str, ids))) != len(ids):
            raise ViewError(f"robot ids must be unique, got {ids}")
        self.periods = {"fleet/state": 1 / rates[0], "fleet/particles": 1 / rates[1], "fleet/status": 1 / rates[2]}
        self._dirty = dict.fromkeys(self.periods, True)
        self._last_sent = dict.fromkeys(self.periods, -math.inf)
        self.sent = dict.fromkeys(self.periods, 0)
        self.t = 0.0  # the time shown (the caller's clock; replay time in a replay)

    # -- input from the robots -----------------------------------------------------------------------

    def robot(self, robot_id: int | str) -> RobotState:
        """The robot pages call `robot_id` (an int or its string form); ViewError naming the known ones."""
        for r in self.robots.values():
            if r.id == robot_id or str(r.id) == str(robot_id):
                return r
        known = ", ".join(str(r.id) for r in self.robots.values())
        raise ViewError(f"unknown robot {robot_id!r}, known robots: {known}")

    def _bad(self, r: RobotState, text: str) -> None:
        r.invalid += 1
        r.last_error = text

    def on_link(self, key: str, connected: bool, reconnects: int = 0, error: str | None = None) -> None:
        """The connection to robot `key` came up or went down (`error`: why it is down)."""
        r = self.robots[key]
        if connected != r.connected or reconnects != r.reconnects or error != r.link_error:
            r.connected, r.reconnects, r.link_error = connected, reconnects, error
            self._touch("fleet/state", "fleet/status")

    def on_info(self, key: str, info: Any) -> None:
        """The robot's `info`: its `robot_id` (when the fleet did not name it), radius and obstacles."""
        r = self.robots[key]
        if not isinstance(info, dict):
            return self._bad(r, f"info: expected a map, got {type(info).__name__}")
        rid = info.get("robot_id")
        if r.id == r.url and isinstance(rid, int) and not isinstance(rid, bool):
            if any(o.id == rid for o in self.robots.values() if o is not r):
                self._bad(r, f"info: robot id {rid} at {r.url} is already taken by another robot")
            else:
                r.id = rid
        radius = info.get("robot_radius")
        if _finite(radius) and 0 < radius < 5:
            r.radius = float(radius)
        obstacles = info.get("obstacles")
        if isinstance(obstacles, list):
            r.obstacles = [o for o in obstacles if _obstacle_ok(o)]
        self._touch("fleet/state", "fleet/status")
        return None

    def on_pose(self, key: str, msg: Any, now: float) -> None:
        """A `pose` message `{t, x, y, theta}` (metres, radians)."""
        r = self.robots[key]
        if not (isinstance(msg, dict) and all(_finite(msg.get(k)) for k in ("x", "y", "theta"))):
            return self._bad(r, f"pose: expected finite x, y, theta, got {_short(msg)}")
        r.pose = (float(msg["x"]), float(msg["y"]), float(msg["theta"]))
        r.pose_at = now
        r.received["pose"] += 1
        self._touch("fleet/state")
        return None

    def on_plan(self, key: str, msg: Any, now: float) -> None:
        """A `plan` message: `positions` `(T+1, 2)` of the tracked trajectory."""
        r = self.robots[key]
        try:
            if not isinstance(msg, dict):
                raise BridgeError(f"plan: expected a map, got {type(msg).__name__}")
            r.plan = _points(msg.get("positions"), "plan.positions", 2)[:MAX_PARTICLE_STATES]
        except BridgeError as exc:
            return self._bad(r, str(exc))
        r.received["plan"] += 1
        self._touch("fleet/state")
        return None

    def on_belief(self, key: str, msg: Any, now: float) -> None:
        """A `belief` summary: its `positions` `(M, T+1, 2)` are the particles' trajectories."""
        r = self.robots[key]
        try:
            if not isinstance(msg, dict):
                raise BridgeError(f"belief: expected a map, got {type(msg).__name__}")
            pos = _points(msg.get("positions"), "belief.positions", 3)
        except BridgeError as exc:
            return self._bad(r, str(exc))
        pos = pos[:MAX_PARTICLES, :MAX_PARTICLE_STATES]
        r.particles = np.rint(pos * 1000.0).astype(np.int32)
        r.received["belief"] += 1
        self._touch("fleet/particles")
        return None

    def on_status(self, key: str, msg: Any, now: float) -> None:
        """The robot's `status` service answer (mode, goal, loop timing, neighbours, ...)."""
        r = self.robots[key]
        if not isinstance(msg, dict) or not isinstance(msg.get("mode"), str):
            return self._bad(r, f"status: expected a map with a 'mode' string, got {_short(msg)}")
        goal = msg.get("goal")
        if goal is not None and not (isinstance(goal, list | tuple) and len(goal) == 2 and all(map(_finite, goal))):
            return self._bad(r, f"status: goal must be null or [x, y], got {_short(goal)}")
        new = {k: msg.get(k) for k in STATUS_KEYS}
        if new.get("goal") is not None:
            new["goal"] = [float(v) for v in new["goal"]]
        pose = msg.get("pose")
        if r.received["pose"] == 0 and isinstance(pose, list | tuple) and len(pose) == 3 and all(map(_finite, pose)):
            r.pose = (float(pose[0]), float(pose[1]), float(pose[2]))  # no pose topic (yet): 1 Hz beats none
            r.pose_at = now
        r.status = new
        loop = new.get("loop") if isinstance(new.get("loop"), dict) else {}
        dist, step = new.get("distance_to_goal"), loop.get("step_ms_median")
        r.history.append((now, float(dist) if _finite(dist) else None, float(step) if _finite(step) else None))
        while r.history and r.history[0][0] < now - HISTORY_S:
            r.history.popleft()
        r.received["status"] += 1
        self._touch("fleet/state", "fleet/status")
        return None

    def note_error(self, key: str, text: str) -> None:
        """A command to the robot failed: kept as its `last_error` (shown in its panel)."""
        self.robots[key].last_error = text
        self._touch("fleet/status")

    # -- commands ---------------------------------------------------------------------------------------

    def check_goal(self, robot_id: int | str, x: Any, y: Any) -> RobotState:
        """The robot a goal at (x, y) may go to; ViewError when it is unknown or the goal is outside the arena."""
        r = self.robot(robot_id)
        if not (_finite(x) and _finite(y)):
            raise ViewError(f"goal must be two finite numbers x, y, got {_short(x)}, {_short(y)}")
        if self.bounds is not None:
            xmin, xmax, ymin, ymax = self.bounds
            margin = r.radius
            if not (xmin + margin <= x <= xmax - margin and ymin + margin <= y <= ymax - margin):
                raise ViewError(
                    f"goal ({x:.2f}, {y:.2f}) for robot {r.id} is outside the arena: the robot's centre must stay "
                    f"within x {xmin + margin:.2f} to {xmax - margin:.2f} and y {ymin + margin:.2f} to "
                    f"{ymax - margin:.2f} m"
                )
        return r

    def targets(self, robot: Any) -> list[RobotState]:
        """The robots a stop / resume for `robot` (an id or "all") goes to."""
        if robot == "all":
            return list(self.robots.values())
        return [self.robot(robot)]

    # -- output: the fleet frames ---------------------------------------------------------------------

    def _touch(self, *topics: str) -> None:
        for t in topics:
            self._dirty[t] = True

    def due(self, now: float) -> list[tuple[str, dict[str, Any]]]:
        """The fleet frames to publish now: each changed one whose period since its last frame has passed."""
        out = []
        for topic, period in self.periods.items():
            if self._dirty[topic] and now - self._last_sent[topic] >= period:
                self._dirty[topic] = False
                self._last_sent[topic] = now
                self.sent[topic] += 1
                out.append((topic, self.frame(topic, now)))
        return out

    def next_due(self) -> float | None:
        """When the next changed frame may go out (None: nothing changed)."""
        times = [self._last_sent[t] + p for t, p in self.periods.items() if self._dirty[t]]
        return min(times) if times else None

    def resend(self) -> None:
        """Mark every frame changed (a page just subscribed and should not wait for news)."""
        self._touch(*self.periods)

    def frame(self, topic: str, now: float) -> dict[str, Any]:
        if topic == "fleet/state":
            return self.state_msg(now)
        if topic == "fleet/particles":
            return self.particles_msg()
        return self.status_msg(now)

    def state_msg(self, now: float) -> dict[str, Any]:
        robots = []
        for r in self.robots.values():
            x, y, theta = r.pose if r.pose is not None else (None, None, None)
            robots.append(
                {
                    "id": r.id,
                    "x": x,
                    "y": y,
                    "theta": theta,
                    "goal": r.goal,
                    "mode": r.mode,
                    "connected": r.connected,
                    "radius": r.radius,
                    "plan": None if r.plan is None else np.round(r.plan, 3),
                    "pose_age_s": None if r.pose is None else max(0.0, now - r.pose_at),
                }
            )
        return {"t": self.t, "robots": robots}

    def particles_msg(self) -> dict[str, Any]:
        """Particles as int32 millimetres `(M, T+1, 2)` per robot: integers are short to write and parse."""
        return {"robots": [{"id": r.id, "mm": r.particles} for r in self.robots.values() if r.particles is not None]}

    def status_msg(self, now: float) -> dict[str, Any]:
        robots = []
        for r in self.robots.values():
            robots.append(
                {
                    "id": r.id,
                    "url": r.url,
                    "connected": r.connected,
                    "reconnects": r.reconnects,
                    "link_error": r.link_error,
                    "invalid": r.invalid,
                    "last_error": r.last_error,
                    "received": dict(r.received),
                    **{k: r.status.get(k) for k in STATUS_KEYS},
                    "mode": r.mode,
                    "history": [[round(now - t, 2), d, st] for t, d, st in r.history],  # [age s, m, ms]
                }
            )
        return {"t": self.t, "robots": robots}

    def scene_msg(self) -> dict[str, Any]:
        """The arena, the obstacles (the scene's and every robot's own, without duplicates) and the robots."""
        obstacles, seen = [], set()
        for o in [*self.obstacles, *(o for r in self.robots.values() for o in r.obstacles)]:
            k = repr(sorted(o.items()))
            if k not in seen:
                seen.add(k)
                obstacles.append(o)
        return {
            "bounds": None if self.bounds is None else list(self.bounds),
            "obstacles": obstacles,
            "robots": [{"id": r.id, "url": r.url, "radius": r.radius} for r in self.robots.values()],
        }


def _obstacle_ok(o: Any) -> bool:
    if not (isinstance(o, dict) and o.get("shape") in ("rectangle", "circle")):
        return False
    c = o.get("center")
    if not (isinstance(c, list | tuple) and len(c) == 2 and all(map(_finite, c))):
        return False
    if o["shape"] == "circle":
        return _finite(o.get("radius")) and o["radius"] > 0
    s = o.get("size")
    return isinstance(s, list | tuple) and len(s) == 2 and all(_finite(v) and v > 0 for v in s)


def _short(value: Any, n: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= n else text[: n - 3] + "..."
