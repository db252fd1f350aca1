"""The velocity tracker: feed-forward + feedback with limits, stale plans, and closed-loop convergence."""

from __future__ import annotations

import numpy as np
import pytest

from agent.controller import Tracker, guard, limit_accel


def _line(v=(0.2, 0.1), steps=10, dt=0.25, start=(0.0, 0.0)):
    k = np.arange(steps + 1)[:, None]
    return np.asarray(start) + np.asarray(v) * k * dt  # T+1 2


def test_on_reference_gives_feed_forward():
    """On the reference, the command is the plan's velocity."""
    tr = Tracker(gain=2.0, max_speed=1.0)
    plan = _line()
    v = tr.command(plan, 5.0, 0.25, 5.3, tuple(plan[0] + np.array([0.2, 0.1]) * 0.3))
    np.testing.assert_allclose(v, [0.2, 0.1], atol=1e-12)


def test_feedback_and_limit():
    """A position error adds gain x error; the result is clamped to max_speed along its direction."""
    tr = Tracker(gain=2.0, max_speed=1.0)
    plan = _line()
    v = tr.command(plan, 0.0, 0.25, 0.0, (0.0, -0.1))
    np.testing.assert_allclose(v, [0.2, 0.1 + 0.2], atol=1e-12)
    v = Tracker(gain=2.0, max_speed=0.3).command(plan, 0.0, 0.25, 0.0, (-1.0, 0.0))
    np.testing.assert_allclose(np.linalg.norm(v), 0.3)
    assert v[0] > 0


def test_stale_plan_and_goal_give_zero():
    """Past the plan's horizon nothing moves the robot; at the goal (plan ending there) the command is zero."""
    tr = Tracker()
    plan = _line()
    np.testing.assert_array_equal(tr.command(plan, 0.0, 0.25, 2.6, (0.0, 0.0)), [0.0, 0.0])
    still = np.zeros((11, 2))
    np.testing.assert_array_equal(tr.command(still, 0.0, 0.25, 0.1, (0.03, 0.0), goal=(0.0, 0.0)), [0.0, 0.0])
    # between the last state's time and the age limit the reference holds the last state (no feed-forward)
    ref, ff = tr.reference(plan, 0.0, 0.25, 2.5)
    np.testing.assert_allclose(ref, plan[-1])
    np.testing.assert_array_equal(ff, [0.0, 0.0])


def test_closed_loop_converges_to_plan():
    """Integrating the commands from a 0.2 m offset at 50 Hz converges onto the planned line."""
    tr = Tracker(gain=3.0, max_speed=1.0)
    plan = _line(v=(0.3, 0.0))
    p = np.array([0.0, 0.2])
    for i in range(100):  # 2 s
        t = i * 0.02
        p = p + 0.02 * tr.command(plan, 0.0, 0.25, t, tuple(p))
    ref, _ = tr.reference(plan, 0.0, 0.25, 2.0)
    assert np.linalg.norm(p - ref) < 0.01


def test_guard_known_answers():
    """Another robot 0.35 m ahead (+x), clearance 0.25 m, tau 0.5 s: at most (0.35 - 0.25) / 0.5 = 0.2 m/s towards
    it; the sideways part stays; motion away or sideways is left alone (the same array back); a robot beyond
    clearance + |v| tau changes nothing; inside the clearance nothing closes at all."""
    p, ahead = np.zeros(2), np.array([[0.35, 0.0]])
    np.testing.assert_allclose(guard(np.array([0.5, 0.3]), p, ahead, 0.25, 0.5), [0.2, 0.3], atol=1e-12)
    for v in ([-0.5, 0.1], [0.0, 0.5]):
        v = np.array(v)
        assert guard(v, p, ahead, 0.25, 0.5) is v
    v = np.array([0.5, 0.0])
    assert guard(v, p, np.array([[0.51, 0.0]]), 0.25, 0.5) is v  # 0.51 > 0.25 + 0.5 * 0.5
    np.testing.assert_allclose(guard(v, p, np.array([[0.2, 0.0]]), 0.25, 0.5), [0.0, 0.0], atol=1e-12)
    assert guard(v, p, np.zeros((0, 2)), 0.25, 0.5) is v


def test_guard_between_two_robots_stands_still_rather_than_closing():
    """Robots on both sides at 0.26 m (allowed 0.02 m/s towards each) and a command along the line: what is left
    closes on neither faster than allowed; one at 45 degrees on each side of +x only lets the robot go by them
    at 0.02 / cos 45 m/s along x."""
    p = np.zeros(2)
    both = np.array([[0.26, 0.0], [-0.26, 0.0]])
    out = guard(np.array([0.5, 0.0]), p, both, 0.25, 0.5)
    gap = both / 0.26
    assert (gap @ out <= 0.02 + 1e-12).all()
    wedge = 0.26 * np.array([[1.0, 1.0], [1.0, -1.0]]) / np.sqrt(2)
    out = guard(np.array([0.5, 0.0]), p, wedge, 0.25, 0.5)
    assert (wedge / 0.26) @ out == pytest.approx([0.02, 0.02])
    np.testing.assert_allclose(out, [0.02 * np.sqrt(2), 0.0], atol=1e-12)


def test_two_guarded_robots_driving_at_each_other_stop_at_the_clearance():
    """Two robots 1 m apart commanded at each other at 0.5 m/s, each guarding against where the other is, in
    steps of 0.05 s: they stop closing at the clearance (0.25 m) and never come nearer."""
    a, b = np.array([0.0, 0.0]), np.array([1.0, 0.0])
    closest = 1.0
    for _ in range(200):
        va = guard(np.array([0.5, 0.0]), a, b[None], 0.25, 0.5)
        vb = guard(np.array([-0.5, 0.0]), b, a[None], 0.25, 0.5)
        a, b = a + 0.05 * va, b + 0.05 * vb
        closest = min(closest, float(np.linalg.norm(b - a)))
    assert 0.25 <= closest < 0.251


def test_limit_accel_known_answers():
    """From (0.3, 0) towards (0, 0.4) at 1 m/s^2 over 0.05 s: 0.05 m/s of the 0.5 m/s change, along it; a change
    within the limit and a stop come back as they are."""
    last = np.array([0.3, 0.0])
    np.testing.assert_allclose(limit_accel(np.array([0.0, 0.4]), last, 0.05, 1.0), [0.27, 0.04], atol=1e-12)
    near = np.array([0.32, 0.01])
    assert limit_accel(near, last, 0.05, 1.0) is near
    stop = np.zeros(2)
    assert limit_accel(stop, last, 0.05, 1.0) is stop
