"""Pure planar kinematics shared by the robot interface and the simulated MBot (no I/O, no LCM).

Conventions follow the MBot firmware: body frame x forward, y left, wz counter-clockwise positive; headings
are wrapped to (-pi, pi]; odometry does x += (vx cos th - vy sin th) dt, y += (vx sin th + vy cos th) dt,
th += wz dt.
"""

from __future__ import annotations

import math
from typing import NamedTuple


class Twist(NamedTuple):
    """A body-frame velocity: vx, vy in m/s, wz in rad/s."""

    vx: float
    vy: float
    wz: float


ZERO_TWIST = Twist(0.0, 0.0, 0.0)


def wrap_angle(theta: float) -> float:
    """Wrap an angle to (-pi, pi]."""
    wrapped = math.remainder(theta, math.tau)  # in [-pi, pi]
    return math.pi if wrapped == -math.pi else wrapped


def world_to_body(vx_w: float, vy_w: float, theta: float) -> tuple[float, float]:
    """Rotate a world-frame velocity into the body frame of a robot with heading `theta`."""
    c, s = math.cos(theta), math.sin(theta)
    return c * vx_w + s * vy_w, -s * vx_w + c * vy_w


def body_to_world(vx_b: float, vy_b: float, theta: float) -> tuple[float, float]:
    """Rotate a body-frame velocity into the world frame (inverse of `world_to_body`)."""
    c, s = math.cos(theta), math.sin(theta)
    return c * vx_b - s * vy_b, s * vx_b + c * vy_b


def unicycle_tracking(
    vx_w: float, vy_w: float, theta: float, heading_gain: float, max_heading_error: float = math.pi / 2
) -> Twist:
    """Body twist (v, 0, w) with which a differential-drive robot follows a world-frame velocity.

    The heading is steered towards the desired direction with a proportional gain; the forward speed is the
    desired speed scaled by cos(heading error) and drops to zero once the error exceeds `max_heading_error`,
    so the robot turns on the spot before driving off in a direction it does not face.
    """
    speed = math.hypot(vx_w, vy_w)
    if speed < 1e-9:
        return ZERO_TWIST
    error = wrap_angle(math.atan2(vy_w, vx_w) - theta)
    forward = speed * math.cos(error) if abs(error) <= max_heading_error else 0.0
    return Twist(max(forward, 0.0), 0.0, heading_gain * error)


def clamp_twist(twist: Twist, max_linear: float, max_angular: float) -> Twist:
    """Scale (vx, vy) so its norm is at most `max_linear` (direction kept) and clip |wz| to `max_angular`."""
    vx, vy, wz = twist
    speed = math.hypot(vx, vy)
    if speed > max_linear:
        k = max_linear / speed
        vx, vy = vx * k, vy * k
    wz = min(max(wz, -max_angular), max_angular)
    return Twist(vx, vy, wz)


def integrate_pose(x: float, y: float, theta: float, twist: Twist, dt: float) -> tuple[float, float, float]:
    """One Euler step of the firmware's odometry update; returns the new (x, y, theta)."""
    c, s = math.cos(theta), math.sin(theta)
    vx, vy, wz = twist
    return x + (vx * c - vy * s) * dt, y + (vx * s + vy * c) * dt, wrap_angle(theta + wz * dt)
