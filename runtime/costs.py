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
Obstacles are rounded boxes (`runtime.problem.Obstacles`, numpy arrays, converted here with `torch.as_tensor`).
No I/O.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

from runtime.fused import UnaryConsts, as_args, collision_kernel, prepare_unary, unary_kernel
from runtime.problem import CostWeights, Obstacles, Schedule, schedule

# The problem's constants (numpy, torch-free) are defined in runtime.problem and read here too.
__all__ = ["CostWeights", "Obstacles", "PairResult", "Schedule", "collision_log_psi", "collision_messages"]
__all__ += ["obstacle_cost", "schedule", "signed_distance", "turn", "unary_cost", "unary_value_and_grad"]


# ----------------------------------------------------------------------------------------------- reference forms


def signed_distance(points: torch.Tensor, obs: Obstacles) -> torch.Tensor:
    """Signed distance of every point to every obstacle, positive outside: `(..., 2) -> (..., O)`."""
    center, half, radius = (torch.as_tensor(x, dtype=points.dtype) for x in obs)
    d = points[..., None, :] - center  # ... O 2
    q = d.abs() - half  # ... O 2
    outside = q.clamp_min(0.0).norm(dim=-1)  # ... O
    inside = q.amax(-1).clamp_max(0.0)  # ... O
    return outside + inside - radius


def unary_cost(
    pos: torch.Tensor, vel: torch.Tensor, u: torch.Tensor, goal: torch.Tensor, obs: Obstacles, w: CostWeights
) -> torch.Tensor:
    """The trajectory cost (= -log phi) of paper Eq. 11, readable form, plus an optional control-rate term
    `control_rate * sum_k ||u_k - u_{k-1}||^2` (not in the paper; smooth plans for real robots).

    pos `(..., T+1, 2)` (k = 0 is the start), vel `(..., Tv, 2)` (the velocities the dynamics exposes), u
    `(..., T, 2)`, goal `(..., 2)`. Returns `(...)`.
    """
    t = u.shape[-2]
    dist2 = (pos - goal[..., None, :]).square().sum(-1)  # ... T+1
    cost = w.goal_running * dist2[..., 1:t].sum(-1) + w.goal_terminal * dist2[..., t]
    cost = cost + w.velocity * vel.square().sum((-1, -2)) + w.control * u.square().sum((-1, -2))
    if w.control_rate:
        cost = cost + w.control_rate * (u[..., 1:, :] - u[..., :-1, :]).square().sum((-1, -2))
    speed = vel.norm(dim=-1)  # ... Tv
    unorm = u.norm(dim=-1)  # ... T
    cost = cost + w.bound_weight * (speed - w.max_speed).clamp_min(0.0).square().sum(-1)
    cost = cost + w.bound_weight * (unorm - w.max_control).clamp_min(0.0).square().sum(-1)
    return cost + obstacle_cost(pos, obs, w)


def obstacle_cost(pos: torch.Tensor, obs: Obstacles, w: CostWeights) -> torch.Tensor:
    """The obstacle part of `unary_cost`: sum over k = 1..T and obstacles of w_k max(0, margin - sd)^power,
    `(..., T+1, 2) -> (...)`. With `w.obstacle_swirl` the planners turn its gradient in the positions (each
    2-vector, counter-clockwise); the cost itself is unchanged."""
    if not len(obs):
        return pos.new_zeros(pos.shape[:-2])
    wk = torch.linspace(*w.obstacle_weight, pos.shape[-2] - 1, dtype=pos.dtype)  # T
    pen = (w.obstacle_margin - signed_distance(pos[..., 1:, :], obs)).clamp_min(0.0)  # ... T O
    return (wk[:, None] * pen.pow(w.obstacle_power)).sum((-1, -2))


def turn(g: torch.Tensor, angle: float) -> torch.Tensor:
    """Each 2-vector of `g` `(..., 2)` turned counter-clockwise by `angle` rad (the swirls of `CostWeights`)."""
    cs, sn = math.cos(angle), math.sin(angle)
    return torch.stack((cs * g[..., 0] - sn * g[..., 1], sn * g[..., 0] + cs * g[..., 1]), -1)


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


def _np(x, dtype=None):
    """A contiguous numpy view (no copy when already contiguous and of `dtype`) for the fused kernels."""
    if isinstance(x, torch.Tensor):
        x = x.detach().numpy()
    return np.ascontiguousarray(x, dtype=dtype)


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
    `(cost (B, N), d cost/d pos, d cost/d vel, d cost/d u)` with the shapes of the inputs; the obstacle part of
    d cost/d pos turned by `w.obstacle_swirl` (each 2-vector, counter-clockwise). Obstacles are evaluated
    only for robots whose particle bounding box comes within reach of them, and only at points within the margin.
    `prepared`: `prepare_unary(obs, w, sch, pos.dtype)`, for callers that evaluate the same problem many times.
    """
    dt = _np(pos).dtype
    consts = prepare_unary(obs, w, sch, dt) if prepared is None else prepared
    out = unary_kernel(_np(pos), _np(vel, dt), _np(u, dt), _np(goal, dt), as_args(consts))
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
    sum_j softmax_j(.) grad log psi; both directions share one evaluation of log psi per pair. With
    `w.collision_swirl` each gradient 2-vector is turned counter-clockwise by that angle (the messages are not).
    """
    dt = _np(pb).dtype
    want_a = c_ba is not None
    log_m_b, grad_b, log_m_a, grad_a, slabs, near = collision_kernel(
        _np(pa, dt),
        _np(pb),
        _np(ia, np.int64),
        _np(ib, np.int64),
        _np(c_ab, dt),
        _np(c_ba if want_a else c_ab, dt),  # not read when only a -> b is wanted
        _np(alpha, dt),
        float(w.collision_radius**2),
        float(w.collision_beta),
        want_a,
        math.cos(w.collision_swirl),
        math.sin(w.collision_swirl),
    )
    t = torch.from_numpy
    return PairResult(t(log_m_b), t(grad_b), t(log_m_a) if want_a else None, t(grad_a) if want_a else None, slabs, near)
