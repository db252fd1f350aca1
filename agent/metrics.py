"""Metrics of a loopback swarm run, from the simulators' true poses: pure functions of the tracks.

A robot reached its goal when its true position came within `GOAL_TOLERANCE`; it collided when its centre came
within two MBot radii of another robot's.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from agent.errors import AgentError

ROBOT_RADIUS = 0.1025  # m, MBot (sim_hw.mbot.MBOT_RADIUS)
GOAL_TOLERANCE = 0.15  # m: the monitor's "reached" (the agents stop tracking within 0.1 m)
STOP_SPEED = 0.05  # m/s: below this away from the goal counts as a stop
REVERSAL_ANGLE = math.pi / 2  # rad: a turn of the direction of motion sharper than this counts as a reversal


def heading_reversals(p: np.ndarray, rate: float) -> int:
    """Heading reversals of a track `(G, 2)` sampled at `rate` Hz: turns of the direction of motion by more than
    `REVERSAL_ANGLE` between consecutive 0.25 s displacements while moving, the back-and-forth wiggle of a plan
    that flips between particles. (The smoothness of the commands themselves, RMS acceleration and jerk, is
    measured by the agent: `agent.core.CommandStats`; the monitor's pose samples are too irregular for a third
    derivative.)"""
    w = max(round(0.25 * rate), 1)
    if len(p) < 2 * w + 1:
        return 0
    d = p[w::w] - p[:-w:w]  # displacements over 0.25 s windows
    length = np.linalg.norm(d, axis=-1)
    fast = length >= STOP_SPEED * w / rate
    both = fast[:-1] & fast[1:]
    cos = np.sum(d[:-1] * d[1:], -1)[both] / (length[:-1] * length[1:])[both]
    return int(np.sum(cos < math.cos(REVERSAL_ANGLE)))


def metrics(
    tracks: dict[int, np.ndarray],
    goals: dict[int, tuple[float, float]],
    t_start: float,
    t_end: float,
    tolerance: float = GOAL_TOLERANCE,
    radius: float = ROBOT_RADIUS,
    rate: float = 20.0,
) -> tuple[list[dict[str, Any]], np.ndarray, dict[int, np.ndarray]]:
    """Per-robot metrics from true-pose tracks (rows t, x, y), resampled on a common grid from t_start to t_end.

    Returns (robots, grid times relative to t_start, {id: positions on the grid (G, 2)}).
    min_separation is the smallest centre-to-centre distance to any other robot; collided: below 2 radius.
    """
    ids = sorted(tracks)
    grid = np.arange(t_start, t_end, 1.0 / rate)  # G
    grid = np.append(grid, t_end)  # the run ends at t_end: the final state is on the grid
    pos = {}
    for i in ids:
        tr = tracks[i]
        if len(tr) == 0:
            raise AgentError(f"no true pose of robot {i} was received")
        pos[i] = np.stack([np.interp(grid, tr[:, 0], tr[:, 1]), np.interp(grid, tr[:, 0], tr[:, 2])], -1)  # G 2
    allp = np.stack([pos[i] for i in ids])  # R G 2
    sep = np.linalg.norm(allp[:, None] - allp[None], axis=-1)  # R R G
    sep[np.arange(len(ids)), np.arange(len(ids))] = np.inf
    out = []
    for r, i in enumerate(ids):
        p = pos[i]
        d = np.linalg.norm(p - np.asarray(goals[i]), axis=-1)  # G
        within = np.nonzero(d < tolerance)[0]
        ttg = float(grid[within[0]] - t_start) if within.size else None
        step = np.linalg.norm(np.diff(p, axis=0), axis=-1)  # G-1
        speed = np.convolve(step * rate, np.ones(5) / 5, mode="same")  # G-1, smoothed over 0.25 s
        moving = speed >= STOP_SPEED
        away = d[1:] > tolerance
        started = np.cumsum(moving) > 0
        stops = int(np.sum(moving[:-1] & ~moving[1:] & away[1:] & started[1:]))
        min_sep = float(sep[r].min()) if len(ids) > 1 else math.inf
        straight = float(np.linalg.norm(np.asarray(goals[i]) - p[0]))
        out.append(
            {
                "id": i,
                "reached": ttg is not None,
                "time_to_goal": ttg,
                "path_length": float(step.sum()),
                # path length over the straight line from the start to the goal (None when they coincide)
                "path_ratio": float(step.sum()) / straight if straight > tolerance else None,
                "heading_reversals": heading_reversals(p, rate),
                "min_separation": min_sep if math.isfinite(min_sep) else None,
                "collided": bool(min_sep < 2 * radius),
                "stops": stops,
                "final_distance": float(d[-1]),
            }
        )
    return out, grid - t_start, pos


def stopped_after(track: np.ndarray, t_from: float, t_to: float, tol: float = 0.01) -> float | None:
    """Seconds from `t_from` until the robot of `track` (rows t, x, y) came to rest for the rest of (t_from, t_to]:
    the first sample after which every position stays within `tol` m of the last one before t_to (0 when it
    already stood at t_from); None without samples after t_from."""
    seg = track[(track[:, 0] > t_from) & (track[:, 0] <= t_to)]
    if len(seg) == 0:
        return None
    moved = np.hypot(seg[:, 1] - seg[-1, 1], seg[:, 2] - seg[-1, 2]) > tol
    if not moved.any():
        return 0.0
    last_moving = int(np.nonzero(moved)[0][-1])
    return round(float(seg[last_moving + 1, 0] - t_from) if last_moving + 1 < len(seg) else float(t_to - t_from), 3)


def run_line(result: dict[str, Any]) -> str:
    """The one-line report of a run's metrics: min separation (inf with one robot) and the time to goal of the last
    robot (inf when one did not arrive); a 0.0 stays 0.0."""
    robots, agents = result["robots"], result["agents"]
    ok = "all reached" if result["all_reached"] else "NOT all reached"
    col = "collision!" if result["any_collision"] else "no collision"
    sep = min((r["min_separation"] for r in robots if r["min_separation"] is not None), default=math.inf)
    ttg = max((math.inf if r["time_to_goal"] is None else r["time_to_goal"] for r in robots), default=math.inf)
    steps = [a["step_ms_median"] for a in agents if a["step_ms_median"] is not None]
    return (
        f"[{result['scene']}] seed {result['seed']}: {ok}, {col}, min separation {sep:.2f} m, "
        f"time to goal {ttg:.1f} s, step median {np.median(steps) if steps else float('nan'):.1f} ms"
    )
