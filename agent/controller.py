"""Closed-loop velocity tracking of a planned trajectory (pure; the agent runs it faster than the planner).

The plan is a position trajectory `p_k` at times `t0 + k dt`, k = 0..T. At time t the command is

    v = v_ff(t) + gain * (p_ref(t) - p)      clamped to |v| <= max_speed

with p_ref the plan linearly interpolated at t and v_ff the velocity of the plan's segment containing t (the
planned control). Past the plan's end the reference holds the last state with no feed-forward, so a robot whose
planner stalls slows to a stop at its last planned position instead of driving on. Within `goal_tolerance` of
the goal, with the plan also ending there, it commands zero (no dithering at the goal).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Tracker:
    gain: float = 2.0  # 1/s
    max_speed: float = 0.5  # m/s
    goal_tolerance: float = 0.1  # m
    max_plan_age: float | None = None  # s past t0 after which the plan is not followed at all (None: horizon end)

    def reference(self, plan: np.ndarray, t0: float, dt: float, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Reference position and feed-forward velocity of `plan` `(T+1, 2)` at time t: `((2,), (2,))`."""
        steps = plan.shape[0] - 1
        tau = (t - t0) / dt
        if tau >= steps:
            return plan[-1].copy(), np.zeros(2)
        tau = max(tau, 0.0)
        i = min(math.floor(tau), steps - 1)
        seg = plan[i + 1] - plan[i]  # 2
        return plan[i] + (tau - i) * seg, seg / dt

    def command(
        self,
        plan: np.ndarray,
        t0: float,
        dt: float,
        t: float,
        pose: tuple[float, float],
        goal: tuple[float, float] | None = None,
    ) -> np.ndarray:
        """World-frame velocity `(2,)` to send at time t from the current position `pose`."""
        p = np.asarray(pose[:2], dtype=np.float64)
        limit = self.max_plan_age if self.max_plan_age is not None else dt * (plan.shape[0] - 1)
        if not np.isfinite(plan).all() or t - t0 > limit:
            return np.zeros(2)
        if goal is not None:
            g = np.asarray(goal, dtype=np.float64)
            if np.linalg.norm(p - g) < self.goal_tolerance and np.linalg.norm(plan[-1] - g) < 2 * self.goal_tolerance:
                return np.zeros(2)
        ref, ff = self.reference(np.asarray(plan, dtype=np.float64), t0, dt, t)
        v = ff + self.gain * (ref - p)  # 2
        speed = float(np.linalg.norm(v))
        if speed > self.max_speed:
            v = v * (self.max_speed / speed)
        return v


def guard(v: np.ndarray, position: np.ndarray, others: np.ndarray, clearance: float, tau: float) -> np.ndarray:
    """The velocity `v` `(2,)` with, for each other robot at `others` `(L, 2)`, the part that closes on it faster
    than `(d - clearance) / tau` removed (d: the centre distance; nothing is removed from a motion away or
    sideways). Both robots of a pair doing this close the gap at most exponentially, with time constant tau / 2,
    down to `clearance`: a last line below the planner for a crowd that presses two robots together. The
    limits are applied nearest first, in two passes (a projection onto one can break another), and what still
    breaks one is scaled down until none does (standing still breaks none). Returns `v` itself when nothing was
    removed."""
    if len(others) == 0:
        return v
    gap = np.asarray(others, dtype=np.float64) - np.asarray(position, dtype=np.float64)[None]  # L 2
    d = np.sqrt((gap**2).sum(-1))  # L
    near = np.nonzero((d > 1e-9) & (d < clearance + float(np.linalg.norm(v)) * tau))[0]
    if near.size == 0:
        return v
    near = near[np.argsort(d[near])]
    n, allowed = gap[near] / d[near, None], np.maximum(d[near] - clearance, 0.0) / tau  # K 2, K
    out = np.array(v, dtype=np.float64)
    changed = False
    for _ in range(2):
        for k in range(len(near)):
            excess = float(out @ n[k]) - allowed[k]
            if excess > 0:
                out -= excess * n[k]
                changed = True
    closing = n @ out  # K
    over = closing > allowed + 1e-12
    if over.any():  # robots on several sides: slow down until every limit holds (standing still meets them all)
        out *= float(np.min(allowed[over] / closing[over]))
    return out if changed else v


def limit_accel(v: np.ndarray, last: np.ndarray, dt: float, max_accel: float) -> np.ndarray:
    """The command `v` `(2,)` when it is within `max_accel * dt` (m/s) of the last command `last`, else the
    velocity that far from `last` towards `v`: a velocity that changes at most at the rate a robot can follow and
    its neighbours can predict from its plan. A stop (`v` all zero) is not limited: braking is always allowed.
    Returns `v` itself when it is not changed."""
    dv = np.asarray(v, dtype=np.float64) - last
    norm = float(np.sqrt(dv @ dv))
    step = max_accel * dt
    if norm <= step or not np.any(v):
        return v
    return last + dv * (step / norm)
