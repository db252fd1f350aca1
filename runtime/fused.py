"""Fused CPU kernels (numba) for SVBP-MPC: a whole planning iteration in one compiled call.

One SVBP-MPC iteration works on small arrays (a few robots x 50 particles x 10-20 steps). Written as eager torch it
is ~150 tensor operations of 5-15 us each on a Raspberry-Pi-class CPU, and the dispatch overhead, not arithmetic,
sets the time. These kernels compute the same values and analytic gradients in a few passes over the data.

What `runtime.mpc.Planner` calls (the production path):
- `swarm_iterations`: `iters` centralized iterations of all robots (`swarm_messages` + `move_evaluate` each);
- `robot_iteration`: one decentralized iteration of one robot (`robot_messages` + `move_evaluate`);
- `move_evaluate`: `stein_move` then `rollout_unary` (a robot without neighbours);
- `rollout_unary`: rollout through x' = A x + B u, the unary trajectory cost (paper Eq. 11) and its gradient in the
  controls by the reverse recurrence (init and shift).

Their parts, each also callable alone:
- `unary_kernel`: the cost part of `rollout_unary`;
- `swarm_messages` / `robot_messages`: the message coefficients, the PBP messages (paper Eq. 4) through the
  collision factor (paper Eq. 12) and their gradients in the receivers' positions, for all robot pairs
  (centralized) or into one robot (decentralized, with the divide-out); work beyond a distance test is
  proportional to the particle pairs within r (the factor is exactly 1 beyond it);
- `collision_kernel`: the same messages for a given list of pairs and coefficients (`runtime.costs` wraps it and
  `unary_kernel` for the tests and `warm_up`; the planner does not use them);
- `stein_move`: the score (paper Eq. 7), the Stein direction (paper Eq. 6) with the RBF kernel (median heuristic)
  and one Adam step.

They take and return numpy arrays (the planner's state is numpy arrays: `runtime.mpc`; `runtime.costs` wraps the
parts for torch callers). The readable torch forms in `runtime.costs`, `runtime.kernels` and `runtime.optim` are
the reference: tests check these kernels against them and against autograd. Compiled on first use and cached on
disk (`cache=True`), one specialization per dtype; float32 input keeps exp/pow in single precision.

Shapes: B robots, N particles, T horizon, K neighbours; flat trajectories are time-major (x_0, y_0, x_1, ...).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

_OPTS = {"cache": True, "fastmath": False, "nogil": True, "error_model": "numpy"}

# The argument groups and results of the kernels. numba compiles NamedTuples as typed tuples: fields are read by
# name in the kernels at no cost. The entry points also accept each group as a plain tuple in field order
# (`as_args`) and name it on entry: numba's dispatcher types a plain tuple argument in C but a NamedTuple through
# Python, some 10 us per group and call, which is 2 % of a decentralized iteration.


def as_args(group: tuple) -> tuple:
    """A group (NamedTuple, nested ones included) as the plain tuple the entry points take; plain tuples pass."""
    if type(group) is tuple:
        return group
    return tuple(as_args(x) if isinstance(x, tuple) else x for x in group)


class UnaryConsts(NamedTuple):
    """The constants of the unary cost (`prepare_unary`): weights, obstacles, bounds."""

    w_goal: np.ndarray  # 2(T+1): weight of (p_k - goal), k = 0..T
    w_vel: np.ndarray  # 2Tv
    w_ctrl: np.ndarray  # 2T
    w_obs: np.ndarray  # T: obstacle weight of k = 1..T
    o_center: np.ndarray  # O 2
    o_half: np.ndarray  # O 2
    o_radius: np.ndarray  # O
    max_speed: float
    max_control: float
    bound_weight: float
    margin: float
    power: float
    w_rate: float  # weight of ||u_k - u_{k-1}||^2, k = 1..T-1
    swirl_cos: float  # cos and sin of the obstacle swirl: the obstacle cost's gradient turned counter-clockwise
    swirl_sin: float  # by it (1 and 0 for none; `runtime.problem.CostWeights.obstacle_swirl`)


def prepare_unary(obs, w, sch, dtype) -> UnaryConsts:
    """The unary kernel's constants from a problem's obstacles, `CostWeights` and `Schedule` (`runtime.problem`),
    converted once to `dtype`."""
    arrays = (sch.goal, sch.vel, sch.ctrl, sch.obstacle, obs.center, obs.half, obs.radius)
    floats = (w.max_speed, w.max_control, w.bound_weight, w.obstacle_margin, w.obstacle_power, w.control_rate)
    floats += (math.cos(w.obstacle_swirl), math.sin(w.obstacle_swirl))
    return UnaryConsts(*(np.ascontiguousarray(a, dtype=dtype) for a in arrays), *(float(f) for f in floats))


class Evaluation(NamedTuple):
    """What a rollout and unary evaluation needs besides the controls."""

    A: np.ndarray  # 4 4: x' = A x + B u (`runtime.problem.step_model`)
    B: np.ndarray  # 4 2
    vel_is_state: bool  # the velocity cost sees states 2:4 (double integrator), else the controls
    start: np.ndarray  # R 4
    goal: np.ndarray  # R 2
    unary: UnaryConsts


class SteinStep(NamedTuple):
    """The Stein move's constants: RBF bandwidth (<= 0: median heuristic, times bandwidth_scale), the cap on the
    unary score (`runtime.mpc.MPCConfig.score_clip`) and Adam's step size and constants."""

    bandwidth: float
    bandwidth_scale: np.ndarray  # (R,) float64: the median heuristic's factor per particle set, or (1,) for all
    score_clip: np.ndarray  # (R,) or (1,) float64: the cap on each particle's unary score norm per set; <= 0: none
    lr: float
    beta1: float
    beta2: float
    eps: float


