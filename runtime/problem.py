"""The planning problem's constants as numpy arrays: cost weights, obstacles, the per-step schedule, the step model.

SVBP-MPC (paper section VI) plans against a fixed problem: the trajectory cost of paper Eq. 11 (goal, velocity,
control, bounds and obstacles, with weights that change linearly over the horizon), the collision factor of paper
Eq. 12, and linear robot dynamics. This module holds those constants, in numpy and with no torch, so that the
planning engine (`runtime.mpc`) and everything a robot runs can be imported without torch (which alone takes
~220 MB of a Raspberry Pi's memory). The readable torch forms (`runtime.costs`, `runtime.dynamics`) and the torch
backend (`runtime.mpc_torch`) read the same constants, converted with `torch.as_tensor`.

Conventions: obstacles are rounded boxes (center, half size, rounding radius): a rectangle has radius 0, a circle
half size 0, so one code path serves both. Flattened trajectories are time-major (x_0, y_0, x_1, y_1, ...).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from runtime.errors import GraphError


@dataclass(frozen=True)
class CostWeights:
    """The paper's planning cost settings (section VI, as its experiments ran them; docs/architecture.md)."""

    goal_running: float = 0.1  # ||p_k - goal||^2, k = 1..T-1
    goal_terminal: float = 6.0  # ||p_T - goal||^2
    velocity: float = 0.35  # ||v_k||^2
    control: float = 0.5  # ||u_k||^2
    control_rate: float = 0.0  # ||u_k - u_{k-1}||^2, k = 1..T-1: smooth plans (0 in the paper's experiments)
    max_speed: float = 2.0  # soft bound |v| <= max_speed
    max_control: float = 3.0  # soft bound |u| <= max_control
    bound_weight: float = 100.0  # w max(0, |v| - v_max)^2 (same for |u|)
    obstacle_weight: tuple[float, float] = (15000.0, 12500.0)  # w_k, linearly from first to last step
    obstacle_margin: float = 0.5
    obstacle_power: float = 1.3
    collision_alpha: tuple[float, float] = (500.0, 50.0)  # alpha_k, linearly from first to last step
    collision_beta: float = 0.3
    collision_radius: float = 0.7  # r; the paper states 0.5, its code used 0.7 (2 x 0.2 robot radius + 0.3)
    # rad: the robot-robot repulsion's gradient turned counter-clockwise by this angle (not in the paper; 0 there).
    # Equal and opposite for the two robots of a pair, so two robots meeting head-on both veer to their right (a
    # traffic rule). Decentralized robots plan on each other's belief of a step ago; without a rule, two robots
    # that start to dodge the same way each see the other's older plan on the far side and keep dodging together.
    collision_swirl: float = 0.0
    # rad: the obstacle cost's gradient turned counter-clockwise by this angle (not in the paper; 0 there). A robot
    # whose goal lies straight behind an obstacle (a standing robot, most often) is pushed round it on its right
    # instead of stopping in front of it, where the goal's pull and the obstacle's push cancel.
    obstacle_swirl: float = 0.0

    def __post_init__(self) -> None:
        if not (0 < self.collision_beta <= 1):
            raise GraphError(f"collision_beta must be in (0, 1], got {self.collision_beta!r}")
        if not self.collision_radius > 0:
            raise GraphError(f"collision_radius must be > 0, got {self.collision_radius!r}")
        if not self.obstacle_power >= 1:
            raise GraphError(f"obstacle_power must be >= 1, got {self.obstacle_power!r}")
        for name in ("collision_swirl", "obstacle_swirl"):
            if not abs(getattr(self, name)) < math.pi / 2:
                raise GraphError(f"{name} must be in (-pi/2, pi/2) rad, got {getattr(self, name)!r}")
        if not self.control_rate >= 0:
            raise GraphError(f"control_rate must be >= 0, got {self.control_rate!r}")


class Schedule(NamedTuple):
    """Per-coordinate weight vectors over the flattened horizon."""

    goal: np.ndarray  # 2(T+1): 2 w_k for the goal terms (k = 0 has weight 0)
    vel: np.ndarray  # 2Tv
    ctrl: np.ndarray  # 2T
    obstacle: np.ndarray  # T: w_k for k = 1..T
    alpha: np.ndarray  # T: alpha_k for k = 1..T


def schedule(w: CostWeights, horizon: int, vel_steps: int, dtype=np.float32) -> Schedule:
    """The weights of paper Eq. 11 and 12 per flattened coordinate (x and y share a weight; the quadratic terms
    carry the factor 2 of their gradient)."""
    t = horizon
    g = np.full(t + 1, w.goal_running)
    g[0] = 0.0
    g[t] = w.goal_terminal
    rep = lambda v: np.repeat(2.0 * np.asarray(v, dtype=np.float64), 2).astype(dtype)  # noqa: E731
    return Schedule(
        goal=rep(g),
        vel=rep(np.full(vel_steps, w.velocity)),
        ctrl=rep(np.full(t, w.control)),
        obstacle=np.linspace(*w.obstacle_weight, t).astype(dtype),
        alpha=np.linspace(*w.collision_alpha, t).astype(dtype),
    )


