"""Planning costs: the unary trajectory cost (paper Eq. 11) and the inter-robot collision factor (paper Eq. 12),
each in two forms.

- Readable reference forms (`unary_cost`, `collision_log_psi`, `signed_distance`): plain differentiable torch on
  `(..., T+1, 2)` trajectories. Tests check the fast forms against their autograd gradients.
- Fast forms (`unary_value_and_grad`, `collision_messages`): torch wrappers of the fused kernels with analytic
  gradients on flattened, batched tensors, with culling. The planner itself calls the fused kernels directly, a
  whole iteration at a time (`runtime.mpc`); these wrappers expose the same arithmetic piece by piece, so tests can
  check it against the readable forms. Obstacles are only evaluated for robots whose particle bounding box comes within
  reach of them; robot pairs and time steps are only evaluated where the two particle clouds' bounding boxes come
  within the collision radius, and the power in the collision factor is computed only where a particle pair is
  actually within the radius (it is exactly zero beyond it).

Conventions: `signed_distance` is positive outside an obstacle and negative inside. The obstacle cost is
w_k max(0, margin - sd)^power, i.e. the paper experiments' max(0, sd_in + 0.5)^1.3 with sd_in = -sd positive
inside.
Obstacles are rounded boxes (center, half size, rounding radius): a rectangle has radius 0, a circle half size 0,
so one code path serves both. No I/O.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import torch

from runtime.errors import GraphError
from runtime.fused import UnaryConsts, as_args, collision_kernel, unary_kernel


@dataclass(frozen=True)
class CostWeights:
    """The paper's planning cost settings (section VI, as its experiments ran them; docs/design.md)."""

    goal_running: float = 0.1  # ||p_k - goal||^2, k = 1..T-1
    goal_terminal: float = 6.0  # ||p_T - goal||^2
    velocity: float = 0.35  # ||v_k||^2
    control: float = 0.5  # ||u_k||^2
    max_speed: float = 2.0  # soft bound |v| <= max_speed
    max_control: float = 3.0  # soft bound |u| <= max_control
    bound_weight: float = 100.0  # w max(0, |v| - v_max)^2 (same for |u|)
    obstacle_weight: tuple[float, float] = (15000.0, 12500.0)  # w_k, linearly from first to last step
    obstacle_margin: float = 0.5
    obstacle_power: float = 1.3
    collision_alpha: tuple[float, float] = (500.0, 50.0)  # alpha_k, linearly from first to last step
    collision_beta: float = 0.3
    collision_radius: float = 0.7  # r; the paper states 0.5, its code used 0.7 (2 x 0.2 robot radius + 0.3)

    def __post_init__(self) -> None:
        if not (0 < self.collision_beta <= 1):
            raise GraphError(f"collision_beta must be in (0, 1], got {self.collision_beta!r}")
        if not self.collision_radius > 0:
            raise GraphError(f"collision_radius must be > 0, got {self.collision_radius!r}")
        if not self.obstacle_power >= 1:
            raise GraphError(f"obstacle_power must be >= 1, got {self.obstacle_power!r}")


class Schedule(NamedTuple):
    """Per-coordinate weight vectors over the flattened horizon (see `runtime.dynamics` for the layout)."""

    goal: torch.Tensor  # 2(T+1): 2 w_k for the goal terms (k = 0 has weight 0)
    vel: torch.Tensor  # 2Tv
    ctrl: torch.Tensor  # 2T
    obstacle: torch.Tensor  # T: w_k for k = 1..T
    alpha: torch.Tensor  # T: alpha_k for k = 1..T


def schedule(w: CostWeights, horizon: int, vel_steps: int, dtype: torch.dtype = torch.float32) -> Schedule:
    t = horizon
    g = torch.full((t + 1,), w.goal_running, dtype=torch.float64)
    g[0] = 0.0
    g[t] = w.goal_terminal
    rep = lambda v: (2.0 * v).repeat_interleave(2).to(dtype)  # noqa: E731  (x and y share a weight)
    return Schedule(
        goal=rep(g),
        vel=rep(torch.full((vel_steps,), w.velocity, dtype=torch.float64)),
        ctrl=rep(torch.full((t,), w.control, dtype=torch.float64)),
        obstacle=torch.linspace(*w.obstacle_weight, t, dtype=torch.float64).to(dtype),
        alpha=torch.linspace(*w.collision_alpha, t, dtype=torch.float64).to(dtype),
    )


