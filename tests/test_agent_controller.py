"""The velocity tracker: feed-forward + feedback with limits, stale plans, and closed-loop convergence."""

from __future__ import annotations

import numpy as np

from agent.controller import Tracker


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