class Obstacles(NamedTuple):
    """Rounded boxes: rectangle = (center, half size, 0), circle = (center, 0, radius)."""

    center: np.ndarray  # O 2
    half: np.ndarray  # O 2
    radius: np.ndarray  # O

    @staticmethod
    def make(
        rectangles: Sequence[tuple[Sequence[float], Sequence[float]]] = (),
        circles: Sequence[tuple[Sequence[float], float]] = (),
        dtype=np.float32,
    ) -> Obstacles:
        """`rectangles`: (center, size = (width, height)); `circles`: (center, radius)."""
        c, h, r = [], [], []
        for center, size in rectangles:
            if len(center) != 2 or len(size) != 2 or min(size) <= 0:
                raise GraphError(f"rectangle needs a 2-D center and a positive 2-D size, got {center}, {size}")
            c.append(list(center))
            h.append([size[0] / 2, size[1] / 2])
            r.append(0.0)
        for center, radius in circles:
            if len(center) != 2 or not radius > 0:
                raise GraphError(f"circle needs a 2-D center and a positive radius, got {center}, {radius}")
            c.append(list(center))
            h.append([0.0, 0.0])
            r.append(float(radius))
        arr = lambda x, shape: np.array(x, dtype=dtype).reshape(shape)  # noqa: E731
        return Obstacles(arr(c, (-1, 2)), arr(h, (-1, 2)), arr(r, (-1,)))

    def with_circles(self, circles: Sequence[tuple[Sequence[float], float]]) -> Obstacles:
        """These obstacles and `circles` (center, radius) after them, in this dtype."""
        if not circles:
            return self
        more = Obstacles.make((), circles, self.center.dtype)
        return Obstacles(*(np.concatenate([a, b]) for a, b in zip(self, more, strict=True)))

    @staticmethod
    def from_specs(specs: Sequence[Any], dtype=np.float32) -> Obstacles:
        """Obstacles from rectangle / circle specs: objects with `shape` ("rectangle" or "circle"), `center`, and
        `size` (width, height) for a rectangle or `radius` for a circle, e.g. an agent config's `ObstacleSpec` or
        a scene's `Obstacle`. Rectangles come first, then circles, each in the given order."""
        for spec in specs:
            if getattr(spec, "shape", None) not in ("rectangle", "circle"):
                raise GraphError(
                    f"obstacle shape must be 'rectangle' or 'circle', got {getattr(spec, 'shape', spec)!r}"
                )
        rects = [(s.center, s.size) for s in specs if s.shape == "rectangle"]
        circles = [(s.center, s.radius) for s in specs if s.shape == "circle"]
        return Obstacles.make(rects, circles, dtype)

    def signed_distance(self, points) -> np.ndarray:
        """Signed distance of every point to every obstacle, positive outside: `(..., 2) -> (..., O)` (numpy; the
        torch form `runtime.costs.signed_distance` is the one the planner's cost is tested against)."""
        d = np.asarray(points, dtype=np.float64)[..., None, :] - self.center  # ... O 2
        q = np.abs(d) - self.half
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        return outside + np.minimum(q.max(-1), 0.0) - self.radius

    def astype(self, dtype) -> Obstacles:
        return Obstacles(*(np.ascontiguousarray(x, dtype=dtype) for x in self))

    def __len__(self) -> int:
        return self.center.shape[0]


class StepModel(NamedTuple):
    """One step of the linear dynamics, x' = A x + B u, on 4 states (zeros beyond the model's own), which is the
    fixed state size of the fused kernels (`runtime.fused`).

    Positions are the state's first two components; the velocities the costs see are the state's components 2:4
    after each step (`vel_is_state`, double integrator: v_1..v_T) or the controls themselves (single integrator).
    """

    a: np.ndarray  # 4 4
    b: np.ndarray  # 4 2
    vel_is_state: bool
    state_dim: int  # S: 4 (double integrator: px, py, vx, vy) or 2 (single integrator: px, py)


DYNAMICS = {  # accepted names -> the canonical one
    "double": "double",
    "double_integrator": "double",
    "single": "single",
    "single_integrator": "single",
    "velocity": "single",
}


def dynamics_kind(name: str) -> str:
    """The canonical name, "double" (acceleration control) or "single" (velocity control), of a dynamics name."""
    if name not in DYNAMICS:
        raise GraphError(f"dynamics must be 'double' or 'single', got {name!r}")
    return DYNAMICS[name]


def step_model(name: str, dt: float, dtype=np.float32) -> StepModel:
    """The exact zero-order-hold step of the double integrator (p' = p + dt v + dt^2/2 u, v' = v + dt u) or the
    single integrator (p' = p + dt u)."""
    if not (isinstance(dt, int | float) and dt > 0):
        raise GraphError(f"dt must be > 0, got {dt!r}")
    a, b = np.eye(4), np.zeros((4, 2))
    if dynamics_kind(name) == "double":
        a[0, 2] = a[1, 3] = dt
        b[:] = [[0.5 * dt**2, 0], [0, 0.5 * dt**2], [dt, 0], [0, dt]]
        return StepModel(a.astype(dtype), b.astype(dtype), True, 4)
    a[2:, 2:] = 0.0  # the single integrator has no velocity state
    b[:2] = dt * np.eye(2)
    return StepModel(a.astype(dtype), b.astype(dtype), False, 2)