class Obstacles(NamedTuple):
    """Rounded boxes: rectangle = (center, half size, 0), circle = (center, 0, radius)."""

    center: torch.Tensor  # O 2
    half: torch.Tensor  # O 2
    radius: torch.Tensor  # O

    @staticmethod
    def make(
        rectangles: Sequence[tuple[Sequence[float], Sequence[float]]] = (),
        circles: Sequence[tuple[Sequence[float], float]] = (),
        dtype: torch.dtype = torch.float32,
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
        return Obstacles(
            torch.tensor(c, dtype=dtype).reshape(-1, 2),
            torch.tensor(h, dtype=dtype).reshape(-1, 2),
            torch.tensor(r, dtype=dtype).reshape(-1),
        )

    @staticmethod
    def from_specs(specs: Sequence[Any], dtype: torch.dtype = torch.float32) -> Obstacles:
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

    def to(self, dtype: torch.dtype) -> Obstacles:
        return Obstacles(self.center.to(dtype), self.half.to(dtype), self.radius.to(dtype))

    def __len__(self) -> int:
        return self.center.shape[0]


# ----------------------------------------------------------------------------------------------- reference forms


def signed_distance(points: torch.Tensor, obs: Obstacles) -> torch.Tensor:
    """Signed distance of every point to every obstacle, positive outside: `(..., 2) -> (..., O)`."""
    d = points[..., None, :] - obs.center  # ... O 2
    q = d.abs() - obs.half  # ... O 2
    outside = q.clamp_min(0.0).norm(dim=-1)  # ... O
    inside = q.amax(-1).clamp_max(0.0)  # ... O
    return outside + inside - obs.radius


def unary_cost(
    pos: torch.Tensor, vel: torch.Tensor, u: torch.Tensor, goal: torch.Tensor, obs: Obstacles, w: CostWeights
) -> torch.Tensor:
    """The trajectory cost (= -log phi) of paper Eq. 11, readable form.

    pos `(..., T+1, 2)` (k = 0 is the start), vel `(..., Tv, 2)` (the velocities the dynamics exposes), u
    `(..., T, 2)`, goal `(..., 2)`. Returns `(...)`.
    """
    t = u.shape[-2]
    dist2 = (pos - goal[..., None, :]).square().sum(-1)  # ... T+1
    cost = w.goal_running * dist2[..., 1:t].sum(-1) + w.goal_terminal * dist2[..., t]
    cost = cost + w.velocity * vel.square().sum((-1, -2)) + w.control * u.square().sum((-1, -2))
    speed = vel.norm(dim=-1)  # ... Tv
    unorm = u.norm(dim=-1)  # ... T
    cost = cost + w.bound_weight * (speed - w.max_speed).clamp_min(0.0).square().sum(-1)
    cost = cost + w.bound_weight * (unorm - w.max_control).clamp_min(0.0).square().sum(-1)
    if len(obs):
        wk = torch.linspace(*w.obstacle_weight, t, dtype=pos.dtype)  # T
        pen = (w.obstacle_margin - signed_distance(pos[..., 1:, :], obs)).clamp_min(0.0)  # ... T O
        cost = cost + (wk[:, None] * pen.pow(w.obstacle_power)).sum((-1, -2))
    return cost


def collision_log_psi(pa: torch.Tensor, pb: torch.Tensor, w: CostWeights) -> torch.Tensor:
    """log psi of paper Eq. 12 between trajectories, readable form: `(..., T, 2), (..., T, 2) -> (...)`.

    Time steps are k = 1..T (the start, k = 0, is shared by all particles of a robot and only adds a constant).
    Exactly zero where the distance exceeds r.
    """
    t = pa.shape[-2]
    alpha = torch.linspace(*w.collision_alpha, t, dtype=pa.dtype)  # T
    d = (pa - pb).norm(dim=-1)  # ... T
    r = w.collision_radius
    inside = d <= r
    val = torch.where(inside, 1.0 - (d.clamp_max(r) / r).pow(w.collision_beta), torch.zeros_like(d))
    return -(alpha * val).sum(-1)


# ------------------------------------------------------------------------------------------------ fast forms


def _np(x: torch.Tensor):
    """A contiguous numpy view (no copy when already contiguous) for the fused kernels."""
    return x.detach().contiguous().numpy()


def prepare_unary(obs: Obstacles, w: CostWeights, sch: Schedule, dtype: torch.dtype) -> UnaryConsts:
    """The constants of the fused unary kernel (schedule, obstacles, limits), converted once."""
    arrays = (sch.goal, sch.vel, sch.ctrl, sch.obstacle, obs.center, obs.half, obs.radius)
    floats = (w.max_speed, w.max_control, w.bound_weight, w.obstacle_margin, w.obstacle_power)
    return UnaryConsts(*(_np(a.to(dtype)) for a in arrays), *(float(f) for f in floats))


def unary_value_and_grad(
    pos: torch.Tensor,
    vel: torch.Tensor,
    u: torch.Tensor,
    goal: torch.Tensor,
    obs: Obstacles,
    w: CostWeights,
    sch: Schedule,
    prepared: UnaryConsts | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cost and its analytic gradients on flattened trajectories of B robots x N particles (fused kernel).

    pos `(B, N, 2(T+1))`, vel `(B, N, 2Tv)`, u `(B, N, 2T)`, goal `(B, 2)`. Returns
    `(cost (B, N), d cost/d pos, d cost/d vel, d cost/d u)` with the shapes of the inputs. Obstacles are evaluated
    only for robots whose particle bounding box comes within reach of them, and only at points within the margin.
    `prepared`: `prepare_unary(obs, w, sch, pos.dtype)`, for callers that evaluate the same problem many times.
    """
    dt = pos.dtype
    consts = prepare_unary(obs, w, sch, dt) if prepared is None else prepared
    out = unary_kernel(_np(pos), _np(vel.to(dt)), _np(u.to(dt)), _np(goal.to(dt)), as_args(consts))
    cost, g_pos, g_vel, g_u = (torch.from_numpy(x) for x in out)
    return cost, g_pos, g_vel, g_u


class PairResult(NamedTuple):
    log_m_b: torch.Tensor  # P Nb: log m_{a->b} at b's particles
    grad_b: torch.Tensor  # Rb Nb T 2: sum over pairs of grad_{p_b} log m_{a->b}, at k = 1..T
    log_m_a: torch.Tensor | None  # P Na
    grad_a: torch.Tensor | None  # Ra Na T 2
    slabs: int  # (pair, time) slabs whose particle bounding boxes come within r
    near: int  # (pair, time, particle pair) evaluations within r


def collision_messages(
    pa: torch.Tensor,
    pb: torch.Tensor,
    ia: torch.Tensor,
    ib: torch.Tensor,
    c_ab: torch.Tensor,
    c_ba: torch.Tensor | None,
    w: CostWeights,
    alpha: torch.Tensor,
) -> PairResult:
    """PBP messages through the collision factor and their gradients, for a list of robot pairs (a, b) (fused).

    pa `(Ra, Na, T+1, 2)`, pb `(Rb, Nb, T+1, 2)`: particle trajectories; k = 0 (the start, shared by all particles
    of a robot) only adds a constant and is skipped. ia, ib `(P,)` index the pairs into them. c_ab `(P, Na)`: log
    coefficient of each a particle in the message a -> b; c_ba `(P, Nb)` (or None: only a -> b is wanted) the same
    for b -> a. alpha `(T,)`.

    log m_{a->b}(x_b^i) = logsumexp_j [c_ab^j + log psi(x_a^j, x_b^i)], and its gradient in x_b^i is
    sum_j softmax_j(.) grad log psi; both directions share one evaluation of log psi per pair.
    """
    dt = pb.dtype
    want_a = c_ba is not None
    log_m_b, grad_b, log_m_a, grad_a, slabs, near = collision_kernel(
        _np(pa.to(dt)),
        _np(pb),
        _np(ia.to(torch.int64)),
        _np(ib.to(torch.int64)),
        _np(c_ab.to(dt)),
        _np((c_ba if want_a else c_ab).to(dt)),  # not read when only a -> b is wanted
        _np(alpha.to(dt)),
        float(w.collision_radius**2),
        float(w.collision_beta),
        want_a,
    )
    t = torch.from_numpy
    return PairResult(t(log_m_b), t(grad_b), t(log_m_a) if want_a else None, t(grad_a) if want_a else None, slabs, near)
