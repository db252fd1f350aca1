"""Pure kinematics: frame rotations at several headings, unicycle tracking, limits, odometry update."""

from __future__ import annotations

import math

import pytest

from hw.kinematics import (
    Twist,
    body_to_world,
    clamp_twist,
    integrate_pose,
    unicycle_tracking,
    world_to_body,
    wrap_angle,
)

S = math.sqrt(0.5)


@pytest.mark.parametrize(
    ("theta", "expected"),
    [
        (0.0, (0.2, 0.0)),
        (math.pi / 2, (0.0, -0.2)),  # facing +y, world +x is to the robot's right
        (math.pi, (-0.2, 0.0)),
        (-math.pi / 2, (0.0, 0.2)),
        (math.pi / 4, (0.2 * S, -0.2 * S)),
        (3 * math.pi / 4, (-0.2 * S, -0.2 * S)),
    ],
)
def test_world_to_body_known_headings(theta: float, expected: tuple[float, float]) -> None:
    """A world-frame +x velocity of 0.2 m/s maps to the right body velocity at each heading."""
    vx, vy = world_to_body(0.2, 0.0, theta)
    assert vx == pytest.approx(expected[0], abs=1e-12)
    assert vy == pytest.approx(expected[1], abs=1e-12)


@pytest.mark.parametrize("theta", [-3.0, -1.0, 0.0, 0.7, 2.5, math.pi])
def test_body_world_round_trip(theta: float) -> None:
    """body_to_world inverts world_to_body and keeps the speed."""
    bx, by = world_to_body(0.3, -0.4, theta)
    assert math.hypot(bx, by) == pytest.approx(0.5)
    assert body_to_world(bx, by, theta) == pytest.approx((0.3, -0.4))


def test_unicycle_tracking_cases() -> None:
    """Aligned: full speed, no turn; 45 deg off: cos-scaled speed and proportional turn; behind: turn only."""
    assert unicycle_tracking(0.2, 0.0, 0.0, heading_gain=2.0) == pytest.approx((0.2, 0.0, 0.0))
    v, vy, w = unicycle_tracking(0.0, 0.2, math.pi / 4, heading_gain=2.0)  # want +y, face 45 deg
    assert (v, vy, w) == pytest.approx((0.2 * S, 0.0, 2.0 * math.pi / 4))
    v, vy, w = unicycle_tracking(-0.2, 0.0, 0.0, heading_gain=1.0)  # target straight behind
    assert v == 0.0 and vy == 0.0 and abs(w) == pytest.approx(math.pi)
    v, _, w = unicycle_tracking(0.0, -0.2, 0.0, heading_gain=1.0)  # 90 deg right: turn clockwise on the spot
    assert v == pytest.approx(0.0, abs=1e-12) and w == pytest.approx(-math.pi / 2)
    assert unicycle_tracking(0.0, 0.0, 1.0, heading_gain=2.0) == (0.0, 0.0, 0.0)


def test_clamp_keeps_direction() -> None:
    """Over-limit planar speed is scaled down along its own direction; wz is clipped."""
    out = clamp_twist(Twist(3.0, 4.0, -9.0), max_linear=1.0, max_angular=2.0)
    assert out == pytest.approx((0.6, 0.8, -2.0))
    assert clamp_twist(Twist(0.1, 0.1, 0.5), 1.0, 2.0) == Twist(0.1, 0.1, 0.5)


def test_wrap_angle_range() -> None:
    """Angles wrap into (-pi, pi], with -pi mapped to pi."""
    assert wrap_angle(-math.pi) == math.pi
    assert wrap_angle(3 * math.pi) == pytest.approx(math.pi)
    assert wrap_angle(2 * math.pi + 0.5) == pytest.approx(0.5)
    assert wrap_angle(-7.0) == pytest.approx(-7.0 + 2 * math.pi)


def test_integrate_pose_is_firmware_update() -> None:
    """One step is x += (vx c - vy s) dt, y += (vx s + vy c) dt, th += wz dt."""
    x, y, th = integrate_pose(1.0, 2.0, math.pi / 2, Twist(0.5, 0.25, 1.0), 0.1)
    assert (x, y, th) == pytest.approx((1.0 - 0.025, 2.0 + 0.05, math.pi / 2 + 0.1))
