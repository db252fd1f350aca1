"""Dynamics, costs and SVBP-MPC of the planning core (runtime/dynamics.py, costs.py, mpc.py)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from runtime.costs import CostWeights, Obstacles, collision_messages, schedule, unary_value_and_grad
from runtime.errors import GraphError
from runtime.mpc import SVBPMPC, Adam, MPCConfig, NeighbourData, Planner, StallWatch
from runtime.reference import (
    DoubleIntegrator,
    SingleIntegrator,
    collision_log_psi,
    make_dynamics,
    signed_distance,
    unary_cost,
)
from runtime.reference import coefficients as reference_coefficients

F64 = torch.float64  # the torch reference forms
NF64 = np.float64  # the planner (numpy state) and the problem's constants
T = torch.from_numpy  # a planner array as a tensor, to compare with the torch references


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def test_double_integrator_matches_closed_form():
    """Constant acceleration from (p0, v0): p(t) = p0 + v0 t + a t^2 / 2, v(t) = v0 + a t, in both views."""
    dyn = DoubleIntegrator(0.1)
    x0 = torch.tensor([1.0, -2.0, 0.5, 0.25], dtype=F64)
    a = torch.tensor([0.3, -1.2], dtype=F64)
    u = a.expand(20, 2)
    states = dyn.rollout(x0, u)  # T+1 4
    t = 0.1 * torch.arange(21, dtype=F64)[:, None]
    torch.testing.assert_close(states[:, :2], x0[:2] + x0[2:] * t + 0.5 * a * t**2)
    torch.testing.assert_close(states[:, 2:], x0[2:] + a * t)
    m = dyn.maps(20, F64)
    flat = u.reshape(-1)
    torch.testing.assert_close((x0 @ m.p0 + flat @ m.pu).view(21, 2), states[:, :2])
    torch.testing.assert_close((x0 @ m.v0 + flat @ m.vu).view(20, 2), states[1:, 2:])
    torch.testing.assert_close(dyn.step(x0, a), states[1])


def test_single_integrator_matches_closed_form():
    """Velocity control: p_k = p0 + dt sum_{j<k} u_j, and the linear map agrees with the rollout."""
    dyn = SingleIntegrator(0.25)
    x0 = torch.tensor([0.5, 1.0], dtype=F64)
    u = torch.randn(10, 2, dtype=F64, generator=torch.Generator().manual_seed(0))
    p = dyn.rollout(x0, u)
    torch.testing.assert_close(p[-1], x0 + 0.25 * u.sum(0))
    m = dyn.maps(10, F64)
    torch.testing.assert_close((x0 @ m.p0 + u.reshape(-1) @ m.pu).view(11, 2), p)
    torch.testing.assert_close(u.reshape(-1) @ m.vu, u.reshape(-1))


def test_signed_distance_known_points():
    """Rectangle centre (5,5) size (1,2) and circle centre (0,0) radius 1: known distances, negative inside."""
    obs = Obstacles.make([((5.0, 5.0), (1.0, 2.0))], [((0.0, 0.0), 1.0)], dtype=NF64)
    pts = torch.tensor([[5.0, 5.0], [7.0, 5.0], [6.5, 7.0], [5.0, 6.5], [5.2, 5.0], [3.0, 4.0], [0.0, 0.5]], dtype=F64)
    sd = signed_distance(pts, obs)
    expected_rect = torch.tensor([-0.5, 1.5, math.hypot(1.0, 1.0), 0.5, -0.3, math.hypot(1.5, 0.0)], dtype=F64)
    torch.testing.assert_close(sd[:6, 0], expected_rect)
    torch.testing.assert_close(sd[:, 1], pts.norm(dim=1) - 1.0)
    np.testing.assert_allclose(obs.signed_distance(pts.numpy()), sd.numpy(), atol=1e-12)  # the numpy form agrees


def _random_problem(seed: int, b: int = 2, n: int = 6, t: int = 8):
    g = torch.Generator().manual_seed(seed)
    dyn = DoubleIntegrator(0.1)
    x0 = torch.cat([torch.rand(b, 2, generator=g, dtype=F64) * 2 + 4, torch.randn(b, 2, generator=g, dtype=F64)], 1)
    u = torch.randn(b, n, t, 2, generator=g, dtype=F64) * 3.0  # large enough to hit the soft bounds
    goal = torch.rand(b, 2, generator=g, dtype=F64) * 10
    return dyn, x0, u, goal


@pytest.mark.parametrize("control_rate", [0.0, 2.5])
def test_unary_analytic_gradient_matches_autograd(control_rate):
    """The fast unary cost equals the readable one, and its analytic gradient equals autograd's (obstacles hit,
    with and without the control-rate term)."""
    w = CostWeights(control_rate=control_rate)
    obs = Obstacles.make([((5.0, 5.0), (1.0, 2.0))], [((4.0, 4.5), 0.6)], dtype=NF64)
    dyn, x0, u, goal = _random_problem(1)
    b, n, t, _ = u.shape
    m = dyn.maps(t, F64)
    sch = schedule(w, t, t, NF64)
    uf = u.reshape(b, n, -1).requires_grad_(True)
    pos = x0[:, None, :] @ m.p0 + uf @ m.pu  # B N 2(T+1)
    vel = x0[:, None, :] @ m.v0 + uf @ m.vu
    ref = unary_cost(pos.view(b, n, t + 1, 2), vel.view(b, n, t, 2), uf.view(b, n, t, 2), goal[:, None, :], obs, w)
    (g_ref,) = torch.autograd.grad(ref.sum(), uf)
    cost, g_pos, g_vel, g_u = unary_value_and_grad(pos.detach(), vel.detach(), uf.detach(), goal, obs, w, sch)
    torch.testing.assert_close(cost, ref.detach())
    g = g_pos @ m.pu.T + g_vel @ m.vu.T + g_u
    torch.testing.assert_close(g, g_ref, rtol=1e-9, atol=1e-6)
    pen = (w.obstacle_margin - signed_distance(pos.detach().view(b, n, t + 1, 2), obs)).clamp_min(0)
    assert bool((pen > 0).any()), "the test must exercise the obstacle cost"


def test_obstacle_swirl_turns_only_the_obstacle_gradient():
    """Known answer: with `obstacle_swirl` = a the cost is unchanged and d cost/d pos is the plain one with its
    obstacle part (autograd of `obstacle_cost`) turned counter-clockwise by a; the other terms are untouched."""
    from runtime.costs import obstacle_cost, turn

    a = 0.5
    obs = Obstacles.make([((5.0, 5.0), (1.0, 2.0))], [((4.0, 4.5), 0.6)], dtype=NF64)
    dyn, x0, u, goal = _random_problem(1)
    b, n, t, _ = u.shape
    m = dyn.maps(t, F64)
    uf = u.reshape(b, n, -1)
    pos = (x0[:, None, :] @ m.p0 + uf @ m.pu).requires_grad_(True)
    vel = x0[:, None, :] @ m.v0 + uf @ m.vu
    plain = unary_value_and_grad(pos.detach(), vel, uf, goal, obs, CostWeights(), schedule(CostWeights(), t, t, NF64))
    w = CostWeights(obstacle_swirl=a)
    turned = unary_value_and_grad(pos.detach(), vel, uf, goal, obs, w, schedule(w, t, t, NF64))
    (g_obs,) = torch.autograd.grad(obstacle_cost(pos.view(b, n, t + 1, 2), obs, w).sum(), pos)
    assert g_obs.abs().max() > 1.0, "the test must exercise the obstacle cost"
    g_obs = g_obs.view(b, n, t + 1, 2)
    want = plain[1] + (turn(g_obs, a) - g_obs).reshape(b, n, -1)
    torch.testing.assert_close(turned[0], plain[0])
    torch.testing.assert_close(turned[1], want, rtol=1e-9, atol=1e-6)
    for i in (2, 3):
        torch.testing.assert_close(turned[i], plain[i])
    with pytest.raises(GraphError, match=r"obstacle_swirl must be in \(-pi/2, pi/2\)"):
        CostWeights(obstacle_swirl=-1.6)


def test_unary_gradient_matches_finite_differences():
    """Central finite differences of the unary cost agree with the analytic gradient (control-rate term on)."""
    w = CostWeights(control_rate=1.5)
    obs = Obstacles.make([((5.0, 5.0), (1.0, 2.0))], [((4.0, 4.5), 0.6)], dtype=NF64)
    dyn, x0, u, goal = _random_problem(2, b=1, n=1)
    t = u.shape[2]
    m = dyn.maps(t, F64)
    sch = schedule(w, t, t, NF64)

    def f(uf):
        pos = x0[:, None, :] @ m.p0 + uf @ m.pu
        vel = x0[:, None, :] @ m.v0 + uf @ m.vu
        return unary_value_and_grad(pos, vel, uf, goal, obs, w, sch)

    uf = u.reshape(1, 1, -1)
    _, gp, gv, gu = f(uf)
    g = (gp @ m.pu.T + gv @ m.vu.T + gu).reshape(-1)
    eps = 1e-6
    for i in range(0, 2 * t, 3):
        e = torch.zeros_like(uf).view(-1)
        e[i] = eps
        fd = (f(uf + e.view_as(uf))[0] - f(uf - e.view_as(uf))[0]).item() / (2 * eps)
        assert fd == pytest.approx(g[i].item(), rel=1e-5, abs=1e-4)


def test_collision_factor_zero_beyond_radius_and_known_value():
    """log psi is exactly 0 when every step is farther than r, and -alpha (1 - (d/r)^beta) at one near step."""
    w = CostWeights(collision_radius=0.5)
    pa = torch.zeros(4, 2, dtype=F64)
    pb = torch.tensor([[0.51, 0.0], [1.0, 0.0], [0.0, 3.0], [0.5000001, 0.0]], dtype=F64)
    assert collision_log_psi(pa, pb, w).item() == 0.0
    pb[1] = torch.tensor([0.2, 0.0])
    alpha = torch.linspace(500.0, 50.0, 4, dtype=F64)[1].item()
    assert collision_log_psi(pa, pb, w).item() == pytest.approx(-alpha * (1 - (0.2 / 0.5) ** 0.3))


def test_collision_messages_match_dense_autograd():
    """Culled messages and their analytic gradients equal logsumexp over the dense reference factor (both ways)."""
    w = CostWeights()
    g = torch.Generator().manual_seed(3)
    r, n, t = 3, 7, 6
    pos = torch.randn(r, n, t, 2, generator=g, dtype=F64) * 0.4
    pos[2] += 5.0  # robot 2 is far: its pairs are culled and its messages are constants
    ia, ib = torch.tensor([0, 0, 1]), torch.tensor([1, 2, 2])
    c_ab = torch.log_softmax(torch.randn(3, n, generator=g, dtype=F64), -1)
    c_ba = torch.log_softmax(torch.randn(3, n, generator=g, dtype=F64), -1)
    alpha = torch.linspace(*w.collision_alpha, t, dtype=F64)
    full = torch.cat([torch.zeros(r, n, 1, 2, dtype=F64), pos], 2)  # R N T+1 2: k = 0 is not evaluated
    res = collision_messages(full, full, ia, ib, c_ab, c_ba, w, alpha)
    x = pos.clone().requires_grad_(True)
    # messages get gradients at the receiver only: detach the sender's particles
    lp_b = collision_log_psi(x[ia].detach()[:, :, None], x[ib][:, None, :], w)  # P Na Nb
    lp_a = collision_log_psi(x[ia][:, :, None], x[ib].detach()[:, None, :], w)
    m_b = torch.logsumexp(c_ab[:, :, None] + lp_b, 1)
    m_a = torch.logsumexp(c_ba[:, None, :] + lp_a, 2)
    torch.testing.assert_close(res.log_m_b, m_b.detach())
    torch.testing.assert_close(res.log_m_a, m_a.detach())
    (expect,) = torch.autograd.grad(m_b.sum() + m_a.sum(), x)
    got = res.grad_b + res.grad_a
    torch.testing.assert_close(got, expect, rtol=1e-9, atol=1e-9)
    assert res.slabs > 0 and float(res.log_m_b[1:].abs().max()) < 1e-12  # normalized c: log m = 0


@pytest.mark.parametrize("weighting", ["uniform", "belief"])
def test_robot_step_agrees_with_swarm_step(weighting):
    """The per-robot (decentralized) update from neighbour summaries equals the centralized batched update."""
    cfg = MPCConfig(particles=12, horizon=8, weighting=weighting)
    obs = Obstacles.make([((2.0, 1.0), (0.6, 0.6))])
    planner = Planner(cfg, obs, dtype=NF64)
    starts = np.array([[0.0, 0.0, 0, 0], [1.2, 0.3, 0, 0], [0.6, 1.0, 0, 0]])
    goals = np.array([[2.0, 2.0], [0.0, 0.0], [0.5, -1.0]])
    state = planner.init(starts, goals, rng(0))
    for _ in range(4):  # a few iterations so messages and Adam moments are non-trivial
        state, _ = planner.swarm_step(state)
    new, info = planner.swarm_step(state)
    assert info["slabs"] > 0
    for s in range(3):
        senders = [t for t in range(3) if t != s]
        mine = PlanStateSlice(state, s)
        nb = planner.neighbour_data(state, s, senders)
        out, _ = planner.robot_step(mine, nb)
        torch.testing.assert_close(out.controls[0], new.controls[s], rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(out.log_in[0], new.log_in[s, senders], rtol=1e-10, atol=1e-10)
        summary = planner.summary(out)
        torch.testing.assert_close(summary.log_total, planner.log_weights(new)[s])


def PlanStateSlice(state, s):
    """Robot s's part of a swarm state as a B = 1 state (its neighbour slots are not used by robot_step)."""
    pick = lambda x: x[s : s + 1]  # noqa: E731
    opt = None if state.opt is None else Adam(pick(state.opt.m), pick(state.opt.v), state.opt.t)
    return state._replace(
        controls=pick(state.controls),
        start=pick(state.start),
        goal=pick(state.goal),
        pos=pick(state.pos),
        vel=pick(state.vel),
        log_phi=pick(state.log_phi),
        score_phi=pick(state.score_phi),
        log_in=pick(state.log_in),
        opt=opt,
    )


