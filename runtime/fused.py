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

    Work beyond the distance test is proportional to the particle pairs within r: only their factor values, exps
    and gradient terms are computed (a list of them is kept); far pairs enter the messages through plain sums.
    """
    na = pa.shape[1]
    nb = pb.shape[1]
    t_n = pa.shape[2] - 1
    p_n = ia.shape[0]
    box_a = _boxes(pa)
    box_b = _boxes(pb)
    log_m_b = np.empty((p_n, nb), pb.dtype)
    grad_b = np.zeros((pb.shape[0], nb, t_n, 2), pb.dtype)
    log_m_a = np.zeros((p_n, na), pa.dtype)
    grad_a = np.zeros((pa.shape[0] if want_a else 0, na, t_n, 2), pa.dtype)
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
    return log_m_b, grad_b, log_m_a, grad_a, slabs, near


@njit(**_OPTS)
def rbf_from_gram(gram, x, score, h_fixed):
    """The RBF kernel of each particle set from its Gram matrix, and the two factors of the Stein direction.

    gram `(B, N, N)` = x x^T, x and score `(B, N, D)`; `h_fixed <= 0` selects the median heuristic
    h = median(d^2) / log N (as `runtime.kernels.median_bandwidth`, floor 1e-6). Returns K `(B, N, N)`,
    Y = score - 2/h x `(B, N, D)` and c = 2/h sum_j K_ij `(B, N)`, so that the direction is (K Y + c x) / N.
    """
    b_n, n_n, d_n = x.shape
    kmat = np.empty_like(gram)
    y = np.empty_like(x)
    c = np.empty((b_n, n_n), x.dtype)
    flat = np.empty(n_n * n_n, x.dtype)  # in the input dtype: exp runs in single precision for float32
    neg_inv_h = np.empty(1, x.dtype)
    log_n = math.log(max(n_n, 2))
    for b in range(b_n):
        for i in range(n_n):
            for j in range(n_n):
                flat[i * n_n + j] = max(gram[b, i, i] + gram[b, j, j] - 2.0 * gram[b, i, j], 0.0)
        if h_fixed > 0:
            h = h_fixed
        else:
            h = max(np.partition(flat, (n_n * n_n) // 2)[(n_n * n_n) // 2] / log_n, 1e-6)
        inv_h = 1.0 / h
        neg_inv_h[0] = -inv_h
        nih = neg_inv_h[0]
        for i in range(n_n):
            s = 0.0
            for j in range(n_n):
                e = math.exp(flat[i * n_n + j] * nih)
                kmat[b, i, j] = e
                s += e
            c[b, i] = 2.0 * inv_h * s
            for d in range(d_n):
                y[b, i, d] = score[b, i, d] - 2.0 * inv_h * x[b, i, d]
    return kmat, y, c


@njit(**_OPTS)
def stein_adam(ky, c, x, m, v, step, lr, beta1, beta2, eps):
    """Finish the Stein direction, gamma = (K Y + c x) / N, and take one Adam ascent step along it.

    ky, x, m, v `(B, N, D)`, c `(B, N)`; `step` is the Adam step count after this step (>= 1). Returns the new
    x, m and v (fresh arrays: the caller's state is not modified).
    """
    b_n, n_n, d_n = x.shape
    x_new = np.empty_like(x)
    m_new = np.empty_like(m)
    v_new = np.empty_like(v)
    c1 = 1.0 - beta1**step
    c2 = 1.0 - beta2**step
    inv_n = 1.0 / n_n
    for b in range(b_n):
        for i in range(n_n):
            ci = c[b, i]
            for d in range(d_n):
                g = (ky[b, i, d] + ci * x[b, i, d]) * inv_n
                mi = beta1 * m[b, i, d] + (1.0 - beta1) * g
                vi = beta2 * v[b, i, d] + (1.0 - beta2) * g * g
                m_new[b, i, d] = mi
                v_new[b, i, d] = vi
                x_new[b, i, d] = x[b, i, d] + (lr / c1) * mi / (math.sqrt(vi / c2) + eps)
    return x_new, m_new, v_new
