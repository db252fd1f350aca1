"""The planning simulator and its metrics: steps all robots with one controller, records as it goes, checks
robot-robot collisions and obstacle penetration, stops when every robot has arrived or at the time limit.

Robots are double integrators (state [px, py, vx, vy], control = acceleration) with the paper's limits: the
acceleration is clipped to norm 5 and the velocity to norm 3 (`simulate(limits=...)` sets others); start at rest;
no noise. The planners' costs bound speed and acceleration more tightly (soft bounds 2 m/s and 3 m/s^2,
`runtime.problem.CostWeights`); the metrics say how long each robot drove beyond them.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from experiments.planning.scenes import Scene

MAX_ACCEL = 5.0
MAX_SPEED = 3.0
# the costs' soft bounds (CostWeights.max_speed, .max_control), with 2 % for the penalty's give
SPEED_BOUND = 2.0
ACCEL_BOUND = 3.0
BOUND_TOLERANCE = 1.02
SETTLE_SPEED = 0.25  # the run ends once every robot is within tolerance and slower than this


class Controller(Protocol):
    """What the simulator drives: one controller plans for all robots of a scene (centralized or not)."""

    name: str

    def reset(self, scene: Scene, starts: np.ndarray, goals: np.ndarray, seed: int) -> None:
        """starts `(R, 4)` (at rest), goals `(R, 2)`."""

    def act(self, states: np.ndarray) -> np.ndarray:
        """states `(R, 4)` -> accelerations `(R, 2)`."""


def clip_norm(x: np.ndarray, limit: float) -> np.ndarray:
    n = np.linalg.norm(x, axis=-1, keepdims=True)
    return x * np.minimum(1.0, limit / np.maximum(n, 1e-12))


def step_double_integrator(
    x: np.ndarray, u: np.ndarray, dt: float, max_accel: float = MAX_ACCEL, max_speed: float = MAX_SPEED
) -> np.ndarray:
    """One simulator step with the limits (the paper's by default); exact zero-order hold where none is hit."""
    u = clip_norm(u, max_accel)
    v = x[:, 2:]
    v_new = clip_norm(v + dt * u, max_speed)
    p_new = x[:, :2] + 0.5 * dt * (v + v_new)
    return np.concatenate([p_new, v_new], 1)


def obstacle_clearance(scene: Scene, p: np.ndarray) -> np.ndarray:
    """Distance from each robot centre to the nearest obstacle surface (negative inside): `(R, 2) -> (R,)`."""
    out = np.full(p.shape[0], np.inf)
    for o in scene.obstacles:
        d = p - np.asarray(o.center)
        if o.shape == "circle":
            sd = np.linalg.norm(d, axis=1) - o.radius
        else:
            q = np.abs(d) - np.asarray(o.size) / 2
            sd = np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)
        out = np.minimum(out, sd)
    return out


@dataclass
class Record:
    """Everything one run produced, filled in as it goes."""

    scene: str
    method: str
    seed: int
    dt: float
    states: list[np.ndarray] = field(default_factory=list)  # each (R, 4)
    step_ms: list[float] = field(default_factory=list)
    collided: np.ndarray | None = None  # R bool
    min_separation: np.ndarray | None = None  # R
    min_clearance: np.ndarray | None = None  # R: obstacle surface to robot centre
    time_to_goal: list[float | None] = field(default_factory=list)
    collision_events: int = 0
    plans: list[np.ndarray] = field(default_factory=list)  # optional (R, T+1, 2) per step, for animations

    def trajectory(self) -> np.ndarray:
        return np.stack(self.states)  # K R 4


