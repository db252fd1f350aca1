"""Belief summaries: encoding, validation, time alignment, staleness, and the divide-out against centralized SVBP."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from agent import summary as sm
from agent.config import AgentConfig
from agent.core import mpc_config
from agent.errors import SummaryError
from bridge import protocol as bp
from runtime.mpc import Adam, PlanState, make_planner


def _wire(s: sm.BeliefSummary) -> dict:
    """Through real bridge bytes, as a subscriber receives it."""
    return bp.decode(bp.encode({"op": "publish", "topic": "belief", "msg": sm.encode(s)}))["msg"]


def _summary(m: int = 4, t: int = 3, k: int = 2, seed: int = 0) -> sm.BeliefSummary:
    rng = np.random.default_rng(seed)
    return sm.BeliefSummary(
        7,
        12,
        1000.25,
        0.25,
        rng.standard_normal((m, t + 1, 2)).astype(np.float32),
        rng.standard_normal(m).astype(np.float32),
        rng.standard_normal((k, m)).astype(np.float32),
        np.arange(k, dtype=np.int64),
        frozenset({3, 5}),
        chosen=frozenset({1, 4}),
    )


def test_encode_decode_round_trip():
    """A summary survives encode -> bridge frame bytes -> decode exactly; one without `held` holds nobody, one
    without `chosen` (from a sender that predates it) chose nobody."""
    s = _summary()
    d = sm.decode(_wire(s), expect_particles=4)
    assert (d.robot_id, d.seq, d.t0, d.dt, d.held, d.chosen) == (7, 12, 1000.25, 0.25, {3, 5}, {1, 4})
    assert sm.decode({k: v for k, v in _wire(s).items() if k != "held"}).held == frozenset()
    assert sm.decode({k: v for k, v in _wire(s).items() if k != "chosen"}).chosen == frozenset()
    for name in ("positions", "log_unary", "log_in", "neighbour_ids"):
        np.testing.assert_array_equal(getattr(d, name), getattr(s, name))


@pytest.mark.parametrize(
    ("mutate", "text"),
    [
        (lambda m: m.pop("log_in"), "lacks log_in"),
        (lambda m: m.update(positions=np.zeros((4, 4, 3), np.float32)), "expected (M, T+1, 2)"),
        (lambda m: m.update(log_unary=np.zeros(5, np.float32)), "log_unary has shape (5,), expected (4,)"),
        (lambda m: m.update(log_in=np.zeros((3, 4), np.float32)), "log_in has shape (3, 4), expected (2, 4)"),
        (lambda m: m["positions"].__setitem__((0, 0, 0), np.nan), "positions contain NaN"),
        (lambda m: m["log_unary"].__setitem__(0, np.nan), "log_unary contains NaN"),
        (lambda m: m.update(dt=0.0), "dt must be > 0"),
        (lambda m: m.update(t0=float("inf")), "t0 must be a finite number"),
        (lambda m: m.update(seq=-1), "seq must be a non-negative integer"),
        (lambda m: m.update(neighbour_ids=np.array([1, 1])), "duplicates"),
        (lambda m: m.update(positions=[[0, 0]]), "positions must be an array"),
        (lambda m: m.update(held=[1, "2"]), "held must be a list of robot ids"),
        (lambda m: m.update(held=3), "held must be a list of robot ids"),
        (lambda m: m.update(chosen=[True]), "chosen must be a list of robot ids"),
    ],
)
def test_decode_rejects_bad_summaries(mutate, text):
    """Malformed summaries raise SummaryError saying what was expected and what arrived."""
    msg = _wire(_summary())
    msg = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in msg.items()}
    mutate(msg)
    with pytest.raises(SummaryError, match=None) as err:
        sm.decode(msg)
    assert text in str(err.value)


def test_decode_rejects_wrong_particle_count_and_non_map():
    """The particle count is checked against the receiver's; a non-map is refused."""
    with pytest.raises(SummaryError, match="has 4 particles, expected 50"):
        sm.decode(_wire(_summary()), expect_particles=50)
    with pytest.raises(SummaryError, match="must be a map"):
        sm.decode([1, 2])


