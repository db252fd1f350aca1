"""Planning costs: the unary trajectory cost (paper Eq. unary_factor) and the inter-robot collision factor
(paper Eq. inter_robot), each in two forms.

- Readable reference forms (`unary_cost`, `collision_log_psi`, `signed_distance`): plain differentiable torch on
  `(..., T+1, 2)` trajectories. Tests check the fast forms against their autograd gradients.
- Fast forms used by the MPC (`unary_value_and_grad`, `collision_messages`): analytic gradients on flattened,
  batched tensors, with culling. Obstacles are only evaluated for robots whose particle bounding box comes within
  reach of them; robot pairs and time steps are only evaluated where the two particle clouds' bounding boxes come
  within the collision radius, and the power in the collision factor is computed only where a particle pair is
  actually within the radius (it is exactly zero beyond it).

Conventions: `signed_distance` is positive outside an obstacle and negative inside. The obstacle cost is
w_k max(0, margin - sd)^power, i.e. the reference's max(0, sd_in + 0.5)^1.3 with sd_in = -sd positive inside.
Obstacles are rounded boxes (center, half size, rounding radius): a rectangle has radius 0, a circle half size 0,
so one code path serves both. Pure torch, no I/O.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch

from runtime.errors import GraphError


@dataclass(frozen=True)
class CostWeights:
    """The paper's planning cost settings (`reference/paper-experiments.md`, "Planning in simulation")."""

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
    """The trajectory cost (= -log phi) of Eq. unary_factor, readable form.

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
    """log psi of Eq. inter_robot between trajectories, readable form: `(..., T, 2), (..., T, 2) -> (...)`.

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


