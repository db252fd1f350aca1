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

They take and return numpy arrays (zero-copy views of the torch tensors the planner holds; `runtime.costs` and
`runtime.mpc` wrap them). The readable torch forms in `runtime.costs`, `runtime.kernels` and `runtime.optim` are
the reference: tests check these kernels against them and against autograd. Compiled on first use and cached on
disk (`cache=True`), one specialization per dtype; float32 input keeps exp/pow in single precision.

Shapes: B robots, N particles, T horizon, K neighbours; flat trajectories are time-major (x_0, y_0, x_1, ...).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_OPTS = {"cache": True, "fastmath": False, "nogil": True, "error_model": "numpy"}


@njit(**_OPTS)
def unary_kernel(
    pos,  # B N 2(T+1)
    vel,  # B N 2Tv
    u,  # B N 2T
    goal,  # B 2
    w_goal,  # 2(T+1)
    w_vel,  # 2Tv
    w_ctrl,  # 2T
    w_obs,  # T: obstacle weight of k = 1..T
    o_center,  # O 2
    o_half,  # O 2
    o_radius,  # O
    max_speed,
    max_control,
    bound_weight,
    margin,
    power,
):
    """Cost (B, N) and its gradients in pos, vel, u (shapes of the inputs); see `runtime.costs.unary_cost`."""
    b_n, n_n, d_p = pos.shape
    t_p = d_p // 2
    n_obs = o_center.shape[0]
    cost = np.zeros((b_n, n_n), pos.dtype)
    g_pos = np.empty_like(pos)
    g_vel = np.empty_like(vel)
    g_u = np.empty_like(u)
    near = np.empty(n_obs, np.int64)
    for b in range(b_n):
        gx = goal[b, 0]
        gy = goal[b, 1]
        # Obstacles within reach of this robot's particle bounding box (k = 1..T).
        lox = hix = pos[b, 0, 2]
        loy = hiy = pos[b, 0, 3]
        for n in range(n_n):
            for k in range(1, t_p):
                x = pos[b, n, 2 * k]
                y = pos[b, n, 2 * k + 1]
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
        for n in range(n_n):
            c = 0.0
            for k in range(t_p):
                dx = pos[b, n, 2 * k] - gx
                dy = pos[b, n, 2 * k + 1] - gy
                ex = w_goal[2 * k] * dx
                ey = w_goal[2 * k + 1] * dy
                c += 0.5 * (ex * dx + ey * dy)
                g_pos[b, n, 2 * k] = ex
                g_pos[b, n, 2 * k + 1] = ey
            for which in range(2):
                x = vel if which == 0 else u
                g = g_vel if which == 0 else g_u
                w = w_vel if which == 0 else w_ctrl
                limit = max_speed if which == 0 else max_control
                for k in range(x.shape[2] // 2):
                    vx = x[b, n, 2 * k]
                    vy = x[b, n, 2 * k + 1]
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
                    g[b, n, 2 * k] = ex
                    g[b, n, 2 * k + 1] = ey
            for q in range(n_near):
                o = near[q]
                cx = o_center[o, 0]
                cy = o_center[o, 1]
                hx = o_half[o, 0]
                hy = o_half[o, 1]
                reach = o_radius[o] + margin
                for k in range(1, t_p):
                    dx = pos[b, n, 2 * k] - cx
                    dy = pos[b, n, 2 * k + 1] - cy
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
                    g_pos[b, n, 2 * k] += s * ddx
                    g_pos[b, n, 2 * k + 1] += s * ddy
            cost[b, n] = c
    return cost, g_pos, g_vel, g_u


@njit(**_OPTS)
def _adjoint(a, b, vel_is_state, g_pos, g_vel, g_u):
    """Reverse pass through x_{k+1} = A x_k + B u_k (4 states, `pad_step_model`): adds d L / d u_k into g_u
    `(2T,)` given the gradients in the positions g_pos `(2(T+1),)` (k = 0..T) and the velocities g_vel `(2T,)`
    (empty: none). Scalar code: these 4 x 4 products are too small for loops."""
    t_n = g_u.shape[0] // 2
    has_vel = g_vel.shape[0] > 0
    s_vel = vel_is_state and has_vel
    u_vel = has_vel and not vel_is_state
    a00, a01, a02, a03 = a[0, 0], a[0, 1], a[0, 2], a[0, 3]
    a10, a11, a12, a13 = a[1, 0], a[1, 1], a[1, 2], a[1, 3]
    a20, a21, a22, a23 = a[2, 0], a[2, 1], a[2, 2], a[2, 3]
    a30, a31, a32, a33 = a[3, 0], a[3, 1], a[3, 2], a[3, 3]
    b00, b01, b10, b11, b20, b21, b30, b31 = b[0, 0], b[0, 1], b[1, 0], b[1, 1], b[2, 0], b[2, 1], b[3, 0], b[3, 1]
    l0 = g_pos[2 * t_n]
    l1 = g_pos[2 * t_n + 1]
    l2 = g_vel[2 * t_n - 2] if s_vel else 0.0
    l3 = g_vel[2 * t_n - 1] if s_vel else 0.0
    for k in range(t_n - 1, -1, -1):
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
def rollout_unary(u, start, goal, a, b, vel_is_state, unary_consts):
    """Rollout through x_{k+1} = A x_k + B u_k and the unary at every particle.

    u `(B, N, 2T)`, start `(B, 4)`, goal `(B, 2)`, A `(4, 4)`, B `(4, 2)` (`pad_step_model`), unary_consts: the
    arguments of `unary_kernel` after goal (`runtime.costs.prepare_unary`). Returns pos `(B, N, 2(T+1))`, vel
    `(B, N, 2T)` (the state's velocity after each step, or the controls), log phi = -cost `(B, N)` and its gradient
    in the controls `(B, N, 2T)` (by the reverse recurrence: O(T) per particle, where the dense maps of
    `runtime.dynamics.maps` cost O(T^2)).
    """
    b_n, n_n, d_u = u.shape
    t_n = d_u // 2
    pos = np.empty((b_n, n_n, 2 * (t_n + 1)), u.dtype)
    vel = np.empty((b_n, n_n, d_u), u.dtype)
    # the 24 coefficients as scalars (kept in registers: the stores to pos could alias the arrays otherwise)
    a00, a01, a02, a03 = a[0, 0], a[0, 1], a[0, 2], a[0, 3]
    a10, a11, a12, a13 = a[1, 0], a[1, 1], a[1, 2], a[1, 3]
    a20, a21, a22, a23 = a[2, 0], a[2, 1], a[2, 2], a[2, 3]
    a30, a31, a32, a33 = a[3, 0], a[3, 1], a[3, 2], a[3, 3]
    b00, b01, b10, b11, b20, b21, b30, b31 = b[0, 0], b[0, 1], b[1, 0], b[1, 1], b[2, 0], b[2, 1], b[3, 0], b[3, 1]
    for r in range(b_n):
        for n in range(n_n):
            x0, x1, x2, x3 = start[r, 0], start[r, 1], start[r, 2], start[r, 3]
            pos[r, n, 0] = x0
            pos[r, n, 1] = x1
            for k in range(t_n):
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
    cost, g_pos, g_vel, g_u = unary_kernel(pos, vel, u, goal, *unary_consts)
    for r in range(b_n):
        for n in range(n_n):  # grad_U cost; the score is its negative
            _adjoint(a, b, vel_is_state, g_pos[r, n], g_vel[r, n], g_u[r, n])
    return pos, vel, -cost, -g_u


@njit(**_OPTS)
def _boxes(p):
    """Per robot and time step k = 1..T, the bounding box of the particles: `(R, N, T+1, 2) -> (R, T, 4)`
    (lo x, lo y, hi x, hi y)."""
    r_n, n_n, t_p, _ = p.shape
    box = np.empty((r_n, t_p - 1, 4), p.dtype)
    for r in range(r_n):
        for k in range(1, t_p):
            lx = hx = p[r, 0, k, 0]
            ly = hy = p[r, 0, k, 1]
            for i in range(1, n_n):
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
def collision_kernel(pa, pb, ia, ib, c_ab, c_ba, alpha, r2, beta, want_a):
    """PBP messages through the collision factor and their gradients; see `runtime.costs.collision_messages`.

    pa `(Ra, Na, T+1, 2)`, pb `(Rb, Nb, T+1, 2)`: particle trajectories (k = 0 is the shared start and is not
    evaluated), ia/ib `(P,)`, c_ab `(P, Na)`, c_ba `(P, Nb)` (read only when `want_a`), alpha `(T,)` for k = 1..T.
    Returns log_m_b `(P, Nb)`, grad_b `(Rb, Nb, T, 2)`, log_m_a `(P, Na)` and grad_a `(Ra, Na, T, 2)` (zeros when
    not `want_a`), the number of (pair, time) slabs whose bounding boxes come within r, and the number of particle
    pairs within r.
    """
    t_n = pa.shape[2] - 1
    p_n = ia.shape[0]
    log_m_b = np.empty((p_n, pb.shape[1]), pb.dtype)
    grad_b = np.zeros((pb.shape[0], pb.shape[1], t_n, 2), pb.dtype)
    log_m_a = np.zeros((p_n, pa.shape[1]), pa.dtype)
    grad_a = np.zeros((pa.shape[0] if want_a else 0, pa.shape[1], t_n, 2), pa.dtype)
    slabs, near = _collide(pa, pb, ia, ib, c_ab, c_ba, alpha, r2, beta, want_a, log_m_b, grad_b, log_m_a, grad_a)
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
def swarm_messages(pos, log_phi, log_in, ia, ib, belief, alpha, r2, beta):
    """All messages of a centralized SVBP iteration, each unordered robot pair (a, b) evaluated once.

    pos `(B, N, T+1, 2)`, log_phi `(B, N)`, log_in `(B, B, N)` (slot t = the message from robot t, from the last
    iteration), ia < ib `(P,)`. Coefficients (as `runtime.mpc.Planner.coefficients`): belief: log_softmax(-log m_{b->a})
    at a's particles; otherwise log_softmax(log phi_a + sum_t log m_{t->a} - log m_{b->a}). Returns the new log_in
    `(B, B, N)`, the gradient of each robot's incoming log messages in its positions `(B, N, T, 2)`, slabs, near.
    """
    b_n, n_n = log_phi.shape
    p_n = ia.shape[0]
    total = np.zeros((b_n, n_n), log_phi.dtype)
    for b in range(b_n):
        for i in range(n_n):
            s = log_phi[b, i]
            for t in range(b_n):
                s += log_in[b, t, i]
            total[b, i] = s
    c_ab = np.empty((p_n, n_n), log_phi.dtype)
    c_ba = np.empty((p_n, n_n), log_phi.dtype)
    tmp = np.empty(n_n, log_phi.dtype)
    for q in range(p_n):
        for snd, rcv, out in ((ia[q], ib[q], c_ab), (ib[q], ia[q], c_ba)):
            for i in range(n_n):
                tmp[i] = -log_in[snd, rcv, i] if belief else total[snd, i] - log_in[snd, rcv, i]
            _log_softmax(tmp, out[q])
    log_m_b = np.empty((p_n, n_n), pos.dtype)
    log_m_a = np.empty((p_n, n_n), pos.dtype)
    grad = np.zeros((b_n, n_n, pos.shape[2] - 1, 2), pos.dtype)
    slabs, near = _collide(pos, pos, ia, ib, c_ab, c_ba, alpha, r2, beta, True, log_m_b, grad, log_m_a, grad)
    new_in = np.zeros_like(log_in)
    for q in range(p_n):
        new_in[ib[q], ia[q], :] = log_m_b[q]
        new_in[ia[q], ib[q], :] = log_m_a[q]
    return new_in, grad, slabs, near


@njit(**_OPTS)
def robot_messages(pos, nb_pos, nb_total, nb_from, belief, alpha, r2, beta):
    """The messages into ONE robot from its K neighbours' summaries (decentralized SVBP).

    pos `(1, N, T+1, 2)`: this robot's particles; nb_pos `(K, M, T+1, 2)`, nb_total `(K, M)` (log phi_t + sum of
    t's incoming log messages), nb_from `(K, M)` (log m_{s->t} as t computed it, divided out). Returns log_in
    `(1, K, N)`, the gradient in this robot's positions `(1, N, T, 2)`, slabs, near.
    """
    k_n, m_n = nb_total.shape
    c = np.empty((k_n, m_n), pos.dtype)
    tmp = np.empty(m_n, pos.dtype)
    for k in range(k_n):
        for j in range(m_n):
            tmp[j] = -nb_from[k, j] if belief else nb_total[k, j] - nb_from[k, j]
        _log_softmax(tmp, c[k])
    ia = np.arange(k_n)
    ib = np.zeros(k_n, np.int64)
    log_in = np.empty((1, k_n, pos.shape[1]), pos.dtype)
    grad = np.zeros((1, pos.shape[1], pos.shape[2] - 1, 2), pos.dtype)
    unused = np.zeros((0, nb_pos.shape[1], pos.shape[2] - 1, 2), pos.dtype)
    slabs, near = _collide(nb_pos, pos, ia, ib, c, c, alpha, r2, beta, False, log_in[0], grad, c, unused)
    return log_in, grad, slabs, near


@njit(**_OPTS)
def _collide(pa, pb, ia, ib, c_ab, c_ba, alpha, r2, beta, want_a, log_m_b, grad_b, log_m_a, grad_a):
    """The pair loop of the collision messages: writes log_m_b, log_m_a (rows per pair) and adds into grad_b,
    grad_a (which may be the same array when pa is pb); returns (slabs, near).

    Work beyond the distance test is proportional to the particle pairs within r: only their factor values, exps
    and gradient terms are computed (a list of them is kept); far pairs enter the messages through plain sums.
    """
    na = pa.shape[1]
    nb = pb.shape[1]
    t_n = pa.shape[2] - 1
    p_n = ia.shape[0]
    box_a = _boxes(pa)
    box_b = _boxes(pb)
    # Scratch and constants in the input dtype, so that pow and exp run in single precision for float32 input
    # (several times faster than double; the other arithmetic may promote, it is cheap).
    lp = np.zeros((na, nb), pb.dtype)  # log psi summed over time, for the pairs that came within r
    hit = np.zeros((na, nb), np.uint8)  # 1 where the pair came within r at some step
    w_ab = np.empty((na, nb), pb.dtype)  # softmax weights of the near terms, a -> b and b -> a
    w_ba = np.empty((na, nb), pb.dtype)
    uj = np.empty(na * nb, np.int64)  # the distinct near (j, i)
    ui = np.empty(na * nb, np.int64)
    cap = t_n * na * nb
    rk = np.empty(cap, np.int64)  # one record per (k, j, i) within r: k, j, i, d log psi / d p scale, p_a - p_b
    rj = np.empty(cap, np.int64)
    ri = np.empty(cap, np.int64)
    rs = np.empty(cap, pb.dtype)
    rdx = np.empty(cap, pb.dtype)
    rdy = np.empty(cap, pb.dtype)
    cand = np.empty(nb + 1, np.int64)
    inside = np.empty(nb + 1, np.int64)
    d2s = np.empty(nb, pb.dtype)
    consts = np.empty(4, pb.dtype)
    consts[0] = 1.0 / r2
    consts[1] = 0.5 * beta
    consts[2] = 1e-12 * r2
    consts[3] = beta
    inv_r2, half_beta, d2_floor, beta_t = consts[0], consts[1], consts[2], consts[3]
    r = math.sqrt(r2)
    slabs = 0
    near = 0
    for q in range(p_n):
        a = ia[q]
        b = ib[q]
        n_rec = 0
        n_hit = 0
        for k in range(t_n):
            gx = max(box_b[b, k, 0] - box_a[a, k, 2], box_a[a, k, 0] - box_b[b, k, 2], 0.0)
            gy = max(box_b[b, k, 1] - box_a[a, k, 3], box_a[a, k, 1] - box_b[b, k, 3], 0.0)
            if gx * gx + gy * gy >= r2:
                continue
            slabs += 1
            al = alpha[k]
            # b's particles within r of a's box, then a's particles within r of b's box against those
            n_c = 0
            for i in range(nb):
                x = pb[b, i, k + 1, 0]
                y = pb[b, i, k + 1, 1]
                cand[n_c] = i
                n_c += (
                    (box_a[a, k, 0] - r < x)
                    & (x < box_a[a, k, 2] + r)
                    & (box_a[a, k, 1] - r < y)
                    & (y < box_a[a, k, 3] + r)
                )
            for j in range(na):
                xa = pa[a, j, k + 1, 0]
                ya = pa[a, j, k + 1, 1]
                if not (box_b[b, k, 0] - r < xa < box_b[b, k, 2] + r and box_b[b, k, 1] - r < ya < box_b[b, k, 3] + r):
                    continue
                # branch-free compaction of the pairs within r (a data-dependent branch mispredicts often)
                n_in = 0
                for c_i in range(n_c):
                    i = cand[c_i]
                    dx = xa - pb[b, i, k + 1, 0]
                    dy = ya - pb[b, i, k + 1, 1]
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
                    rdx[n_rec] = xa - pb[b, i, k + 1, 0]
                    rdy[n_rec] = ya - pb[b, i, k + 1, 1]
                    n_rec += 1
        near += n_rec
        _messages(c_ab[q], lp, hit, uj, ui, n_hit, True, log_m_b[q], w_ab)
        for h in range(n_rec):  # grad_b = -sum_j w_ji rs (p_a - p_b)
            f = w_ab[rj[h], ri[h]] * rs[h]
            grad_b[b, ri[h], rk[h], 0] -= f * rdx[h]
            grad_b[b, ri[h], rk[h], 1] -= f * rdy[h]
        if want_a:
            _messages(c_ba[q], lp, hit, uj, ui, n_hit, False, log_m_a[q], w_ba)
            for h in range(n_rec):
                f = w_ba[rj[h], ri[h]] * rs[h]
                grad_a[a, rj[h], rk[h], 0] += f * rdx[h]
                grad_a[a, rj[h], rk[h], 1] += f * rdy[h]
        for h in range(n_hit):  # reset the scratch of this pair
            lp[uj[h], ui[h]] = 0.0
            hit[uj[h], ui[h]] = 0
    return slabs, near


@njit(**{**_OPTS, "fastmath": True})
def _kernel_times(kmat, y, ky, krow):
    """ky = K y and krow = K 1 for one particle set (fastmath: the inner loops vectorize)."""
    n_n, d_n = y.shape
    for i in range(n_n):
        s = 0.0
        for d in range(d_n):
            ky[i, d] = 0.0
        for j in range(n_n):
            kij = kmat[i, j]
            s += kij
            for d in range(d_n):
                ky[i, d] += kij * y[j, d]
        krow[i] = s


@njit(**{**_OPTS, "fastmath": True})
def _sq_dists(x, sq):
    """sq[i, j] = ||x_i - x_j||^2 for one particle set `(N, D)`. fastmath and an accumulator in the input dtype
    let the sum over D vectorize."""
    n_n, d_n = x.shape
    zero = np.zeros(1, x.dtype)
    for i in range(n_n):
        sq[i, i] = 0.0
        for j in range(i + 1, n_n):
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
def stein_move(x, score_phi, pos_grad, a_mat, b_mat, m, v, step, h_fixed, lr, beta1, beta2, eps):
    """Score, Stein direction (paper Eq. 6) and one Adam ascent step, for B particle sets at once.

    x, score_phi, m, v `(B, N, D)` (D = 2T controls); pos_grad `(B, N, T, 2)`: the gradient of the incoming log
    messages in the positions k = 1..T, taken to the controls by the reverse pass through x' = A x + B u.
    `h_fixed <= 0`: median heuristic h = median(d^2) / log N (floor 1e-6), as `runtime.kernels.median_bandwidth`.
    `step`: the Adam step count after this step (>= 1).

    gamma_i = 1/N sum_j [k(x_j, x_i) score_j + 2/h (x_i - x_j) k(x_j, x_i)] = 1/N [K (score - 2/h x) + 2/h x K1]_i.
    Returns new x, m, v (fresh arrays: the caller's state is not modified).
    """
    b_n, n_n, d_n = x.shape
    x_new = np.empty_like(x)
    m_new = np.empty_like(m)
    v_new = np.empty_like(v)
    score = np.empty((n_n, d_n), x.dtype)
    y = np.empty((n_n, d_n), x.dtype)
    sq = np.empty((n_n, n_n), x.dtype)
    kmat = np.empty((n_n, n_n), x.dtype)
    upper = np.empty(n_n * (n_n - 1) // 2, x.dtype)
    ky = np.empty((n_n, d_n), x.dtype)
    krow = np.empty(n_n, x.dtype)
    nih = np.empty(1, x.dtype)
    log_n = math.log(max(n_n, 2))
    c1 = 1.0 - beta1**step
    c2 = 1.0 - beta2**step
    inv_n = 1.0 / n_n
    flat_g = pos_grad.reshape(b_n, n_n, d_n)
    g_full = np.zeros(d_n + 2, np.float64)  # positions k = 0..T (k = 0 is fixed)
    no_vel = np.zeros(0, np.float64)
    for b in range(b_n):
        # score = grad log phi + (grad of the messages in the positions) through the dynamics
        for i in range(n_n):
            for d in range(d_n):
                score[i, d] = score_phi[b, i, d]
                g_full[d + 2] = flat_g[b, i, d]
            _adjoint(a_mat, b_mat, False, g_full, no_vel, score[i])
        _sq_dists(x[b], sq)
        if h_fixed > 0:
            h = h_fixed
        else:
            # median of the N^2 entries = of the off-diagonal pairs with the N zeros of the diagonal counted
            q = 0
            for i in range(n_n):
                for j in range(i + 1, n_n):
                    upper[q] = sq[i, j]
                    q += 1
            k_med = (n_n * n_n) // 2
            med = 0.0 if k_med < n_n else _select(upper, (k_med - n_n) // 2)
            h = max(med / log_n, 1e-6)
        nih[0] = -1.0 / h
        neg_inv_h = nih[0]  # in the input dtype: exp runs in single precision for float32
        two_h = 2.0 / h
        for i in range(n_n):
            kmat[i, i] = 1.0
            for j in range(i + 1, n_n):
                e = math.exp(sq[i, j] * neg_inv_h)
                kmat[i, j] = e
                kmat[j, i] = e
            for d in range(d_n):
                y[i, d] = score[i, d] - two_h * x[b, i, d]
        _kernel_times(kmat, y, ky, krow)
        for i in range(n_n):
            ci = two_h * krow[i]
            for d in range(d_n):
                g = (ky[i, d] + ci * x[b, i, d]) * inv_n
                mi = beta1 * m[b, i, d] + (1.0 - beta1) * g
                vi = beta2 * v[b, i, d] + (1.0 - beta2) * g * g
                m_new[b, i, d] = mi
                v_new[b, i, d] = vi
                x_new[b, i, d] = x[b, i, d] + (lr / c1) * mi / (math.sqrt(vi / c2) + eps)
    return x_new, m_new, v_new


@njit(**_OPTS)
def move_evaluate(grad, x, score_phi, m, v, step, hyper, ev):
    """`stein_move` then `rollout_unary` at the moved particles. hyper = (h_fixed, lr, beta1, beta2, eps);
    ev = (A, B, vel_is_state, start, goal, unary_consts). Returns the new x, m, v, pos, vel, log phi, score."""
    a, b, vel_is_state, start, goal, unary_consts = ev
    u, m2, v2 = stein_move(x, score_phi, grad, a, b, m, v, step, *hyper)
    pos, vel, log_phi, score = rollout_unary(u, start, goal, a, b, vel_is_state, unary_consts)
    return u, m2, v2, pos, vel, log_phi, score


@njit(**_OPTS)
def swarm_iterations(iters, pos, log_phi, log_in, ia, ib, coll, x, score_phi, m, v, step, hyper, ev):
    """`iters` >= 1 centralized SVBP-MPC iterations in one call: per iteration `swarm_messages` (coll = (belief,
    alpha, r2, beta)) and `move_evaluate`. pos `(B, N, T+1, 2)`; `step`: the Adam step count of the first
    iteration. Returns the new x, m, v, pos `(B, N, 2(T+1))`, vel, log phi, score, log_in, and slabs and near
    summed over the iterations."""
    b_n, n_n = log_phi.shape
    vel = np.empty((b_n, n_n, x.shape[2]), x.dtype)
    slabs = 0
    near = 0
    for it in range(iters):
        log_in, grad, s, nr = swarm_messages(pos, log_phi, log_in, ia, ib, *coll)
        x, m, v, flat, vel, log_phi, score_phi = move_evaluate(grad, x, score_phi, m, v, step + it, hyper, ev)
        pos = flat.reshape(b_n, n_n, -1, 2)
        slabs += s
        near += nr
    return x, m, v, pos.reshape(b_n, n_n, -1), vel, log_phi, score_phi, log_in, slabs, near


@njit(**_OPTS)
def robot_iteration(pos, nb_pos, nb_total, nb_from, coll, x, score_phi, m, v, step, hyper, ev):
    """One decentralized iteration of one robot in one call: `robot_messages` then `move_evaluate`. Returns
    what `swarm_iterations` returns."""
    log_in, grad, slabs, near = robot_messages(pos, nb_pos, nb_total, nb_from, *coll)
    return (*move_evaluate(grad, x, score_phi, m, v, step, hyper, ev), log_in, slabs, near)