class Collision(NamedTuple):
    """The collision factor (paper Eq. 12) and the message weighting."""

    belief: bool  # sender coefficients: "belief" weighting (True) or "uniform"
    alpha: np.ndarray  # T: alpha_k of k = 1..T
    r2: float  # collision radius squared
    beta: float
    swirl_cos: float  # cos and sin of the swirl angle: the repulsion's gradient turned counter-clockwise by it
    swirl_sin: float  # (0 and 1 for none; see `runtime.problem.CostWeights.collision_swirl`)


class Particles(NamedTuple):
    """What a Stein move changes: controls, the score of the unary at them, Adam's moments, and the Adam step count
    of the move (>= 1)."""

    controls: np.ndarray  # R N 2T
    score_phi: np.ndarray  # R N 2T: grad_U log phi
    m: np.ndarray  # R N 2T
    v: np.ndarray  # R N 2T
    step: int


class Moved(NamedTuple):
    """The particles after a move and their evaluation."""

    controls: np.ndarray  # R N 2T
    m: np.ndarray  # R N 2T
    v: np.ndarray  # R N 2T
    pos: np.ndarray  # R N 2(T+1)
    vel: np.ndarray  # R N 2T
    log_phi: np.ndarray  # R N
    score_phi: np.ndarray  # R N 2T


class Iterated(NamedTuple):
    """The result of SVBP iterations: the moved particles, the new incoming log messages and the work counts."""

    moved: Moved
    log_in: np.ndarray  # R K N
    slabs: int  # (pair, time) slabs whose particle bounding boxes came within r
    near: int  # particle pairs within r