def test_align_known_answers():
    """Linear trajectories resample exactly; before t0 the first state holds, past the horizon the last holds
    (or, extrapolating, the last velocity continues)."""
    dt = 0.25
    k = np.arange(5)  # 5 states
    vel = np.array([[1.0, -2.0], [0.5, 0.0]])  # 2 particles
    pos = (np.array([[0.0, 1.0], [2.0, 2.0]])[:, None] + vel[:, None] * (k[None, :, None] * dt)).astype(np.float64)
    # grid shifted by 0.1 s: every point inside the horizon is on the line
    out = sm.align(pos, 10.0, dt, 10.1, dt, 4)
    expect = pos[:, :1] + vel[:, None] * (0.1 + dt * np.arange(4))[None, :, None]
    np.testing.assert_allclose(out, expect, atol=1e-12)
    # identical grid: exact copy
    np.testing.assert_array_equal(sm.align(pos, 3.0, dt, 3.0, dt, 5), pos)
    # starting before t0: hold the first state
    np.testing.assert_allclose(sm.align(pos, 10.0, dt, 9.0, dt, 2), np.repeat(pos[:, :1], 2, 1))
    # past the horizon (t0 + 1.0 is the last state): hold, or extrapolate the last segment's velocity
    late = sm.align(pos, 10.0, dt, 10.5, dt, 4)
    np.testing.assert_allclose(late[:, 2:], np.repeat(pos[:, -1:], 2, 1))
    ext = sm.align(pos, 10.0, dt, 10.5, dt, 4, extrapolate=True)
    np.testing.assert_allclose(ext, pos[:, :1] + vel[:, None] * (0.5 + dt * np.arange(4))[None, :, None])
    # a different source dt (0.5 s) is resampled onto the receiver's 0.25 s grid
    coarse = pos[:, ::2]  # 3 states at 0.5 s
    np.testing.assert_allclose(sm.align(coarse, 10.0, 0.5, 10.0, dt, 5), pos, atol=1e-12)


def test_staleness_uses_clock_offset():
    """A summary is stale once its first state is older than max_age on the receiver's clock."""
    s = _summary()  # t0 = 1000.25 in the sender's clock
    assert not sm.is_stale(s, 1000.9, 1.0)
    assert sm.is_stale(s, 1001.5, 1.0)
    # the sender's clock runs 2 s ahead: its t0 is 998.25 on ours
    assert sm.is_stale(s, 1000.9, 1.0, offset=2.0)


def test_divide_out_picks_my_row():
    """NeighbourData takes log_total = log phi + sum of incoming, and the receiver's own row as the divide-out."""
    a, b = _summary(seed=1), _summary(seed=2)
    b = sm.BeliefSummary(8, 1, a.t0, a.dt, b.positions, b.log_unary, b.log_in, np.array([5, 1]))
    nd = sm.neighbour_data(1, [a, b], a.t0, a.dt, 3)
    np.testing.assert_allclose(nd.log_total[0], a.log_unary + a.log_in.sum(0), rtol=1e-6)
    np.testing.assert_array_equal(nd.log_from_receiver[0], a.log_in[1])  # a's ids are [0, 1]
    np.testing.assert_array_equal(nd.log_from_receiver[1], b.log_in[1])  # b's ids are [5, 1]
    nd = sm.neighbour_data(9, [a], a.t0, a.dt, 3)  # not heard from 9 yet: nothing to divide out
    assert float(np.abs(nd.log_from_receiver).sum()) == 0.0


