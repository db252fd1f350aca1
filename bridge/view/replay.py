"""Replay of a finished loopback swarm run (`steinswarm view --replay swarm_out/`): no robot needed.

A run folder holds, per robot, its config (`robotN.toml`: goal, obstacles) and its LCM log (`robotN.lcmlog`,
whose `SLAM_POSE` messages are the simulator's world-frame pose at 10 Hz), plus `metrics.json` (each agent's
loop timing) and, from `steinswarm swarm` of this version on, `scene.json` (the arena bounds). `Replay` holds
those tracks and a play head; `feed(core, now)` hands the poses at the play head to a `ViewCore` as if they had
come from robots. Loading is the only I/O.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from bridge.errors import BridgeError

POSE_CHANNEL = "SLAM_POSE"


class ReplayError(BridgeError):
    """A run folder that cannot be replayed (missing or unreadable files), naming the file."""


class Replay:
    """Tracks `{id: (times (N,), poses (N, 3))}` (times in s from the run's first pose), goals, obstacles,
    bounds, and a play head (`play`, `pause`, `seek`; `now` in the caller's clock)."""

    def __init__(
        self,
        tracks: dict[int, tuple[np.ndarray, np.ndarray]],
        goals: dict[int, list[float] | None],
        obstacles: list[dict[str, Any]],
        bounds: tuple[float, float, float, float] | None,
        loops: dict[int, dict[str, Any]] | None = None,
        source: str = "replay",
    ) -> None:
        if not tracks:
            raise ReplayError(f"{source}: no robot tracks to replay")
        self.tracks, self.goals, self.obstacles, self.loops = tracks, goals, obstacles, loops or {}
        self.source = source
        self.duration = max(float(t[-1]) for t, _ in tracks.values())
        if bounds is None:
            allp = np.concatenate([p[:, :2] for _, p in tracks.values()])
            lo, hi = allp.min(0) - 0.4, allp.max(0) + 0.4
            bounds = (float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))
        self.bounds = bounds
        self.playing = False
        self._t = 0.0  # play head when paused, or at `_since` when playing
        self._since = 0.0
        self._status_t = -math.inf  # play head of the last status handed to the view

    @classmethod
    def load(cls, folder: str | Path) -> Replay:
        """A run folder of `steinswarm swarm` (see the module docstring); ReplayError naming what is missing."""
        folder = Path(folder)
        if not folder.is_dir():
            raise ReplayError(f"replay folder {str(folder)!r} does not exist")
        logs = sorted(folder.glob("robot*.lcmlog"), key=lambda p: _robot_number(p.name))
        if not logs:
            raise ReplayError(f"{folder}: no robotN.lcmlog files (written by `steinswarm swarm --out {folder}`)")
        raw, goals, obstacles = {}, {}, []
        for log in logs:
            rid = _robot_number(log.name)
            raw[rid] = read_poses(log)
            cfg_path = folder / f"robot{rid}.toml"
            goals[rid] = None
            if cfg_path.exists():
                try:
                    cfg = tomllib.loads(cfg_path.read_text())
                except (OSError, tomllib.TOMLDecodeError) as exc:
                    raise ReplayError(f"{cfg_path}: {exc}") from None
                goal = cfg.get("goal")
                goals[rid] = [float(goal[0]), float(goal[1])] if isinstance(goal, list) and len(goal) == 2 else None
                for o in cfg.get("obstacles", []):
                    o = dict(o)
                    if o not in obstacles:
                        obstacles.append(o)
        t0 = min(float(t[0]) for t, _ in raw.values())
        tracks = {rid: (t - t0, p) for rid, (t, p) in raw.items()}
        bounds = None
        scene = folder / "scene.json"
        if scene.exists():
            try:
                b = json.loads(scene.read_text()).get("bounds")
                bounds = tuple(float(v) for v in b) if isinstance(b, list) and len(b) == 4 else None
            except (OSError, ValueError) as exc:
                raise ReplayError(f"{scene}: {exc}") from None
        loops = {}
        metrics = folder / "metrics.json"
        if metrics.exists():
            try:
                for a in json.loads(metrics.read_text()).get("agents", []):
                    loops[int(a["id"])] = {k: a.get(k) for k in ("step_ms_median", "step_ms_p95", "missed_deadlines")}
            except (OSError, ValueError, KeyError, TypeError, AttributeError):
                loops = {}
        return cls(tracks, goals, obstacles, bounds, loops, str(folder))

    # -- the play head ---------------------------------------------------------------------------------

    def time(self, now: float) -> float:
        t = self._t + (now - self._since if self.playing else 0.0)
        return min(max(t, 0.0), self.duration)

    def play(self, now: float) -> None:
        t = self.time(now)
        self._t, self._since = (0.0 if t >= self.duration else t), now
        self.playing = True

    def pause(self, now: float) -> None:
        self._t, self.playing = self.time(now), False

    def seek(self, t: float, now: float) -> None:
        if not math.isfinite(t):
            raise ReplayError(f"seek: t must be a finite number of seconds, got {t}")
        self._t, self._since = min(max(t, 0.0), self.duration), now

    def state(self, now: float | None = None) -> dict[str, Any]:
        return {"duration": self.duration, "t": self._t if now is None else self.time(now), "playing": self.playing}

    # -- into the view ---------------------------------------------------------------------------------

    def robots(self) -> list[tuple[int, str]]:
        return [(rid, f"{self.source} (robot {rid})") for rid in sorted(self.tracks)]

    def pose_at(self, rid: int, t: float) -> tuple[float, float, float]:
        times, poses = self.tracks[rid]
        x = float(np.interp(t, times, poses[:, 0]))
        y = float(np.interp(t, times, poses[:, 1]))
        i = int(np.clip(np.searchsorted(times, t), 0, len(times) - 1))
        return x, y, float(poses[i, 2])

    def feed(self, core: Any, now: float) -> None:
        """Hand the poses at the play head to `core` (a `ViewCore` built from `robots()`)."""
        t = self.time(now)
        if self.playing and t >= self.duration:
            self.pause(now)
        if core.t == t and core.sent["fleet/state"] > 0:
            return
        core.t = t
        for key, r in core.robots.items():
            rid = int(r.id)
            x, y, th = self.pose_at(rid, t)
            core.on_link(key, True)
            core.on_pose(key, {"x": x, "y": y, "theta": th}, now)
            goal = self.goals.get(rid)
            dist = None if goal is None else math.hypot(x - goal[0], y - goal[1])
            mode = "replay" if dist is None or dist > 0.15 else "arrived"
            if r.status.get("mode") != mode or r.status.get("goal") != goal or abs(t - self._status_t) >= 1:
                core.on_status(
                    key, {"mode": mode, "goal": goal, "distance_to_goal": dist, "loop": self.loops.get(rid)}, now
                )
        if abs(t - self._status_t) >= 1:
            self._status_t = t


def read_poses(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """`(times (N,), poses (N, 3))` of the `SLAM_POSE` messages in an LCM log (event times in seconds)."""
    try:
        import lcm

        from hw.mbot_lcm_msgs import pose2D_t
    except ImportError as exc:  # lcm is a base dependency; a broken install still gets a clear line
        raise ReplayError(f"reading {path} needs the lcm package: {exc}") from None
    times, poses = [], []
    try:
        log = lcm.EventLog(str(path), "r")
    except (OSError, ValueError) as exc:
        raise ReplayError(f"{path}: cannot open as an LCM log: {exc}") from None
    try:
        for event in log:
            if event.channel != POSE_CHANNEL:
                continue
            try:
                m = pose2D_t.decode(event.data)
            except (ValueError, OSError):
                continue
            if all(map(math.isfinite, (m.x, m.y, m.theta))):
                times.append(event.timestamp / 1e6)
                poses.append((m.x, m.y, m.theta))
    finally:
        log.close()
    if len(times) < 2:
        raise ReplayError(f"{path}: fewer than 2 {POSE_CHANNEL} poses in the log, nothing to replay")
    order = np.argsort(times, kind="stable")
    return np.asarray(times, np.float64)[order], np.asarray(poses, np.float64)[order]


def _robot_number(name: str) -> int:
    m = re.match(r"robot(\d+)\.", name)
    if m is None:
        raise ReplayError(f"{name}: expected a file named robotN.lcmlog")
    return int(m.group(1))