def test_kernel_repulsion_reaches_the_controls():
    """With a zero score, one Stein step spreads near-coinciding control particles apart (kernel on the controls)."""
    cfg = MPCConfig(particles=8, horizon=5, costs=CostWeights(goal_running=0, goal_terminal=0, velocity=0, control=0))
    planner = Planner(cfg, None, dtype=NF64)
    start = np.zeros((1, 4))
    state = planner.init(start, np.zeros((1, 2)), rng(0))
    state = state._replace(controls=state.controls * 1e-2)
    state = planner.shift(state, start, steps=0)
    before = torch.pdist(T(state.controls[0])).min()
    new, _ = planner.swarm_step(state)
    assert torch.pdist(T(new.controls[0])).min() > before


def test_head_on_swap_without_collision():
    """Two robots swapping places head-on both reach their goals and never come within 0.4 m."""
    from experiments.planning.sim import step_double_integrator

    cfg = MPCConfig(particles=24, iterations=15)
    mpc = SVBPMPC(cfg, None, seed=0)
    starts = np.array([[0.0, 0.0, 0, 0], [4.0, 0.0, 0, 0]])
    goals = np.array([[4.0, 0.0], [0.0, 0.0]])
    mpc.reset(starts, goals)
    x = starts.copy()
    dmin = float("inf")
    for _ in range(100):  # 10 s: both settle within 0.15 m by then (0.3 m is the reach threshold)
        x = step_double_integrator(x, mpc(x).astype(np.float64), 0.1)
        dmin = min(dmin, float(((x[0, :2] - x[1, :2]) ** 2).sum() ** 0.5))
    final = ((x[:, :2] - goals) ** 2).sum(1) ** 0.5
    assert dmin > 0.4
    assert (final < 0.3).all()