def unary_value_and_grad(
    pos: torch.Tensor,
    vel: torch.Tensor,
    u: torch.Tensor,
    goal: torch.Tensor,
    obs: Obstacles,
    w: CostWeights,
    sch: Schedule,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Cost and its analytic gradients on flattened trajectories of B robots x N particles.

    pos `(B, N, 2(T+1))`, vel `(B, N, 2Tv)`, u `(B, N, 2T)`, goal `(B, 2)`. Returns
    `(cost (B, N), d cost/d pos, d cost/d vel, d cost/d u)` with the shapes of the inputs.
    """
    b, n = pos.shape[:2]
    dg = (pos.view(b, n, -1, 2) - goal[:, None, None, :]).view(b, n, -1)  # B N 2(T+1)
    g_pos = sch.goal * dg
    g_vel = sch.vel * vel
    g_u = sch.ctrl * u
    cost = 0.5 * ((g_pos * dg).sum(-1) + (g_vel * vel).sum(-1) + (g_u * u).sum(-1))  # B N
    for x, g, limit in ((vel, g_vel, w.max_speed), (u, g_u, w.max_control)):
        n2 = x[..., 0::2].square() + x[..., 1::2].square()  # B N T
        if float(n2.max()) > limit * limit:
            n = n2.sqrt()
            ex = (n - limit).clamp_min(0.0)  # B N T
            cost = cost + w.bound_weight * ex.square().sum(-1)
            s = (2.0 * w.bound_weight) * ex / n.clamp_min(1e-12)  # B N T
            g[..., 0::2] += s * x[..., 0::2]
            g[..., 1::2] += s * x[..., 1::2]
    if len(obs):
        cost = cost + _obstacles(pos, g_pos, obs, w, sch.obstacle)
    return cost, g_pos, g_vel, g_u


def _obstacles(pos: torch.Tensor, g_pos: torch.Tensor, obs: Obstacles, w: CostWeights, wk: torch.Tensor):
    """Obstacle cost per particle, adding its gradient into g_pos in place. Only (robot, obstacle) pairs whose
    particle bounding box comes within the margin of the obstacle are evaluated."""
    x = pos[..., 2::2]  # B N T (k = 1..T)
    y = pos[..., 3::2]
    b = pos.shape[0]
    lo = torch.stack([x.amin((1, 2)), y.amin((1, 2))], -1)  # B 2
    hi = torch.stack([x.amax((1, 2)), y.amax((1, 2))], -1)  # B 2
    reach = obs.half + (obs.radius + w.obstacle_margin)[:, None]  # O 2
    near = ((lo[:, None, :] < obs.center + reach) & (hi[:, None, :] > obs.center - reach)).all(-1)  # B O
    pairs = near.nonzero()  # A 2
    cost = pos.new_zeros(b, pos.shape[1])
    if pairs.shape[0] == 0:
        return cost
    ib, io = pairs[:, 0], pairs[:, 1]
    c = obs.center[io][:, None, None, :]  # A 1 1 2
    h = obs.half[io][:, None, None, :]
    dx = x[ib] - c[..., 0]  # A N T
    dy = y[ib] - c[..., 1]
    qx = dx.abs() - h[..., 0]
    qy = dy.abs() - h[..., 1]
    ox, oy = qx.clamp_min(0.0), qy.clamp_min(0.0)
    out = (ox.square() + oy.square()).sqrt()  # A N T
    sd = out + torch.maximum(qx, qy).clamp_max(0.0) - obs.radius[io][:, None, None]
    pen = (w.obstacle_margin - sd).clamp_min(0.0)  # A N T
    hit = pen > 0
    # pen^(p-1) via exp/log: pow is several times slower on CPU; where pen = 0 the mask zeroes the value.
    pw1 = torch.exp((w.obstacle_power - 1.0) * torch.log(pen.clamp_min(1e-30))) * hit  # A N T
    cost = cost.index_add(0, ib, (wk * pen * pw1).sum(-1))
    # d sd / d p: outside, the direction from the nearest box point; inside, the axis of the nearest face.
    is_out = out > 0
    inv = 1.0 / out.clamp_min(1e-12)
    sx, sy = torch.sign(dx), torch.sign(dy)
    gx = torch.where(is_out, sx * ox * inv, sx * (qx >= qy))
    gy = torch.where(is_out, sy * oy * inv, sy * (qy > qx))
    s = -w.obstacle_power * wk * pw1  # A N T: d cost / d sd
    g_pos[..., 2::2] += torch.zeros_like(x).index_add_(0, ib, s * gx)
    g_pos[..., 3::2] += torch.zeros_like(y).index_add_(0, ib, s * gy)
    return cost


def softmax_lse(c: torch.Tensor, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """softmax(c) and logsumexp(c) along `dim` with one exp pass."""
    top = c.amax(dim, keepdim=True)
    e = torch.exp(c - top)
    total = e.sum(dim, keepdim=True)
    return e / total, (top + torch.log(total)).squeeze(dim)


class PairResult(NamedTuple):
    log_m_b: torch.Tensor  # P Nb: log m_{a->b} at b's particles
    grad_b: torch.Tensor  # Rb T Nb 2: sum over pairs of grad_{p_b} log m_{a->b}
    log_m_a: torch.Tensor | None  # P Na
    grad_a: torch.Tensor | None  # Ra T Na 2
    slabs: int  # (pair, time) slabs evaluated
    near: int  # particle pairs within r (-1: not counted)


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
    """PBP messages through the collision factor and their gradients, for a list of robot pairs (a, b).

    pa `(Ra, T, Na, 2)`, pb `(Rb, T, Nb, 2)`: particle positions at k = 1..T, time-major. ia, ib `(P,)` index the
    pairs into them. c_ab `(P, Na)`: log coefficient of each a particle in the message a -> b; c_ba `(P, Nb)` (or
    None: only a -> b is wanted) the same for b -> a. alpha `(T,)`.

    log m_{a->b}(x_b^i) = logsumexp_j [c_ab^j + log psi(x_a^j, x_b^i)], and its gradient in x_b^i is
    sum_j softmax_j(.) grad log psi; both directions share one evaluation of log psi per pair.
    """
    r2 = w.collision_radius**2
    beta = w.collision_beta
    t = pa.shape[1]
    na, nb = pa.shape[2], pb.shape[2]
    lo_a, hi_a = pa.amin(2), pa.amax(2)  # Ra T 2
    lo_b, hi_b = pb.amin(2), pb.amax(2)  # Rb T 2
    gap = torch.maximum(lo_b[ib] - hi_a[ia], lo_a[ia] - hi_b[ib]).clamp_min(0.0)  # P T 2
    act = (gap[..., 0].square() + gap[..., 1].square()) < r2  # P T
    slab = act.nonzero()  # S 2: (pair, time)
    grad_b = pb.new_zeros(pb.shape)
    grad_a = pa.new_zeros(pa.shape) if c_ba is not None else None
    s_count = slab.shape[0]
    if s_count == 0:  # no pair can come within r: psi = 1, messages are constants
        return PairResult(
            torch.logsumexp(c_ab, -1, keepdim=True).expand(-1, nb),
            grad_b,
            None if c_ba is None else torch.logsumexp(c_ba, -1, keepdim=True).expand(-1, na),
            grad_a,
            0,
            0,
        )
    # Compact the pairs that have any active slab; the others get constant messages.
    pair_on = act.any(1)  # P
    ap = pair_on.nonzero().squeeze(1)  # Pa
    remap = torch.full_like(pair_on, -1, dtype=torch.long).index_put_((ap,), torch.arange(ap.shape[0]))
    sp, sk = remap[slab[:, 0]], slab[:, 1]  # S: compact pair index and time of each slab
    xa = pa[ia[ap][sp], sk]  # S Na 2
    xb = pb[ib[ap][sp], sk]  # S Nb 2
    dx = xa[:, :, None, 0] - xb[:, None, :, 0]  # S Na Nb: p_a - p_b
    dy = xa[:, :, None, 1] - xb[:, None, :, 1]
    d2 = (dx * dx).addcmul_(dy, dy)  # S Na Nb
    # Dense within the culled slabs: (d/r)^beta = exp(beta/2 log(d^2/r^2)), clamped at 1 so that the factor is
    # exactly 0 beyond r (log 1 = 0). exp and log are several times cheaper than pow on CPU.
    d2c = d2.clamp_(1e-12 * r2, r2)  # in place: d2 is not needed unclamped
    log_x = torch.log(d2c * (1.0 / r2))  # S Na Nb: log (d/r)^2 in [log 1e-12, 0]
    pw = torch.exp(log_x * (0.5 * beta))  # S Na Nb
    al = alpha[sk][:, None, None]  # S 1 1
    log_psi = al * (pw - 1.0)  # S Na Nb
    # grad_{p_b} log psi = alpha beta (d/r)^beta / d^2 (p_b - p_a), zero beyond r. The mask is built from log_x
    # (0 exactly beyond r) with a scale and a clamp: a comparison to bool and a bool x float product cost several
    # times more on CPU.
    inside = (log_x * -1e30).clamp_max_(1.0)  # S Na Nb: 1 within r, 0 beyond
    scale = (pw / d2c).mul_(inside).mul_(al * beta)  # S Na Nb
    hit_count = -1
    lp = pb.new_zeros(ap.shape[0], na, nb).index_add_(0, sp, log_psi)  # Pa Na Nb: log psi summed over time

    w_ab, m_on = softmax_lse(c_ab[ap][:, :, None] + lp, dim=1)  # Pa Na Nb, Pa Nb
    log_m_b = torch.logsumexp(c_ab, -1, keepdim=True).expand(-1, nb).clone()
    log_m_b[ap] = m_on
    # grad_b = sum_j A_ji (p_b^i - p_a^j) = -sum_j A_ji (dx, dy)_ji; batched matmuls with a 2-wide output are
    # slower than these reductions on CPU.
    a_mat = w_ab.index_select(0, sp) * scale  # S Na Nb
    g = -torch.stack([(a_mat * dx).sum(1), (a_mat * dy).sum(1)], -1)  # S Nb 2
    grad_b = grad_b.view(-1, nb, 2).index_add_(0, ib[ap][sp] * t + sk, g).view(pb.shape)
    log_m_a = None
    if c_ba is not None:
        w_ba, m_on_a = softmax_lse(c_ba[ap][:, None, :] + lp, dim=2)  # Pa Na Nb, Pa Na
        log_m_a = torch.logsumexp(c_ba, -1, keepdim=True).expand(-1, na).clone()
        log_m_a[ap] = m_on_a
        a_mat = w_ba.index_select(0, sp) * scale
        g = torch.stack([(a_mat * dx).sum(2), (a_mat * dy).sum(2)], -1)  # S Na 2
        grad_a = grad_a.view(-1, na, 2).index_add_(0, ia[ap][sp] * t + sk, g).view(pa.shape)
    return PairResult(log_m_b, grad_b, log_m_a, grad_a, s_count, hit_count)