@njit(**_OPTS)
def unary_kernel(
    pos,  # R N 2(T+1)
    vel,  # R N 2Tv
    u,  # R N 2T
    goal,  # R 2
    unary,  # UnaryConsts
):
    """Cost (R, N) and its gradients in pos, vel, u (shapes of the inputs); see `runtime.costs.unary_cost`."""
    unary = UnaryConsts(*unary)
    w_goal, w_vel, w_ctrl, w_obs = unary.w_goal, unary.w_vel, unary.w_ctrl, unary.w_obs
    o_center, o_half, o_radius = unary.o_center, unary.o_half, unary.o_radius
    max_speed, max_control, bound_weight = unary.max_speed, unary.max_control, unary.bound_weight
    margin, power, w_rate = unary.margin, unary.power, unary.w_rate
    o_cs, o_sn = unary.swirl_cos, unary.swirl_sin
    n_robots, n_particles, d_p = pos.shape
    t_p = d_p // 2  # T+1 positions
    n_obs = o_center.shape[0]
    cost = np.zeros((n_robots, n_particles), pos.dtype)
    g_pos = np.empty_like(pos)
    g_vel = np.empty_like(vel)
    g_u = np.empty_like(u)
    near = np.empty(n_obs, np.int64)
    for r in range(n_robots):
        gx = goal[r, 0]
        gy = goal[r, 1]
        # Obstacles within reach of this robot's particle bounding box (k = 1..T).
        lox = hix = pos[r, 0, 2]
        loy = hiy = pos[r, 0, 3]
        for n in range(n_particles):
            for k in range(1, t_p):
                x = pos[r, n, 2 * k]
                y = pos[r, n, 2 * k + 1]
                lox = min(lox, x)
                hix = max(hix, x)
                loy = min(loy, y)
                hiy = max(hiy, y)
        n_near = 0
        for o in range(n_obs):
            rx = o_half[o, 0] + o_radius[o] + margin
            ry = o_half[o, 1] + o_radius[o] + margin
            cx = o_center[o, 0]
            cy = o_center[o, 1]
            if lox < cx + rx and hix > cx - rx and loy < cy + ry and hiy > cy - ry:
                near[n_near] = o
                n_near += 1
        for n in range(n_particles):
            c = 0.0
            for k in range(t_p):
                dx = pos[r, n, 2 * k] - gx
                dy = pos[r, n, 2 * k + 1] - gy
                ex = w_goal[2 * k] * dx
                ey = w_goal[2 * k + 1] * dy
                c += 0.5 * (ex * dx + ey * dy)
                g_pos[r, n, 2 * k] = ex
                g_pos[r, n, 2 * k + 1] = ey
            for which in range(2):
                x = vel if which == 0 else u
                g = g_vel if which == 0 else g_u
                w = w_vel if which == 0 else w_ctrl
                limit = max_speed if which == 0 else max_control
                for k in range(x.shape[2] // 2):
                    vx = x[r, n, 2 * k]
                    vy = x[r, n, 2 * k + 1]
                    ex = w[2 * k] * vx
                    ey = w[2 * k + 1] * vy
                    c += 0.5 * (ex * vx + ey * vy)
                    n2 = vx * vx + vy * vy
                    if n2 > limit * limit:
                        norm = math.sqrt(n2)
                        over = norm - limit
                        c += bound_weight * over * over
                        s = 2.0 * bound_weight * over / norm
                        ex += s * vx
                        ey += s * vy
                    g[r, n, 2 * k] = ex
                    g[r, n, 2 * k + 1] = ey
            if w_rate > 0.0:  # control rate: the change of the control between consecutive steps
                for k in range(1, u.shape[2] // 2):
                    dx = u[r, n, 2 * k] - u[r, n, 2 * k - 2]
                    dy = u[r, n, 2 * k + 1] - u[r, n, 2 * k - 1]
                    c += w_rate * (dx * dx + dy * dy)
                    g_u[r, n, 2 * k] += 2.0 * w_rate * dx
                    g_u[r, n, 2 * k + 1] += 2.0 * w_rate * dy
                    g_u[r, n, 2 * k - 2] -= 2.0 * w_rate * dx
                    g_u[r, n, 2 * k - 1] -= 2.0 * w_rate * dy
            for q in range(n_near):
                o = near[q]
                cx = o_center[o, 0]
                cy = o_center[o, 1]
                hx = o_half[o, 0]
                hy = o_half[o, 1]
                reach = o_radius[o] + margin
                for k in range(1, t_p):
                    dx = pos[r, n, 2 * k] - cx
                    dy = pos[r, n, 2 * k + 1] - cy
                    qx = abs(dx) - hx
                    qy = abs(dy) - hy
                    if qx >= reach or qy >= reach:  # farther than the margin along one axis: no cost
                        continue
                    ox = max(qx, 0.0)
                    oy = max(qy, 0.0)
                    out = math.sqrt(ox * ox + oy * oy)
                    sd = out + min(max(qx, qy), 0.0) - o_radius[o]
                    pen = margin - sd
                    if pen <= 0.0:
                        continue
                    wk = w_obs[k - 1]
                    pw1 = pen ** (power - 1.0)
                    c += wk * pen * pw1
                    s = -power * wk * pw1  # d cost / d sd
                    sx = 1.0 if dx > 0 else (-1.0 if dx < 0 else 0.0)
                    sy = 1.0 if dy > 0 else (-1.0 if dy < 0 else 0.0)
                    # d sd / d p: outside, the direction from the nearest box point; inside, the nearest face's axis
                    if out > 0.0:
                        ddx = sx * ox / out
                        ddy = sy * oy / out
                    else:
                        ddx = sx if qx >= qy else 0.0
                        ddy = sy if qy > qx else 0.0
                    g_pos[r, n, 2 * k] += s * (o_cs * ddx - o_sn * ddy)  # turned by the obstacle swirl
                    g_pos[r, n, 2 * k + 1] += s * (o_sn * ddx + o_cs * ddy)
            cost[r, n] = c
    return cost, g_pos, g_vel, g_u


@njit(**_OPTS)
def _adjoint(A, B, vel_is_state, g_pos, g_vel, g_u):
    """Reverse pass through x_{k+1} = A x_k + B u_k (4 states, `runtime.problem.step_model`): adds d L / d u_k into g_u
    `(2T,)` given the gradients in the positions g_pos `(2(T+1),)` (k = 0..T) and the velocities g_vel `(2T,)`
    (empty: none). Scalar code: these 4 x 4 products are too small for loops."""
    horizon = g_u.shape[0] // 2
    has_vel = g_vel.shape[0] > 0
    s_vel = vel_is_state and has_vel
    u_vel = has_vel and not vel_is_state
    a00, a01, a02, a03 = A[0, 0], A[0, 1], A[0, 2], A[0, 3]
    a10, a11, a12, a13 = A[1, 0], A[1, 1], A[1, 2], A[1, 3]
    a20, a21, a22, a23 = A[2, 0], A[2, 1], A[2, 2], A[2, 3]
    a30, a31, a32, a33 = A[3, 0], A[3, 1], A[3, 2], A[3, 3]
    b00, b01, b10, b11, b20, b21, b30, b31 = B[0, 0], B[0, 1], B[1, 0], B[1, 1], B[2, 0], B[2, 1], B[3, 0], B[3, 1]
    l0 = g_pos[2 * horizon]
    l1 = g_pos[2 * horizon + 1]
    l2 = g_vel[2 * horizon - 2] if s_vel else 0.0
    l3 = g_vel[2 * horizon - 1] if s_vel else 0.0
    for k in range(horizon - 1, -1, -1):
        gu0 = b00 * l0 + b10 * l1 + b20 * l2 + b30 * l3
        gu1 = b01 * l0 + b11 * l1 + b21 * l2 + b31 * l3
        if u_vel:
            gu0 += g_vel[2 * k]
            gu1 += g_vel[2 * k + 1]
        g_u[2 * k] += gu0
        g_u[2 * k + 1] += gu1
        n0 = a00 * l0 + a10 * l1 + a20 * l2 + a30 * l3 + g_pos[2 * k]
        n1 = a01 * l0 + a11 * l1 + a21 * l2 + a31 * l3 + g_pos[2 * k + 1]
        n2 = a02 * l0 + a12 * l1 + a22 * l2 + a32 * l3
        n3 = a03 * l0 + a13 * l1 + a23 * l2 + a33 * l3
        if s_vel and k >= 1:
            n2 += g_vel[2 * k - 2]
            n3 += g_vel[2 * k - 1]
        l0, l1, l2, l3 = n0, n1, n2, n3


@njit(**_OPTS)
def _evaluation(ev):
    """An `Evaluation` from itself or from its plain tuple (`as_args`)."""
    return Evaluation(ev[0], ev[1], ev[2], ev[3], ev[4], UnaryConsts(*ev[5]))


@njit(**_OPTS)
def rollout_unary(u, ev):
    """Rollout through x_{k+1} = A x_k + B u_k and the unary at every particle.

    u `(R, N, 2T)`, ev: an `Evaluation` (start `(R, 4)`, goal `(R, 2)`, A `(4, 4)`, B `(4, 2)`, the unary's
    constants). Returns pos `(R, N, 2(T+1))`, vel `(R, N, 2T)` (the state's velocity after each step, or the
    controls), log phi = -cost `(R, N)` and its gradient in the controls `(R, N, 2T)` (by the reverse recurrence:
    O(T) per particle, where the dense maps of `runtime.dynamics.maps` cost O(T^2)).
    """
    ev = _evaluation(ev)
    A, B, vel_is_state, start = ev.A, ev.B, ev.vel_is_state, ev.start
    n_robots, n_particles, d_u = u.shape
    horizon = d_u // 2
    pos = np.empty((n_robots, n_particles, 2 * (horizon + 1)), u.dtype)
    vel = np.empty((n_robots, n_particles, d_u), u.dtype)
    # the 24 coefficients as scalars (kept in registers: the stores to pos could alias the arrays otherwise)
    a00, a01, a02, a03 = A[0, 0], A[0, 1], A[0, 2], A[0, 3]
    a10, a11, a12, a13 = A[1, 0], A[1, 1], A[1, 2], A[1, 3]
    a20, a21, a22, a23 = A[2, 0], A[2, 1], A[2, 2], A[2, 3]
    a30, a31, a32, a33 = A[3, 0], A[3, 1], A[3, 2], A[3, 3]
    b00, b01, b10, b11, b20, b21, b30, b31 = B[0, 0], B[0, 1], B[1, 0], B[1, 1], B[2, 0], B[2, 1], B[3, 0], B[3, 1]
    for r in range(n_robots):
        for n in range(n_particles):
            x0, x1, x2, x3 = start[r, 0], start[r, 1], start[r, 2], start[r, 3]
            pos[r, n, 0] = x0
            pos[r, n, 1] = x1
            for k in range(horizon):
                u0 = u[r, n, 2 * k]
                u1 = u[r, n, 2 * k + 1]
                n0 = a00 * x0 + a01 * x1 + a02 * x2 + a03 * x3 + b00 * u0 + b01 * u1
                n1 = a10 * x0 + a11 * x1 + a12 * x2 + a13 * x3 + b10 * u0 + b11 * u1
                n2 = a20 * x0 + a21 * x1 + a22 * x2 + a23 * x3 + b20 * u0 + b21 * u1
                n3 = a30 * x0 + a31 * x1 + a32 * x2 + a33 * x3 + b30 * u0 + b31 * u1
                x0, x1, x2, x3 = n0, n1, n2, n3
                pos[r, n, 2 * k + 2] = x0
                pos[r, n, 2 * k + 3] = x1
                vel[r, n, 2 * k] = x2 if vel_is_state else u0
                vel[r, n, 2 * k + 1] = x3 if vel_is_state else u1
    cost, g_pos, g_vel, g_u = unary_kernel(pos, vel, u, ev.goal, ev.unary)
    for r in range(n_robots):
        for n in range(n_particles):  # grad_U cost; the score is its negative
            _adjoint(A, B, vel_is_state, g_pos[r, n], g_vel[r, n], g_u[r, n])
    return pos, vel, -cost, -g_u


@njit(**_OPTS)
def _boxes(p):
    """Per robot and time step k = 1..T, the bounding box of the particles: `(R, N, T+1, 2) -> (R, T, 4)`
    (lo x, lo y, hi x, hi y)."""
    n_robots, n_particles, n_points, _ = p.shape
    box = np.empty((n_robots, n_points - 1, 4), p.dtype)
    for r in range(n_robots):
        for k in range(1, n_points):
            lx = hx = p[r, 0, k, 0]
            ly = hy = p[r, 0, k, 1]
            for i in range(1, n_particles):
                x = p[r, i, k, 0]
                y = p[r, i, k, 1]
                lx = min(lx, x)
                hx = max(hx, x)
                ly = min(ly, y)
                hy = max(hy, y)
            box[r, k - 1, 0] = lx
            box[r, k - 1, 1] = ly
            box[r, k - 1, 2] = hx
            box[r, k - 1, 3] = hy
    return box


@njit(**_OPTS)
def _lse(c):
    m = c[0]
    for j in range(1, c.shape[0]):
        m = max(m, c[j])
    s = 0.0
    for j in range(c.shape[0]):
        s += math.exp(c[j] - m)
    return m + math.log(s)


@njit(**_OPTS)
def _messages(c, lp, hit, uj, ui, n_hit, by_col, out, w):
    """Log messages through the collision factor and the softmax weights of their near terms, for one pair.

    log m_i = log sum_j exp(c_j + lp_ji) over the sender's particles j (columns i of lp/hit are the receiver's
    particles when `by_col`, else rows are). The terms whose pair never came within r (lp = 0) need no exp: their
    sum A_i = sum_j e_j (1 - hit_ji), e_j = exp(c_j - max c). The near terms (the n_hit pairs listed in uj, ui) are
    max-shifted per receiver particle. Writes out[i] = log m_i and w[j, i] = softmax weight of every near term.
    """
    n_send = c.shape[0]
    n_recv = out.shape[0]
    cm = np.max(c)
    e = np.empty(n_send, c.dtype)
    for j in range(n_send):
        e[j] = math.exp(c[j] - cm)
    a_sum = np.zeros(n_recv, np.float64)
    top = np.full(n_recv, -np.inf)
    b_sum = np.zeros(n_recv, np.float64)
    if by_col:
        for j in range(n_send):
            ej = e[j]
            for i in range(n_recv):
                a_sum[i] += ej * (1 - hit[j, i])
    else:
        for i in range(n_recv):
            s = 0.0
            for j in range(n_send):
                s += e[j] * (1 - hit[i, j])
            a_sum[i] = s
    for h in range(n_hit):
        j = uj[h] if by_col else ui[h]
        i = ui[h] if by_col else uj[h]
        z = (c[j] - cm) + lp[uj[h], ui[h]]
        w[uj[h], ui[h]] = z
        top[i] = max(top[i], z)
    for h in range(n_hit):
        i = ui[h] if by_col else uj[h]
        v = math.exp(w[uj[h], ui[h]] - top[i])
        w[uj[h], ui[h]] = v
        b_sum[i] += v
    scale = np.empty(n_recv, np.float64)
    for i in range(n_recv):
        if b_sum[i] == 0.0:
            lm = math.log(a_sum[i])
        else:
            lb = top[i] + math.log(b_sum[i])
            if a_sum[i] > 0.0:
                la = math.log(a_sum[i])
                lm = max(la, lb) + math.log1p(math.exp(-abs(la - lb)))
            else:
                lm = lb
            scale[i] = math.exp(top[i] - lm)  # <= 1: weight = exp(z - lm) = v * scale
        out[i] = cm + lm
    for h in range(n_hit):
        i = ui[h] if by_col else uj[h]
        w[uj[h], ui[h]] *= scale[i]


@njit(**_OPTS)
def collision_kernel(pa, pb, ia, ib, c_ab, c_ba, alpha, r2, beta, want_a, swirl_cos=1.0, swirl_sin=0.0):
    """PBP messages through the collision factor and their gradients; see `runtime.costs.collision_messages`.

    pa `(Ra, Na, T+1, 2)`, pb `(Rb, Nb, T+1, 2)`: particle trajectories (k = 0 is the shared start and is not
    evaluated), ia/ib `(P,)`, c_ab `(P, Na)`, c_ba `(P, Nb)` (read only when `want_a`), alpha `(T,)` for k = 1..T.
    Returns log_m_b `(P, Nb)`, grad_b `(Rb, Nb, T, 2)`, log_m_a `(P, Na)` and grad_a `(Ra, Na, T, 2)` (zeros when
    not `want_a`), the number of (pair, time) slabs whose bounding boxes come within r, and the number of particle
    pairs within r. With a swirl (cos, sin of its angle) each gradient term is turned counter-clockwise by it.
    """
    horizon = pa.shape[2] - 1
    n_pairs = ia.shape[0]
    log_m_b = np.empty((n_pairs, pb.shape[1]), pb.dtype)
    grad_b = np.zeros((pb.shape[0], pb.shape[1], horizon, 2), pb.dtype)
    log_m_a = np.zeros((n_pairs, pa.shape[1]), pa.dtype)
    grad_a = np.zeros((pa.shape[0] if want_a else 0, pa.shape[1], horizon, 2), pa.dtype)
    slabs, near = _collide(
        pa, pb, ia, ib, c_ab, c_ba, alpha, r2, beta, swirl_cos, swirl_sin, want_a, log_m_b, grad_b, log_m_a, grad_a
    )
    return log_m_b, grad_b, log_m_a, grad_a, slabs, near


@njit(**_OPTS)
def _log_softmax(x, out):
    m = np.max(x)
    s = 0.0
    for j in range(x.shape[0]):
        s += math.exp(x[j] - m)
    ls = m + math.log(s)
    for j in range(x.shape[0]):
        out[j] = x[j] - ls


@njit(**_OPTS)
def swarm_messages(pos, log_phi, log_in, ia, ib, coll):
    """All messages of a centralized SVBP iteration, each unordered robot pair (a, b) evaluated once.

    pos `(R, N, T+1, 2)`, log_phi `(R, N)`, log_in `(R, R, N)` (slot t = the message from robot t, from the last
    iteration), ia < ib `(P,)`, coll: a `Collision`. Coefficients (as `runtime.mpc.Planner.coefficients`): belief:
    log_softmax(-log m_{b->a}) at a's particles; otherwise log_softmax(log phi_a + sum_t log m_{t->a} - log m_{b->a}).
    Returns the new log_in `(R, R, N)`, the gradient of each robot's incoming log messages in its positions
    `(R, N, T, 2)`, slabs, near.
    """
    coll = Collision(*coll)
    n_robots, n_particles = log_phi.shape
    n_pairs = ia.shape[0]
    total = np.zeros((n_robots, n_particles), log_phi.dtype)
    for r in range(n_robots):
        for i in range(n_particles):
            s = log_phi[r, i]
            for t in range(n_robots):
                s += log_in[r, t, i]
            total[r, i] = s
    c_ab = np.empty((n_pairs, n_particles), log_phi.dtype)
    c_ba = np.empty((n_pairs, n_particles), log_phi.dtype)
    tmp = np.empty(n_particles, log_phi.dtype)
    for q in range(n_pairs):
        for snd, rcv, out in ((ia[q], ib[q], c_ab), (ib[q], ia[q], c_ba)):
            for i in range(n_particles):
                tmp[i] = -log_in[snd, rcv, i] if coll.belief else total[snd, i] - log_in[snd, rcv, i]
            _log_softmax(tmp, out[q])
    log_m_b = np.empty((n_pairs, n_particles), pos.dtype)
    log_m_a = np.empty((n_pairs, n_particles), pos.dtype)
    grad = np.zeros((n_robots, n_particles, pos.shape[2] - 1, 2), pos.dtype)
    slabs, near = _collide(
        pos,
        pos,
        ia,
        ib,
        c_ab,
        c_ba,
        coll.alpha,
        coll.r2,
        coll.beta,
        coll.swirl_cos,
        coll.swirl_sin,
        True,
        log_m_b,
        grad,
        log_m_a,
        grad,
    )
    new_in = np.zeros_like(log_in)
    for q in range(n_pairs):
        new_in[ib[q], ia[q], :] = log_m_b[q]
        new_in[ia[q], ib[q], :] = log_m_a[q]
    return new_in, grad, slabs, near


@njit(**_OPTS)
def robot_messages(pos, nb_pos, nb_total, nb_from, coll):
    """The messages into ONE robot from its K neighbours' summaries (decentralized SVBP).

    pos `(1, N, T+1, 2)`: this robot's particles; nb_pos `(K, M, T+1, 2)`, nb_total `(K, M)` (log phi_t + sum of
    t's incoming log messages), nb_from `(K, M)` (log m_{s->t} as t computed it, divided out); coll: a
    `Collision`. Returns log_in `(1, K, N)`, the gradient in this robot's positions `(1, N, T, 2)`, slabs, near.
    """
    coll = Collision(*coll)
    n_nb, n_sender = nb_total.shape
    n_particles = pos.shape[1]
    horizon = pos.shape[2] - 1
    c = np.empty((n_nb, n_sender), pos.dtype)
    tmp = np.empty(n_sender, pos.dtype)
    for k in range(n_nb):
        for j in range(n_sender):
            tmp[j] = -nb_from[k, j] if coll.belief else nb_total[k, j] - nb_from[k, j]
        _log_softmax(tmp, c[k])
    ia = np.arange(n_nb)  # pair k: neighbour k (the "a" side) -> this robot (index 0 of pos)
    ib = np.zeros(n_nb, np.int64)
    log_in = np.empty((1, n_nb, n_particles), pos.dtype)
    grad = np.zeros((1, n_particles, horizon, 2), pos.dtype)
    # only the messages into this robot are wanted: no output for the other direction
    no_log_m_a = np.empty((0, n_sender), pos.dtype)
    no_grad_a = np.empty((0, n_sender, horizon, 2), pos.dtype)
    slabs, near = _collide(
        nb_pos,
        pos,
        ia,
        ib,
        c,
        c,
        coll.alpha,
        coll.r2,
        coll.beta,
        coll.swirl_cos,
        coll.swirl_sin,
        False,
        log_in[0],
        grad,
        no_log_m_a,
        no_grad_a,
    )
    return log_in, grad, slabs, near


@njit(**_OPTS)
def _collide(pa, pb, ia, ib, c_ab, c_ba, alpha, r2, beta, cs, sn, want_a, log_m_b, grad_b, log_m_a, grad_a):
    """The pair loop of the collision messages: writes log_m_b, log_m_a (rows per pair) and adds into grad_b,
    grad_a (which may be the same array when pa is pb); returns (slabs, near). Pair q is robot ra = ia[q] of pa
    (the "a" side, particles j) and robot rb = ib[q] of pb (the "b" side, particles i). Each gradient term
    (along p_b - p_a for b, p_a - p_b for a) is turned counter-clockwise by the swirl angle (cs, sn = its cos,
    sin): equal and opposite for the two robots of a pair, so two robots meeting head-on both veer to their right.

    Work beyond the distance test is proportional to the particle pairs within r: only their factor values, exps
    and gradient terms are computed (a list of them is kept); far pairs enter the messages through plain sums.
    """
    n_a = pa.shape[1]
    n_b = pb.shape[1]
    horizon = pa.shape[2] - 1
    n_pairs = ia.shape[0]
    box_a = _boxes(pa)
    box_b = _boxes(pb)
    # Scratch and constants in the input dtype, so that pow and exp run in single precision for float32 input
    # (several times faster than double; the other arithmetic may promote, it is cheap).
    lp = np.zeros((n_a, n_b), pb.dtype)  # log psi summed over time, for the pairs that came within r
    hit = np.zeros((n_a, n_b), np.uint8)  # 1 where the pair came within r at some step
    w_ab = np.empty((n_a, n_b), pb.dtype)  # softmax weights of the near terms, a -> b and b -> a
    w_ba = np.empty((n_a, n_b), pb.dtype)
    uj = np.empty(n_a * n_b, np.int64)  # the distinct near (j, i)
    ui = np.empty(n_a * n_b, np.int64)
    cap = horizon * n_a * n_b
    rk = np.empty(cap, np.int64)  # one record per (k, j, i) within r: k, j, i, d log psi / d p scale, p_a - p_b
    rj = np.empty(cap, np.int64)
    ri = np.empty(cap, np.int64)
    rs = np.empty(cap, pb.dtype)
    rdx = np.empty(cap, pb.dtype)
    rdy = np.empty(cap, pb.dtype)
    cand = np.empty(n_b + 1, np.int64)
    inside = np.empty(n_b + 1, np.int64)
    d2s = np.empty(n_b, pb.dtype)
    consts = np.empty(6, pb.dtype)
    consts[0] = 1.0 / r2
    consts[1] = 0.5 * beta
    consts[2] = 1e-12 * r2
    consts[3] = beta
    consts[4] = cs
    consts[5] = sn
    inv_r2, half_beta, d2_floor, beta_t, cs_t, sn_t = consts[0], consts[1], consts[2], consts[3], consts[4], consts[5]
    r = math.sqrt(r2)
    slabs = 0
    near = 0
    for q in range(n_pairs):
        ra = ia[q]
        rb = ib[q]
        n_rec = 0
        n_hit = 0
        for k in range(horizon):
            gx = max(box_b[rb, k, 0] - box_a[ra, k, 2], box_a[ra, k, 0] - box_b[rb, k, 2], 0.0)
            gy = max(box_b[rb, k, 1] - box_a[ra, k, 3], box_a[ra, k, 1] - box_b[rb, k, 3], 0.0)
            if gx * gx + gy * gy >= r2:
                continue
            slabs += 1
            al = alpha[k]
            # b's particles within r of a's box, then a's particles within r of b's box against those
            n_c = 0
            for i in range(n_b):
                x = pb[rb, i, k + 1, 0]
                y = pb[rb, i, k + 1, 1]
                cand[n_c] = i
                n_c += (
                    (box_a[ra, k, 0] - r < x)
                    & (x < box_a[ra, k, 2] + r)
                    & (box_a[ra, k, 1] - r < y)
                    & (y < box_a[ra, k, 3] + r)
                )
            for j in range(n_a):
                xa = pa[ra, j, k + 1, 0]
                ya = pa[ra, j, k + 1, 1]
                if not (
                    box_b[rb, k, 0] - r < xa < box_b[rb, k, 2] + r and box_b[rb, k, 1] - r < ya < box_b[rb, k, 3] + r
                ):
                    continue
                # branch-free compaction of the pairs within r (a data-dependent branch mispredicts often)
                n_in = 0
                for c_i in range(n_c):
                    i = cand[c_i]
                    dx = xa - pb[rb, i, k + 1, 0]
                    dy = ya - pb[rb, i, k + 1, 1]
                    d2 = dx * dx + dy * dy
                    d2s[c_i] = d2
                    inside[n_in] = c_i
                    n_in += d2 < r2
                for h in range(n_in):
                    c_i = inside[h]
                    i = cand[c_i]
                    d2 = max(d2s[c_i], d2_floor)
                    pw = (d2 * inv_r2) ** half_beta  # (d/r)^beta
                    lp[j, i] += al * (pw - 1.0)
                    if hit[j, i] == 0:
                        hit[j, i] = 1
                        uj[n_hit] = j
                        ui[n_hit] = i
                        n_hit += 1
                    rk[n_rec] = k
                    rj[n_rec] = j
                    ri[n_rec] = i
                    rs[n_rec] = al * beta_t * pw / d2  # grad_{p_b} log psi = rs (p_b - p_a)
                    dx = xa - pb[rb, i, k + 1, 0]
                    dy = ya - pb[rb, i, k + 1, 1]
                    rdx[n_rec] = cs_t * dx - sn_t * dy  # p_a - p_b, turned by the swirl
                    rdy[n_rec] = sn_t * dx + cs_t * dy
                    n_rec += 1
        near += n_rec
        _messages(c_ab[q], lp, hit, uj, ui, n_hit, True, log_m_b[q], w_ab)
        for h in range(n_rec):  # grad_b = -sum_j w_ji rs (p_a - p_b)
            f = w_ab[rj[h], ri[h]] * rs[h]
            grad_b[rb, ri[h], rk[h], 0] -= f * rdx[h]
            grad_b[rb, ri[h], rk[h], 1] -= f * rdy[h]
        if want_a:
            _messages(c_ba[q], lp, hit, uj, ui, n_hit, False, log_m_a[q], w_ba)
            for h in range(n_rec):
                f = w_ba[rj[h], ri[h]] * rs[h]
                grad_a[ra, rj[h], rk[h], 0] += f * rdx[h]
                grad_a[ra, rj[h], rk[h], 1] += f * rdy[h]
        for h in range(n_hit):  # reset the scratch of this pair
            lp[uj[h], ui[h]] = 0.0
            hit[uj[h], ui[h]] = 0
    return slabs, near


@njit(**{**_OPTS, "fastmath": True})
def _kernel_times(kmat, y, ky, krow):
    """ky = K y and krow = K 1 for one particle set (fastmath: the inner loops vectorize)."""
    n_particles, d_n = y.shape
    for i in range(n_particles):
        s = 0.0
        for d in range(d_n):
            ky[i, d] = 0.0
        for j in range(n_particles):
            kij = kmat[i, j]
            s += kij
            for d in range(d_n):
                ky[i, d] += kij * y[j, d]
        krow[i] = s


@njit(**{**_OPTS, "fastmath": True})
def _sq_dists(x, sq):
    """sq[i, j] = ||x_i - x_j||^2 for one particle set `(N, D)`. fastmath and an accumulator in the input dtype
    let the sum over D vectorize."""
    n_particles, d_n = x.shape
    zero = np.zeros(1, x.dtype)
    for i in range(n_particles):
        sq[i, i] = 0.0
        for j in range(i + 1, n_particles):
            s = zero[0]
            for d in range(d_n):
                diff = x[i, d] - x[j, d]
                s += diff * diff
            sq[i, j] = s
            sq[j, i] = s


@njit(**_OPTS)
def _select(a, k):
    """The k-th smallest value of a (reordered in place): quickselect with a median-of-three pivot and
    branch-free three-way partitions (< pivot, == pivot, > pivot), so random data causes no branch mispredictions
    and repeated values no quadratic time. numba's np.partition copies and is several times slower here."""
    lo = 0
    hi = a.shape[0] - 1
    while hi - lo >= 16:
        mid = (lo + hi) // 2
        x, y, z = a[lo], a[mid], a[hi]
        pivot = max(min(x, y), min(max(x, y), z))  # median of three: an element of a, so each pass shrinks
        if pivot != pivot:  # NaN: no pass would shrink the range; the median is undefined anyway
            return pivot
        store = lo
        for i in range(lo, hi + 1):  # [lo, store) < pivot <= [store, i)
            v = a[i]
            a[i] = a[store]
            a[store] = v
            store += v < pivot
        if k < store:
            hi = store - 1
            continue
        eq = store
        for i in range(store, hi + 1):  # [store, eq) == pivot < [eq, i)
            v = a[i]
            a[i] = a[eq]
            a[eq] = v
            eq += v <= pivot
        if k < eq:
            return pivot
        lo = eq
    for i in range(lo + 1, hi + 1):  # insertion sort of the last few
        v = a[i]
        j = i - 1
        while j >= lo and a[j] > v:
            a[j + 1] = a[j]
            j -= 1
        a[j + 1] = v
    return a[k]


@njit(**_OPTS)
def stein_move(particles, pos_grad, A, B, stein):
    """Score, Stein direction (paper Eq. 6) and one Adam ascent step, for R particle sets at once.

    particles: `Particles` (controls x, score_phi, m, v `(R, N, D)`, D = 2T; `step`: the Adam step count after
    this step, >= 1); pos_grad `(R, N, T, 2)`: the gradient of the incoming log messages in the positions
    k = 1..T, taken to the controls by the reverse pass through x' = A x + B u; stein: `SteinStep` (bandwidth
    <= 0: median heuristic h = bandwidth_scale[r] x median(d^2) / log N for set r, floor 1e-6, as
    `runtime.kernels.median_bandwidth`; one scale of shape (1,) serves every set; score_clip[r] > 0: each
    particle's score of the unary, grad_U log phi, is scaled down to that norm where it is longer, before the
    messages' part is added).

    gamma_i = 1/N sum_j [k(x_j, x_i) score_j + 2/h (x_i - x_j) k(x_j, x_i)] = 1/N [K (score - 2/h x) + 2/h x K1]_i.
    Returns new x, m, v (fresh arrays: the caller's state is not modified).
    """
    particles, stein = Particles(*particles), SteinStep(*stein)
    x, score_phi, m, v, step = particles.controls, particles.score_phi, particles.m, particles.v, particles.step
    h_fixed, lr, beta1, beta2, eps = stein.bandwidth, stein.lr, stein.beta1, stein.beta2, stein.eps
    h_scale = stein.bandwidth_scale
    clip = stein.score_clip
    n_sets, n_particles, d_n = x.shape
    x_new = np.empty_like(x)
    m_new = np.empty_like(m)
    v_new = np.empty_like(v)
    score = np.empty((n_particles, d_n), x.dtype)
    y = np.empty((n_particles, d_n), x.dtype)
    sq = np.empty((n_particles, n_particles), x.dtype)
    kmat = np.empty((n_particles, n_particles), x.dtype)
    upper = np.empty(n_particles * (n_particles - 1) // 2, x.dtype)
    ky = np.empty((n_particles, d_n), x.dtype)
    krow = np.empty(n_particles, x.dtype)
    nih = np.empty(1, x.dtype)
    log_n = math.log(max(n_particles, 2))
    c1 = 1.0 - beta1**step
    c2 = 1.0 - beta2**step
    inv_n = 1.0 / n_particles
    flat_g = pos_grad.reshape(n_sets, n_particles, d_n)
    g_full = np.zeros(d_n + 2, np.float64)  # positions k = 0..T (k = 0 is fixed)
    no_vel = np.zeros(0, np.float64)
    for r in range(n_sets):
        # score = grad log phi (capped at the set's clip) + (grad of the messages in the positions) through the dynamics
        cap = clip[r if clip.shape[0] > 1 else 0]
        for i in range(n_particles):
            s2 = 0.0
            for d in range(d_n):
                score[i, d] = score_phi[r, i, d]
                s2 += score[i, d] * score[i, d]
            if cap > 0.0 and s2 > cap * cap:
                f = cap / math.sqrt(s2)
                for d in range(d_n):
                    score[i, d] *= f
            for d in range(d_n):
                g_full[d + 2] = flat_g[r, i, d]
            _adjoint(A, B, False, g_full, no_vel, score[i])
        _sq_dists(x[r], sq)
        if h_fixed > 0:
            h = h_fixed
        else:
            # median of the N^2 entries = of the off-diagonal pairs with the N zeros of the diagonal counted
            q = 0
            for i in range(n_particles):
                for j in range(i + 1, n_particles):
                    upper[q] = sq[i, j]
                    q += 1
            k_med = (n_particles * n_particles) // 2
            med = 0.0 if k_med < n_particles else _select(upper, (k_med - n_particles) // 2)
            h = max(h_scale[r if h_scale.shape[0] > 1 else 0] * med / log_n, 1e-6)
        nih[0] = -1.0 / h
        neg_inv_h = nih[0]  # in the input dtype: exp runs in single precision for float32
        two_h = 2.0 / h
        for i in range(n_particles):
            kmat[i, i] = 1.0
            for j in range(i + 1, n_particles):
                e = math.exp(sq[i, j] * neg_inv_h)
                kmat[i, j] = e
                kmat[j, i] = e
            for d in range(d_n):
                y[i, d] = score[i, d] - two_h * x[r, i, d]
        _kernel_times(kmat, y, ky, krow)
        for i in range(n_particles):
            ci = two_h * krow[i]
            for d in range(d_n):
                g = (ky[i, d] + ci * x[r, i, d]) * inv_n
                mi = beta1 * m[r, i, d] + (1.0 - beta1) * g
                vi = beta2 * v[r, i, d] + (1.0 - beta2) * g * g
                m_new[r, i, d] = mi
                v_new[r, i, d] = vi
                x_new[r, i, d] = x[r, i, d] + (lr / c1) * mi / (math.sqrt(vi / c2) + eps)
    return x_new, m_new, v_new


@njit(**_OPTS)
def move_evaluate(grad, particles, stein, ev):
    """`stein_move` then `rollout_unary` at the moved particles: a `Moved`."""
    ev = _evaluation(ev)
    u, m, v = stein_move(particles, grad, ev.A, ev.B, stein)
    pos, vel, log_phi, score = rollout_unary(u, ev)
    return Moved(u, m, v, pos, vel, log_phi, score)


@njit(**_OPTS)
def swarm_iterations(iters, pos, log_phi, log_in, ia, ib, coll, particles, stein, ev):
    """`iters` >= 1 centralized SVBP-MPC iterations in one call: per iteration `swarm_messages` and
    `move_evaluate`. pos `(R, N, T+1, 2)`, log_phi `(R, N)`, log_in `(R, R, N)`, the robot pairs ia < ib;
    `particles.step`: the Adam step count of the first iteration. Returns an `Iterated` (pos `(R, N, 2(T+1))`;
    slabs and near summed over the iterations)."""
    coll, particles, stein, ev = Collision(*coll), Particles(*particles), SteinStep(*stein), _evaluation(ev)
    n_robots, n_particles = log_phi.shape
    slabs = 0
    near = 0
    moved = Moved(
        particles.controls,
        particles.m,
        particles.v,
        pos.reshape(n_robots, n_particles, -1),
        np.empty((n_robots, n_particles, particles.controls.shape[2]), particles.controls.dtype),
        log_phi,
        particles.score_phi,
    )
    for it in range(iters):
        log_in, grad, s, nr = swarm_messages(pos, log_phi, log_in, ia, ib, coll)
        p = Particles(moved.controls, moved.score_phi, moved.m, moved.v, particles.step + it)
        moved = move_evaluate(grad, p, stein, ev)
        pos = moved.pos.reshape(n_robots, n_particles, -1, 2)
        log_phi = moved.log_phi
        slabs += s
        near += nr
    return Iterated(moved, log_in, slabs, near)


@njit(**_OPTS)
def robot_iteration(pos, nb_pos, nb_total, nb_from, coll, particles, stein, ev):
    """One decentralized iteration of one robot in one call: `robot_messages` then `move_evaluate`; an
    `Iterated`."""
    coll, particles, stein, ev = Collision(*coll), Particles(*particles), SteinStep(*stein), _evaluation(ev)
    log_in, grad, slabs, near = robot_messages(pos, nb_pos, nb_total, nb_from, coll)
    return Iterated(move_evaluate(grad, particles, stein, ev), log_in, slabs, near)