def test_bad_inputs_raise_clear_errors():
    """Wrong shapes, bad options and malformed neighbour data raise GraphError naming what was expected."""
    with pytest.raises(GraphError, match="particles"):
        MPCConfig(particles=1)
    with pytest.raises(GraphError, match="weighting"):
        MPCConfig(weighting="equal")
    planner = Planner(MPCConfig(particles=4, horizon=5))
    with pytest.raises(GraphError, match=r"shape \(B, 4\)"):
        planner.init(np.zeros((2, 3)), np.zeros((2, 2)), rng())
    state = planner.init(np.zeros((1, 4)), np.ones((1, 2)), rng())
    bad = NeighbourData(np.zeros((1, 4, 5, 2)), np.zeros((1, 4)), np.zeros((1, 4)))
    with pytest.raises(GraphError, match=r"\(K, M, 6, 2\)"):
        planner.robot_step(state, bad)
    with pytest.raises(GraphError, match="finite"):
        planner.shift(state, np.full((1, 4), np.nan))


@pytest.mark.parametrize("dynamics", ["double", "single"])
def test_fused_rollout_and_score_match_maps_and_autograd(dynamics):
    """The fused rollout (step recurrence) gives the linear maps' positions and velocities, the readable unary
    cost, and its gradient in the controls equal to autograd's (obstacles and speed bounds active)."""
    cfg = MPCConfig(particles=6, horizon=7, dynamics=dynamics, dt=0.3)
    obs = Obstacles.make([((1.0, 0.5), (0.8, 0.6))], [((0.2, 1.1), 0.5)], dtype=NF64)
    planner = Planner(cfg, obs, dtype=NF64)
    g = torch.Generator().manual_seed(4)
    s = planner.state_dim
    start = torch.rand(2, s, generator=g, dtype=F64)
    goal = torch.rand(2, 2, generator=g, dtype=F64) * 2
    u = (torch.randn(2, 6, 14, generator=g, dtype=F64) * 3).requires_grad_(True)  # large: bounds are active
    pos, vel, log_phi, score = (T(x) for x in planner.evaluate(u.detach().numpy(), start.numpy(), goal.numpy()))
    m = make_dynamics(dynamics, 0.3).maps(7, F64)
    pos_ref = start[:, None, :] @ m.p0 + u @ m.pu  # B N 2(T+1)
    vel_ref = start[:, None, :] @ m.v0 + u @ m.vu
    torch.testing.assert_close(pos, pos_ref.detach())
    torch.testing.assert_close(vel, vel_ref.detach())
    cost = unary_cost(
        pos_ref.view(2, 6, 8, 2), vel_ref.view(2, 6, 7, 2), u.view(2, 6, 7, 2), goal[:, None], obs, cfg.costs
    )
    (grad,) = torch.autograd.grad(cost.sum(), u)
    torch.testing.assert_close(log_phi, -cost.detach())
    torch.testing.assert_close(score, -grad, rtol=1e-9, atol=1e-7)