def simulate(
    scene: Scene,
    controller: Controller,
    seed: int = 0,
    time_limit: float | None = None,
    progress: Callable[[int, float, np.ndarray], None] | None = None,
    record_plans: bool = False,
    limits: tuple[float, float] = (MAX_ACCEL, MAX_SPEED),
) -> Record:
    """Run one episode; `progress(step, sim_time, distances)` is called every 50 steps; `limits`: the robots'
    (acceleration, speed) norms, the paper's by default."""
    max_accel, max_speed = limits
    if not (max_accel > 0 and max_speed > 0 and np.isfinite(max_accel) and np.isfinite(max_speed)):
        raise ValueError(f"limits must be two finite numbers > 0 (acceleration, speed), got {limits!r}")
    r = scene.num_robots
    dt = scene.dt
    limit = scene.time_limit if time_limit is None else time_limit
    goals = np.asarray(scene.goals, dtype=np.float64)
    x = np.zeros((r, 4))
    x[:, :2] = np.asarray(scene.starts, dtype=np.float64)
    controller.reset(scene, x.copy(), goals, seed)
    rec = Record(scene.name, controller.name, seed, dt, states=[x.copy()])
    rec.collided = np.zeros(r, dtype=bool)
    rec.min_separation = np.full(r, np.inf)
    rec.min_clearance = obstacle_clearance(scene, x[:, :2])
    rec.time_to_goal = [None] * r
    touching = np.zeros((r, r), dtype=bool)
    steps = round(limit / dt)
    iu = np.triu_indices(r, 1)
    for k in range(1, steps + 1):
        t0 = time.perf_counter()
        u = np.asarray(controller.act(x.copy()), dtype=np.float64)
        rec.step_ms.append((time.perf_counter() - t0) * 1e3)
        if record_plans and hasattr(controller, "plan"):
            rec.plans.append(controller.plan())
        if u.shape != (r, 2) or not np.isfinite(u).all():
            raise RuntimeError(f"controller {controller.name} returned {u.shape} or non-finite controls")
        x = step_double_integrator(x, u, dt, max_accel, max_speed)
        rec.states.append(x.copy())
        p = x[:, :2]
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
        np.fill_diagonal(d, np.inf)
        rec.min_separation = np.minimum(rec.min_separation, d.min(1))
        hit = d <= 2 * scene.robot_radius
        rec.collision_events += int((hit & ~touching)[iu].sum())  # new contacts this step
        touching = hit
        rec.collided |= hit.any(1)
        rec.min_clearance = np.minimum(rec.min_clearance, obstacle_clearance(scene, p))
        dist = np.linalg.norm(p - goals, axis=1)
        for i in np.nonzero(dist <= scene.goal_tolerance)[0]:
            if rec.time_to_goal[i] is None:
                rec.time_to_goal[i] = k * dt
        if progress is not None and k % 50 == 0:
            progress(k, k * dt, dist)
        speed = np.linalg.norm(x[:, 2:], axis=1)
        if (dist <= scene.goal_tolerance).all() and (speed < SETTLE_SPEED).all():
            break
    return rec


def robot_metrics(scene: Scene, rec: Record) -> list[dict]:
    """Per robot: reached (within tolerance at the end, never collided), time to goal, path length, final distance,
    minimum separation, collided, obstacle penetration (robot body overlapping an obstacle), and how it honoured
    the costs' soft bounds: top speed and acceleration, and the time spent above 1.02 x each bound."""
    traj = rec.trajectory()  # K R 4
    goals = np.asarray(scene.goals)
    steps = np.linalg.norm(np.diff(traj[:, :, :2], axis=0), axis=-1)  # K-1 R
    speed = np.linalg.norm(traj[:, :, 2:], axis=-1)  # K R
    accel = np.linalg.norm(np.diff(traj[:, :, 2:], axis=0), axis=-1) / rec.dt  # K-1 R: as executed (clipped)
    final = np.linalg.norm(traj[-1, :, :2] - goals, axis=1)
    out = []
    for i in range(scene.num_robots):
        reached = bool(final[i] <= scene.goal_tolerance and not rec.collided[i])
        out.append(
            {
                "reached": reached,
                "time_to_goal": rec.time_to_goal[i] if reached else None,
                "path_length": float(steps[:, i].sum()),
                "final_distance": float(final[i]),
                "min_separation": float(rec.min_separation[i]),
                "collided": bool(rec.collided[i]),
                "min_obstacle_clearance": float(rec.min_clearance[i]),
                "hit_obstacle": bool(rec.min_clearance[i] < scene.robot_radius),
                "max_speed": float(speed[:, i].max()),
                "max_accel": float(accel[:, i].max()) if len(accel) else 0.0,
                "time_over_speed_bound": float((speed[1:, i] > BOUND_TOLERANCE * SPEED_BOUND).sum() * rec.dt),
                "time_over_accel_bound": float((accel[:, i] > BOUND_TOLERANCE * ACCEL_BOUND).sum() * rec.dt),
            }
        )
    return out


def run_summary(scene: Scene, rec: Record) -> dict:
    """The JSON object of one run (the schema of `steinswarm plan`'s results.json, docs/planning.md)."""
    ms = np.asarray(rec.step_ms) if rec.step_ms else np.zeros(1)
    robots = robot_metrics(scene, rec)
    return {
        "scene": rec.scene,
        "method": rec.method,
        "seed": rec.seed,
        "step_ms_median": float(np.median(ms)),
        "step_ms_max": float(ms.max()),
        "step_ms_mean": float(ms.mean()),
        "steps": len(rec.step_ms),
        "sim_time": len(rec.step_ms) * rec.dt,
        "all_reached": all(r["reached"] for r in robots),
        "collision_events": rec.collision_events,
        "robots": robots,
    }


THRESHOLDS = np.linspace(0.0, 1.5, 31)


def pass_rate(runs: list[dict], thresholds: np.ndarray = THRESHOLDS) -> np.ndarray:
    """Fraction of robots (over all runs) whose final distance is within each threshold and never collided."""
    fd = np.array([r["final_distance"] for run in runs for r in run["robots"]])
    ok = np.array([not r["collided"] for run in runs for r in run["robots"]])
    if fd.size == 0:
        return np.zeros_like(thresholds)
    return ((fd[None, :] <= thresholds[:, None]) & ok[None, :]).mean(1)
