"""Fused CPU kernels for the planning factors (numba), the hot loops of SVBP-MPC.

Each planning iteration evaluates the unary trajectory cost and the collision messages of every robot pair at small
sizes (50 particles, 10-20 steps). In eager torch each of those is 40-80 tensor operations of a few microseconds
each; the dispatch overhead, not arithmetic, sets the time. These kernels compute the same values and analytic
gradients in one pass over the data, with culling done per element: obstacles only for points within reach of
them, the collision factor's power only for particle pairs within the radius r (it is exactly 0 beyond).

They take and return numpy arrays (zero-copy views of the torch tensors the planner holds; `runtime.costs` wraps
them). The readable torch forms in `runtime.costs` are the reference: tests check these kernels against their
autograd gradients. Compiled on first use and cached on disk (`cache=True`), one specialization per dtype.

Shapes: B robots, N particles, T horizon; flat trajectories are time-major (x_0, y_0, x_1, y_1, ...).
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
    d_v = vel.shape[2]
    d_u = u.shape[2]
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
def _boxes(p):
    """Per robot and time step, the bounding box of the particles: `(R, T, N, 2) -> (R, T, 4)` (lo x, lo y, hi x,
    hi y)."""
    r_n, t_n, n_n, _ = p.shape
    box = np.empty((r_n, t_n, 4), p.dtype)
    for r in range(r_n):
        for k in range(t_n):
            lx = hx = p[r, k, 0, 0]
            ly = hy = p[r, k, 0, 1]
            for i in range(1, n_n):
                x = p[r, k, i, 0]
                y = p[r, k, i, 1]
                lx = min(lx, x)
                hx = max(hx, x)
                ly = min(ly, y)
                hy = max(hy, y)
            box[r, k, 0] = lx
            box[r, k, 1] = ly
            box[r, k, 2] = hx
            box[r, k, 3] = hy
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
def collision_kernel(pa, pb, ia, ib, c_ab, c_ba, alpha, r2, beta, want_a):
    """PBP messages through the collision factor and their gradients; see `runtime.costs.collision_messages`.

    pa `(Ra, T, Na, 2)`, pb `(Rb, T, Nb, 2)`, ia/ib `(P,)`, c_ab `(P, Na)`, c_ba `(P, Nb)` (read only when
    `want_a`), alpha `(T,)`. Returns log_m_b `(P, Nb)`, grad_b `(Rb, T, Nb, 2)`, log_m_a `(P, Na)` and grad_a
    `(Ra, T, Na, 2)` (zeros when not `want_a`), the number of (pair, time) slabs whose bounding boxes come within r,
    and the number of particle pairs within r.
    """
    t_n = pa.shape[1]
    na = pa.shape[2]
    nb = pb.shape[2]
    p_n = ia.shape[0]
    box_a = _boxes(pa)
    box_b = _boxes(pb)
    log_m_b = np.empty((p_n, nb), pb.dtype)
    grad_b = np.zeros_like(pb)
    log_m_a = np.zeros((p_n, na), pa.dtype)
    grad_a = np.zeros_like(pa)
    lp = np.empty((na, nb), np.float64)  # log psi summed over the active time steps
    sc = np.empty((t_n, na, nb), np.float64)  # alpha beta (d/r)^beta / d^2 within r, 0 beyond
    ks = np.empty(t_n, np.int64)
    col = np.empty(na, np.float64)
    row = np.empty(nb, np.float64)
    inv_r2 = 1.0 / r2
    half_beta = 0.5 * beta
    slabs = 0
    near = 0
    for q in range(p_n):
        a = ia[q]
        b = ib[q]
        n_act = 0
        for k in range(t_n):
            gx = max(box_b[b, k, 0] - box_a[a, k, 2], box_a[a, k, 0] - box_b[b, k, 2], 0.0)
            gy = max(box_b[b, k, 1] - box_a[a, k, 3], box_a[a, k, 1] - box_b[b, k, 3], 0.0)
            if gx * gx + gy * gy < r2:
                ks[n_act] = k
                n_act += 1
        slabs += n_act
        if n_act == 0:  # no pair can come within r: psi = 1, the messages are constants
            v = _lse(c_ab[q])
            for i in range(nb):
                log_m_b[q, i] = v
            if want_a:
                v = _lse(c_ba[q])
                for j in range(na):
                    log_m_a[q, j] = v
            continue
        lp[:, :] = 0.0
        for kk in range(n_act):
            k = ks[kk]
            al = alpha[k]
            for j in range(na):
                xa = pa[a, k, j, 0]
                ya = pa[a, k, j, 1]
                for i in range(nb):
                    dx = xa - pb[b, k, i, 0]
                    dy = ya - pb[b, k, i, 1]
                    d2 = dx * dx + dy * dy
                    if d2 < r2:
                        d2 = max(d2, 1e-12 * r2)
                        pw = (d2 * inv_r2) ** half_beta  # (d/r)^beta
                        lp[j, i] += al * (pw - 1.0)
                        sc[kk, j, i] = al * beta * pw / d2
                        near += 1
                    else:
                        sc[kk, j, i] = 0.0
        # a -> b: log m(x_b^i) = logsumexp_j (c_ab^j + lp_ji); gradient = -sum_j softmax_j sc (p_a^j - p_b^i)
        for i in range(nb):
            m = -np.inf
            for j in range(na):
                z = c_ab[q, j] + lp[j, i]
                col[j] = z
                m = max(m, z)
            s = 0.0
            for j in range(na):
                e = math.exp(col[j] - m)
                col[j] = e
                s += e
            log_m_b[q, i] = m + math.log(s)
            inv = 1.0 / s
            for kk in range(n_act):
                k = ks[kk]
                xb = pb[b, k, i, 0]
                yb = pb[b, k, i, 1]
                gx = 0.0
                gy = 0.0
                for j in range(na):
                    f = col[j] * sc[kk, j, i]
                    gx += f * (pa[a, k, j, 0] - xb)
                    gy += f * (pa[a, k, j, 1] - yb)
                grad_b[b, k, i, 0] -= gx * inv
                grad_b[b, k, i, 1] -= gy * inv
        if not want_a:
            continue
        # b -> a, from the same log psi
        for j in range(na):
            m = -np.inf
            for i in range(nb):
                z = c_ba[q, i] + lp[j, i]
                row[i] = z
                m = max(m, z)
            s = 0.0
            for i in range(nb):
                e = math.exp(row[i] - m)
                row[i] = e
                s += e
            log_m_a[q, j] = m + math.log(s)
            inv = 1.0 / s
            for kk in range(n_act):
                k = ks[kk]
                xa = pa[a, k, j, 0]
                ya = pa[a, k, j, 1]
                gx = 0.0
                gy = 0.0
                for i in range(nb):
                    f = row[i] * sc[kk, j, i]
                    gx += f * (xa - pb[b, k, i, 0])
                    gy += f * (ya - pb[b, k, i, 1])
                grad_a[a, k, j, 0] += gx * inv
                grad_a[a, k, j, 1] += gy * inv
    return log_m_b, grad_b, log_m_a, grad_a, slabs, near