@pytest.mark.parametrize("bandwidth", ["median", 0.7])
def test_fused_stein_move_matches_reference_svgd_and_adam(bandwidth):
    """One fused move equals the readable path: score through the transposed dynamics map, the Stein direction
    of runtime.kernels and the Adam step of runtime.optim."""
    from runtime.reference import ascent_step, svgd_direction

    cfg = MPCConfig(particles=9, horizon=5, bandwidth=bandwidth, step_size=0.05)
    planner = Planner(cfg, dtype=NF64)
    g = torch.Generator().manual_seed(5)
    state = planner.init(np.zeros((2, 4)), np.ones((2, 2)), rng(5))
    state, _ = planner.swarm_step(state)  # Adam moments are non-zero from here
    pos_grad = torch.randn(2, 9, 5, 2, generator=g, dtype=F64)
    new = planner._move(state, pos_grad.numpy(), state.log_in)
    m = make_dynamics(cfg.dynamics, cfg.dt).maps(5, F64)
    score = T(state.score_phi) + pos_grad.reshape(2, 9, 10) @ m.pu[:, 2:].T
    direction, _ = svgd_direction(
        T(state.controls), score, None if bandwidth == "median" else bandwidth, cfg.bandwidth_scale
    )
    (u,), opt = ascent_step([T(state.controls)], [direction], _adam(state.opt), "adam", cfg.step_size)
    torch.testing.assert_close(T(new.controls), u, rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(T(new.opt.v), opt.v[0], rtol=1e-9, atol=1e-12)
    assert new.opt.t == opt.t == 2


@pytest.mark.parametrize("weighting", ["uniform", "belief"])
def test_swarm_step_messages_match_reference_coefficients(weighting):
    """The fused centralized messages equal collision_messages with the reference coefficients
    (Planner.coefficients)."""
    cfg = MPCConfig(particles=10, horizon=6, weighting=weighting)
    planner = Planner(cfg, dtype=NF64)
    starts = np.array([[0.0, 0.0, 0, 0], [0.8, 0.2, 0, 0], [0.3, 0.9, 0, 0]])
    state = planner.init(starts, np.array([[1.0, 1.0], [0.0, 0.0], [0.5, -1.0]]), rng())
    for _ in range(3):
        state, _ = planner.swarm_step(state)
    new, info = planner.swarm_step(state)
    ia, ib = np.array([0, 0, 1]), np.array([1, 2, 2])
    total = planner.log_weights(state)
    c_ab = planner.coefficients(total[ia], state.log_in[ia, ib])
    c_ba = planner.coefficients(total[ib], state.log_in[ib, ia])
    for c, snd, rcv in ((c_ab, ia, ib), (c_ba, ib, ia)):  # the numpy coefficients are the reference's
        ref = reference_coefficients(T(total[snd]), T(state.log_in[snd, rcv]), weighting)
        torch.testing.assert_close(T(c), ref, rtol=1e-12, atol=1e-12)
    pt = planner.trajectories(state.pos)
    res = collision_messages(pt, pt, ia, ib, c_ab, c_ba, cfg.costs, planner.sch.alpha)
    assert info["near"] > 0 and info["near"] == res.near
    torch.testing.assert_close(T(new.log_in[ib, ia]), res.log_m_b)
    torch.testing.assert_close(T(new.log_in[ia, ib]), res.log_m_a)


def _adam(opt: Adam | None):
    """The planner's Adam moments as the reference optimizer's state."""
    from runtime.optim import AdamState

    return None if opt is None else AdamState([T(opt.m)], [T(opt.v)], opt.t)


def test_fused_select_is_numpy_partition():
    """The kernel's quickselect (median heuristic) returns np.partition's k-th value, with ties, sorted input and
    constant input (where a naive partition goes quadratic)."""
    from runtime.fused import _select

    rng = np.random.default_rng(0)
    for n in (1, 2, 17, 40, 1225):
        for k in sorted({0, n // 3, n // 2, n - 1}):
            for a in (rng.integers(0, 3, n), rng.random(n), np.zeros(n), np.sort(rng.random(n)), np.arange(n)[::-1]):
                a = a.astype(np.float32)
                assert _select(a.copy(), k) == np.partition(a, k)[k]
    assert np.isnan(_select(np.full(40, np.nan, np.float32), 20))  # terminates (a NaN pivot shrinks nothing)


def test_swarm_steps_equals_repeated_swarm_step():
    """Several iterations in one fused call give the same state as that many single iterations."""
    planner = Planner(MPCConfig(particles=8, horizon=6), dtype=NF64)
    starts = np.array([[0.0, 0.0, 0, 0], [0.7, 0.1, 0, 0], [0.2, 0.8, 0, 0]])
    state = planner.init(starts, np.array([[1.0, 1.0], [0.0, 0.0], [0.5, -1.0]]), rng())
    one = state
    for _ in range(4):
        one, _ = planner.swarm_step(one)
    many, info = planner.swarm_steps(state, 4)
    assert info["slabs"] > 0 and many.opt.t == one.opt.t == 4
    for a, b in zip(many[:8], one[:8], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("bandwidth", [0, 0.0, -1.0, float("nan"), float("inf"), True, "mean"])
def test_bad_bandwidth_is_refused_not_median(bandwidth):
    """A numeric bandwidth <= 0 (or not finite, or not a number) is a clear error, not a silent median heuristic."""
    with pytest.raises(GraphError, match=r"bandwidth must be 'median' or a number > 0 \(finite\)"):
        MPCConfig(bandwidth=bandwidth)
    assert MPCConfig(bandwidth=0.5).bandwidth == 0.5


def test_robot_step_without_neighbours_reports_near():
    """robot_step with no neighbours returns the same info keys as with neighbours (slabs and near, both 0)."""
    planner = Planner(MPCConfig(particles=4, horizon=5), dtype=NF64)
    state = planner.init(np.zeros((1, 4)), np.ones((1, 2)), rng(0))
    empty = NeighbourData(np.zeros((0, 4, 6, 2)), np.zeros((0, 4)), np.zeros((0, 4)))
    new, info = planner.robot_step(state, empty)
    assert info == {"slabs": 0, "near": 0}
    assert new.log_in.shape == (1, 0, 4) and not np.array_equal(new.controls, state.controls)


@pytest.mark.parametrize("dynamics", ["double", "single"])
def test_velocity_schedule_has_the_maps_velocity_count(dynamics):
    """The planner's velocity cost schedule has one weight pair per velocity of the dynamics maps (T of them)."""
    cfg = MPCConfig(particles=4, horizon=7, dynamics=dynamics)
    planner = Planner(cfg, dtype=NF64)
    assert planner.sch.vel.shape == (make_dynamics(dynamics, cfg.dt).maps(7, F64).vu.shape[1],)


def test_pairs_cache_hits_for_an_equal_mask():
    """The robot pairs are reused when a new mask tensor equals the last one (SVBPMPC builds one per step)."""
    mpc = SVBPMPC(MPCConfig(particles=4, iterations=1, horizon=5), None, seed=0)
    mpc.reset(np.array([[0.0, 0, 0, 0], [1.0, 0, 0, 0], [0.0, 1, 0, 0]]), np.ones((3, 2)))
    p = mpc.planner
    first = p._pairs(p.neighbour_mask(mpc.state))
    mpc(np.array([[0.0, 0, 0, 0], [1.0, 0, 0, 0], [0.0, 1, 0, 0]]))
    again = p._pairs(p.neighbour_mask(mpc.state))
    assert again[0] is first[0] and again[1] is first[1]
    assert list(first[0]) == [0, 0, 1] and list(first[1]) == [1, 2, 2]
    mask = np.zeros((3, 3), dtype=bool)
    mask[0, 2] = mask[2, 0] = True
    other = p._pairs(mask)
    assert list(other[0]) == [0] and list(other[1]) == [2]


def test_obstacles_from_specs_is_make_of_rectangles_then_circles():
    """Obstacles.from_specs reads any rectangle/circle specs (config or scene) like Obstacles.make; bad shapes fail."""
    from agent.config import ObstacleSpec
    from sim_hw.scene import Obstacle

    specs = [
        ObstacleSpec("circle", (1.0, 2.0), radius=0.5),
        Obstacle("rectangle", (0.0, 0.0), size=(2.0, 1.0)),
        ObstacleSpec("rectangle", (3.0, 0.0), size=(0.4, 0.4)),
    ]
    got = Obstacles.from_specs(specs, NF64)
    want = Obstacles.make([((0.0, 0.0), (2.0, 1.0)), ((3.0, 0.0), (0.4, 0.4))], [((1.0, 2.0), 0.5)], NF64)
    for a, b in zip(got, want, strict=True):
        np.testing.assert_array_equal(a, b)
    assert got.half[0].tolist() == [1.0, 0.5] and got.radius.tolist() == [0.0, 0.0, 0.5]
    with pytest.raises(GraphError, match="obstacle shape must be 'rectangle' or 'circle', got 'box'"):
        Obstacles.from_specs([Obstacle("box", (0.0, 0.0))])
    assert len(Obstacles.from_specs([])) == 0


def test_shared_stein_options_checked_once_and_used_by_the_kernels():
    """SVBP and the planner share SteinOptions (one check of weighting, optimizer, step size, Adam constants,
    bandwidth); the planner's fused Adam uses the configured betas and eps, matching the reference step."""
    from runtime.options import SteinOptions
    from runtime.reference import ascent_step, svgd_direction
    from runtime.svbp import SVBPOptions

    for cls in (SVBPOptions, MPCConfig):
        assert issubclass(cls, SteinOptions)
        with pytest.raises(GraphError, match=r"betas must be two numbers in \[0, 1\), got \(0.9, 1.0\)"):
            cls(betas=(0.9, 1.0))
        with pytest.raises(GraphError, match="eps must be a finite number > 0"):
            cls(eps=0.0)
    with pytest.raises(GraphError, match=r"optimizer must be one of \('adam',\), got 'sgd'"):
        MPCConfig(optimizer="sgd")
    assert SVBPOptions(optimizer="sgd").optimizer == "sgd"
    with pytest.raises(GraphError, match="weighting must be one of"):
        MPCConfig(weighting="density")  # the planner implements uniform and belief only

    cfg = MPCConfig(particles=7, horizon=4, step_size=0.03, betas=(0.5, 0.9), eps=1e-3)
    planner = Planner(cfg, dtype=NF64)
    g = torch.Generator().manual_seed(2)
    state = planner.init(np.zeros((1, 4)), np.ones((1, 2)), rng(2))
    state, _ = planner.swarm_step(state)
    pos_grad = torch.randn(1, 7, 4, 2, generator=g, dtype=F64)
    new = planner._move(state, pos_grad.numpy(), state.log_in)
    score = (
        T(state.score_phi) + pos_grad.reshape(1, 7, 8) @ make_dynamics(cfg.dynamics, cfg.dt).maps(4, F64).pu[:, 2:].T
    )
    x = T(state.controls)
    direction, _ = svgd_direction(x, score, None, cfg.bandwidth_scale)
    (u,), opt = ascent_step([x], [direction], _adam(state.opt), "adam", 0.03, (0.5, 0.9), 1e-3)
    torch.testing.assert_close(T(new.controls), u, rtol=1e-9, atol=1e-10)
    torch.testing.assert_close(T(new.opt.v), opt.v[0], rtol=1e-9, atol=1e-12)
    (u_default,), _ = ascent_step([x], [direction], _adam(state.opt), "adam", 0.03)
    assert not torch.allclose(T(new.controls), u_default, rtol=1e-6, atol=1e-8)  # the constants took effect


def test_mode_mean_estimate_averages_the_best_mode_only():
    """`estimate="mode_mean"` executes the weighted mean of the particles near the best one: with two separated
    clusters of particles it stays inside the best one (no averaging across modes), with equal particles it is
    that particle, and "best" is the highest-weight particle; the control is the mean trajectory's first control."""
    cfg = MPCConfig(particles=8, horizon=4, dynamics="single", dt=0.25, estimate="mode_mean")
    planner = Planner(cfg, dtype=NF64)
    state = planner.init(np.zeros((1, 2)), np.array([[2.0, 0.0]]), rng(0))
    u = np.zeros((1, 8, 8))
    u[0, :4, 1::2] = 1.0 + 0.01 * np.arange(4)[:, None]  # mode A: up (y velocity ~1)
    u[0, 4:, 1::2] = -1.0  # mode B: down
    state = planner.shift(state._replace(controls=u), state.start, steps=0)
    log_w = np.zeros(8)
    log_w[1] = 1.0  # the best particle is in mode A
    state = state._replace(log_phi=log_w[None], log_in=np.zeros((1, 0, 8)))
    w = planner.estimate_weights(state)
    # modes splitting the particles evenly are the worst case of the median bandwidth: each far particle gets
    # exp(-1 / (2 * 0.5 / 2)) = exp(-4) of a near one's weight at the default bandwidth
    assert w.sum() == pytest.approx(1.0) and w[0, 4:].sum() < 0.05 and w[0, 1] == w[0].max()
    narrow = Planner(MPCConfig(particles=8, horizon=4, dynamics="single", dt=0.25, estimate="mode_mean",
                               estimate_bandwidth=0.2), dtype=NF64)  # fmt: skip
    assert narrow.estimate_weights(state)[0, 4:].sum() < 1e-3
    traj = planner.trajectory(state)[0]
    assert 0.24 < traj[1, 1] < 0.26  # the mean of mode A's first step (y = 0.25 * ~1.01), not ~0
    np.testing.assert_allclose(planner.control(state)[0], (w[0, :, None] * u[0, :, :2]).sum(0))
    np.testing.assert_allclose(traj, (w[0, :, None, None] * planner.trajectories(state.pos)[0]).sum(0))
    same = state._replace(controls=np.repeat(u[:, 1:2], 8, 1))
    same = planner.shift(same, state.start, steps=0)._replace(log_phi=log_w[None], log_in=np.zeros((1, 0, 8)))
    np.testing.assert_allclose(planner.trajectory(same), planner.best_trajectory(same))
    best = Planner(MPCConfig(particles=8, horizon=4, dynamics="single", dt=0.25), dtype=NF64)
    np.testing.assert_array_equal(best.trajectory(state), best.best_trajectory(state))
    np.testing.assert_array_equal(best.control(state), best.best_control(state))
    with pytest.raises(GraphError, match="estimate must be one of best, mode_mean"):
        MPCConfig(estimate="mean")
    with pytest.raises(GraphError, match="estimate_bandwidth must be a finite number > 0"):
        MPCConfig(estimate_bandwidth=0.0)


@pytest.mark.parametrize("dynamics", ["double", "single"])
def test_seed_controls_drive_at_a_heading_within_the_limits(dynamics):
    """Exploration seeds: single integrator, every control is the same velocity of speed 0.25..1 x max_speed;
    double integrator, the accelerations stay within max_control and the rolled-out velocity reaches one such
    velocity (from the start's own velocity) and then holds it."""
    cfg = MPCConfig(particles=8, horizon=20, dt=0.1, dynamics=dynamics)
    p = Planner(cfg, None, NF64)
    w = cfg.costs
    start = np.array([[0.0, 0.0, 1.5, -1.0], [1.0, 1.0, 0.0, 0.0]])[:, : p.state_dim]
    u = p.seed_controls(start, 7, rng(3)).reshape(2, 7, cfg.horizon, 2)
    if dynamics == "single":
        v = u
    else:
        assert (np.linalg.norm(u, axis=-1) <= w.max_control + 1e-9).all()
        v = start[:, None, None, 2:4] + np.cumsum(u, 2) * cfg.dt  # B n T 2
    final = v[:, :, -1]
    speed = np.linalg.norm(final, axis=-1)
    assert ((speed >= 0.25 * w.max_speed - 1e-9) & (speed <= w.max_speed + 1e-9)).all()
    np.testing.assert_allclose(v[:, :, -5:], np.broadcast_to(final[:, :, None], v[:, :, -5:].shape), atol=1e-9)
    headings = np.arctan2(final[..., 1], final[..., 0])
    assert np.ptp(headings) > 2.0  # spread round the circle, not one direction


def test_stall_watch_flags_robots_that_stay_put_far_from_their_goals():
    """`StallWatch` (radius 0.3 m, 1 s, 0.5 m from the goal), 0.1 s steps: a robot standing far from its goal is
    stalled from its 10th step on; one sliding sideways at 0.5 m/s (its goal distance unchanged) never is; one
    standing at its goal never is; a robot that stops after sliding is stalled 1 s later."""
    watch = StallWatch(radius=0.3, time=1.0, distance=0.5)
    goals = np.array([[3.0, 0.0], [3.0, 0.0], [0.2, 0.0]])
    flags = []
    for k in range(25):
        side = 0.05 * k if k < 15 else 0.7  # robot 1 slides, then stops at y = 0.7 (k >= 15)
        pos = np.array([[0.0, 0.0], [0.0, side], [0.0, 0.0]])
        flags.append(watch.update(pos, goals, 0.1 if k else 0.0))
    flags = np.array(flags)  # K B
    np.testing.assert_array_equal(flags[:, 0], np.arange(25) >= 10)
    assert not flags[:, 2].any()
    assert not flags[:15, 1].any() and flags[24, 1]  # stalled 1 s after it stopped


def test_stall_watch_remembers_a_stall_for_its_hold_time():
    """`StallWatch.recent` (hold 0.3 s), 0.1 s steps: a robot standing far from its goal is stalled at steps
    10-14; it drives off at step 15 and counts as recently stalled until 0.3 s later (steps 15-17), then not;
    one that never stalled never is. Before the first update the mask is empty."""
    watch = StallWatch(radius=0.3, time=1.0, distance=0.5, hold=0.3)
    assert watch.recent.shape == (0,)
    goals = np.array([[9.0, 0.0], [9.0, 0.0]])
    stalled, recent = [], []
    for k in range(22):
        x = 0.0 if k < 15 else 0.5 * (k - 14)  # robot 0 stands, then drives 0.5 m per step
        stalled.append(watch.update(np.array([[x, 0.0], [0.5 * k, 1.0]]), goals, 0.1 if k else 0.0))
        recent.append(watch.recent)
    stalled, recent = np.array(stalled), np.array(recent)  # K B
    np.testing.assert_array_equal(stalled[:, 0], (np.arange(22) >= 10) & (np.arange(22) < 15))
    np.testing.assert_array_equal(recent[:, 0], (np.arange(22) >= 10) & (np.arange(22) < 18))
    assert not recent[:, 1].any()
    assert StallWatch.of(MPCConfig(stall_hold=1.5)).hold == 1.5


def test_stall_watch_says_which_robots_have_not_stalled_for_a_while():
    """`StallWatch.quiet(0.5)`, 0.1 s steps: a robot stalled at steps 10-14 that drives off at step 15 is quiet
    again from step 20 on (more than 0.5 s after its last stall); one that never stalled always is, and before
    the first update the mask is empty."""
    watch = StallWatch(radius=0.3, time=1.0, distance=0.5)
    assert watch.quiet(0.5).shape == (0,)
    goals = np.array([[9.0, 0.0], [9.0, 0.0]])
    quiet = []
    for k in range(25):
        x = 0.0 if k < 15 else 0.5 * (k - 14)
        watch.update(np.array([[x, 0.0], [0.5 * k, 1.0]]), goals, 0.1 if k else 0.0)
        quiet.append(watch.quiet(0.5))
    quiet = np.array(quiet)
    np.testing.assert_array_equal(quiet[:, 0], (np.arange(25) < 10) | (np.arange(25) >= 20))
    assert quiet[:, 1].all()


def test_reseed_replaces_only_the_lowest_weight_particles_of_stalled_robots():
    cfg = MPCConfig(particles=10, horizon=6, reseed=3)
    p = Planner(cfg, None, NF64)
    start = np.zeros((3, 4))
    goal = np.array([[3.0, 0.0], [0.0, 3.0], [0.1, 0.0]])
    state = p.init(start, goal, rng(0))
    state, _ = p.swarm_step(state)  # Adam moments present
    worst = np.argsort(p.log_weights(state), -1)[:, :3]
    plain = p.shift(state, start, steps=1)
    new = p.shift(state, start, steps=1, rng=rng(1), reseed=np.array([True, True, False]))
    changed = (new.controls != plain.controls).any(-1)  # B N
    expect = np.zeros_like(changed)
    np.put_along_axis(expect, worst, True, -1)
    expect[2] = False
    np.testing.assert_array_equal(changed, expect)
    assert (new.opt.m[expect] == 0).all() and (new.opt.v[expect] == 0).all()
    np.testing.assert_array_equal(new.opt.m[~expect], plain.opt.m[~expect])
    # rolled out again at the new controls, and nothing re-seeded without a generator or on a re-roll
    np.testing.assert_allclose(new.pos, p.evaluate(new.controls, start, goal)[0])
    np.testing.assert_array_equal(p.shift(state, start, steps=0, rng=rng(1), reseed=None).controls, state.controls)
    np.testing.assert_array_equal(p.shift(state, start, steps=1).controls, plain.controls)
    with pytest.raises(GraphError, match="reseed must be an integer >= 0"):
        MPCConfig(reseed=-1)


def test_reseeding_leads_a_robot_out_from_behind_a_wall():
    """The local minimum of the planning scenes: a robot stopped in front of a wall face with its goal straight
    behind the wall (swap_rooms' upper wall, goal 4.3 m away through it). The plain warm-started particles stay
    in front of the wall; the default 3 re-seeded particles per step (once it stood for 1 s) find the gap and
    the robot arrives (within 15 s)."""
    from experiments.planning.scenes import load_scene
    from experiments.planning.sim import step_double_integrator

    obstacles = Obstacles.from_specs(load_scene("swap_rooms").obstacles)
    goal = np.array([[2.0, 6.5]])
    final = {}
    for reseed in (0, MPCConfig().reseed):
        dist = []
        for seed in range(3):
            mpc = SVBPMPC(MPCConfig(particles=24, iterations=15, reseed=reseed), obstacles, seed=seed)
            x = np.array([[6.3, 6.5, 0.0, 0.0]])
            mpc.reset(x, goal)
            for _ in range(150):  # 15 s
                x = step_double_integrator(x, mpc(x).astype(np.float64), 0.1)
            dist.append(float(np.linalg.norm(x[0, :2] - goal[0])))
        final[reseed] = dist
    assert min(final[0]) > 4.0, final  # stuck in front of the wall
    assert max(final[MPCConfig().reseed]) < 0.3, final  # through the gap and at the goal