def _slice(state: PlanState, s: int, others: list[int]) -> PlanState:
    opt = state.opt
    if opt is not None:
        opt = Adam(opt.m[s : s + 1], opt.v[s : s + 1], opt.t)
    return PlanState(
        state.controls[s : s + 1],
        state.start[s : s + 1],
        state.goal[s : s + 1],
        state.pos[s : s + 1],
        state.vel[s : s + 1],
        state.log_phi[s : s + 1],
        state.score_phi[s : s + 1],
        state.log_in[s : s + 1, others],
        opt,
    )


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_decentralized_equals_centralized(backend):
    """Each robot's robot_step on decoded wire summaries (with the divide-out) gives the same particles and
    messages as the centralized swarm_step, with either planner backend; without the divide-out it does not."""
    cfg = mpc_config(AgentConfig(robot_id=0))
    planner = make_planner(cfg, backend=backend)
    r = 0.5  # close together: every pair interacts through the collision factor
    ang = [math.pi / 2 + 2 * math.pi * i / 3 for i in range(3)]
    starts = np.array([[r * math.cos(a), r * math.sin(a)] for a in ang])
    state = planner.init(starts, -starts, np.random.default_rng(3))
    mask = ~np.eye(3, dtype=bool)
    for _ in range(4):
        state, info = planner.swarm_step(state, mask)
    assert info["near"] != 0
    new, _ = planner.swarm_step(state, mask)
    n = cfg.particles
    differs = False
    for s in range(3):
        others = [t for t in range(3) if t != s]
        sums = []
        for t in others:
            t_nb = [u for u in range(3) if u != t]
            pub = sm.BeliefSummary(
                t, 5, 100.0, cfg.dt, state.pos[t].reshape(n, -1, 2), state.log_phi[t],
                state.log_in[t, t_nb], np.array(t_nb),
            )  # fmt: skip
            sums.append(sm.decode(_wire(pub), n))
        nd = sm.neighbour_data(s, sums, 100.0, cfg.dt, cfg.horizon)
        out, _ = planner.robot_step(_slice(state, s, others), nd)
        np.testing.assert_allclose(out.controls[0], new.controls[s], atol=1e-5, rtol=1e-5)
        np.testing.assert_allclose(out.log_in[0], new.log_in[s, others], atol=1e-4, rtol=1e-5)
        no_div = nd._replace(log_from_receiver=np.zeros_like(nd.log_from_receiver))
        wrong, _ = planner.robot_step(_slice(state, s, others), no_div)
        differs |= not np.allclose(wrong.controls[0], new.controls[s], atol=1e-5)
    assert differs


def test_path_is_the_senders_plan_when_it_sent_one():
    """`path` is the tracked plan a summary carries (float64), interpolated by `path_at` and `position_now`; a
    summary without one (a sender that predates it) is taken to drive its particles' mean. A plan of the wrong
    shape or with NaN is refused."""
    s = _summary()
    assert s.plan is None
    np.testing.assert_array_equal(s.path, s.mean_path)
    plan = np.stack([np.linspace(0.0, 0.75, 4), np.full(4, 2.0)], -1).astype(np.float32)  # 0.25 m per step
    d = sm.decode(_wire(replace(s, plan=plan)))
    assert d.path.dtype == np.float64
    np.testing.assert_array_equal(d.path, plan)
    np.testing.assert_allclose(d.position_now(s.t0 + 0.375), [0.375, 2.0])
    np.testing.assert_allclose(d.path_at(np.array([s.t0 - 1.0, s.t0 + 9.0])), [[0.0, 2.0], [0.75, 2.0]])
    for bad in (plan[:3], np.where(plan > 0.5, np.nan, plan).astype(np.float32), plan.astype(np.int32)):
        msg = _wire(s)
        msg["plan"] = bad
        with pytest.raises(SummaryError, match="plan must be finite floats of shape"):
            sm.decode(msg)


def test_mean_path_is_the_mean_of_the_aligned_particles():
    """The neighbourhood's cheap mean plan (interpolated mean trajectory) equals the mean of `align` over the
    particles: before t0, on a state, between states, past the horizon."""
    rng = np.random.default_rng(3)
    s = sm.BeliefSummary(
        1, 1, 10.0, 0.25, rng.normal(size=(6, 5, 2)).astype(np.float32), np.zeros(6, np.float32),
        np.zeros((0, 6), np.float32), np.zeros(0, np.int64),
    )  # fmt: skip
    times = np.array([9.0, 10.0, 10.3, 10.75, 10.99, 30.0])
    got = s.path_at(times)
    for t, row in zip(times, got, strict=True):
        want = sm.align(s.positions, s.t0, s.dt, t, s.dt, 1).mean(0)[0]
        np.testing.assert_allclose(row, want, atol=1e-6)
        np.testing.assert_allclose(s.position_now(t), want, atol=1e-6)
