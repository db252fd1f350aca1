"""MBot LCM types: fingerprints pinned to MBot's mbot_lcm_msgs, round trips, and fresh-codegen equality."""

from __future__ import annotations

import math
import struct
import tempfile
from pathlib import Path

import pytest

from hw import mbot_lcm_msgs as m
from hw import regen_types

# From the reference note (lcm-gen 1.5.3 on MBot's own .lcm files).
FINGERPRINTS = {
    "timestamp_t": "4d0d41c1f105b12f",
    "twist2D_t": "85d72aee83523195",
    "pose2D_t": "1f317af1246276ac",
    "path2D_t": "efadf583af374079",
    "mbot_encoders_t": "aefa0bcd9e362081",
    "mbot_motor_vel_t": "8119c7c9136961b1",
    "mbot_motor_pwm_t": "76800874d953b1e9",
    "mbot_imu_t": "9ef39a5ffc75e462",
    "lidar_t": "89dc5b879a5056cf",
}


def f32(x: float) -> float:
    return struct.unpack("f", struct.pack("f", x))[0]


@pytest.mark.parametrize("name", sorted(FINGERPRINTS))
def test_fingerprint_matches_mbot(name: str) -> None:
    """Each packed fingerprint equals the one MBot's own bindings put on the wire."""
    cls = getattr(m, name)
    assert cls._get_packed_fingerprint().hex() == FINGERPRINTS[name]
    assert cls().encode()[:8].hex() == FINGERPRINTS[name]


def test_twist_and_pose_round_trip() -> None:
    """twist2D_t and pose2D_t survive encode/decode with float32 precision and int64 utime."""
    t = m.twist2D_t()
    t.utime, t.vx, t.vy, t.wz = 2**62 + 5, 0.2, -0.1, 1.3
    back = m.twist2D_t.decode(t.encode())
    assert (back.utime, back.vx, back.vy, back.wz) == (2**62 + 5, f32(0.2), f32(-0.1), f32(1.3))
    p = m.pose2D_t()
    p.utime, p.x, p.y, p.theta = 17, 1.5, -2.25, -math.pi
    back = m.pose2D_t.decode(p.encode())
    assert (back.utime, back.x, back.y, back.theta) == (17, 1.5, -2.25, f32(-math.pi))
    assert len(t.encode()) == 8 + 8 + 3 * 4


def test_variable_length_and_nested_round_trip() -> None:
    """path2D_t (nested pose2D_t) and lidar_t (variable arrays) round-trip element by element."""
    path = m.path2D_t()
    path.utime, path.path_length = 3, 4
    for k in range(4):
        p = m.pose2D_t()
        p.utime, p.x, p.y, p.theta = k, k * 0.5, -k * 0.25, k * 0.125
        path.path.append(p)
    back = m.path2D_t.decode(path.encode())
    assert back.path_length == 4
    assert [(q.utime, q.x, q.y, q.theta) for q in back.path] == [
        (k, k * 0.5, -k * 0.25, k * 0.125) for k in range(4)
    ]
    lidar = m.lidar_t()
    lidar.utime, lidar.num_ranges = 9, 3
    lidar.ranges, lidar.thetas = [1.0, 2.5, 4.0], [0.0, 0.5, 1.0]
    lidar.times, lidar.intensities = [10, 20, 2**40], [0.25, 0.5, 0.75]
    back = m.lidar_t.decode(lidar.encode())
    assert tuple(map(list, (back.ranges, back.thetas, back.times, back.intensities))) == (
        [1.0, 2.5, 4.0],
        [0.0, 0.5, 1.0],
        [10, 20, 2**40],
        [0.25, 0.5, 0.75],
    )


def test_fixed_array_types_round_trip() -> None:
    """Encoders, motor velocity/PWM and IMU keep their fixed-size arrays in order."""
    enc = m.mbot_encoders_t()
    enc.utime, enc.ticks, enc.delta_ticks, enc.delta_time = 1, [2**40, -5, 7], [1, -2, 3], 40000
    back = m.mbot_encoders_t.decode(enc.encode())
    assert (list(back.ticks), list(back.delta_ticks), back.delta_time) == ([2**40, -5, 7], [1, -2, 3], 40000)
    vel = m.mbot_motor_vel_t()
    vel.velocity = [1.5, -2.5, 0.0]
    assert list(m.mbot_motor_vel_t.decode(vel.encode()).velocity) == [1.5, -2.5, 0.0]
    pwm = m.mbot_motor_pwm_t()
    pwm.pwm = [0.5, -1.0, 0.25]
    assert list(m.mbot_motor_pwm_t.decode(pwm.encode()).pwm) == [0.5, -1.0, 0.25]
    imu = m.mbot_imu_t()
    imu.gyro, imu.accel, imu.mag = [0.5, 1.0, 1.5], [0.0, 0.0, 9.75], [0.25, 0.5, 0.75]
    imu.angles_rpy, imu.angles_quat, imu.temp = [0.0, 0.5, 1.0], [1.0, 0.0, 0.0, 0.0], 31.5
    back = m.mbot_imu_t.decode(imu.encode())
    assert (list(back.accel), list(back.angles_quat), back.temp) == (
        [0.0, 0.0, 9.75],
        [1.0, 0.0, 0.0, 0.0],
        31.5,
    )
    assert len(imu.encode()) == 8 + 8 + 17 * 4


def test_decode_rejects_other_type() -> None:
    """Bytes of one type do not decode as another (fingerprint check)."""
    with pytest.raises(ValueError):
        m.pose2D_t.decode(m.twist2D_t().encode())


def test_committed_bindings_match_fresh_lcm_gen() -> None:
    """hw/mbot_lcm_msgs is exactly what the bundled lcm-gen makes from hw/lcmtypes (no hand edits)."""
    try:
        regen_types.find_lcm_gen()
    except regen_types.LcmGenMissing as exc:
        pytest.skip(str(exc))
    with tempfile.TemporaryDirectory() as tmp:
        fresh = regen_types.generate(Path(tmp))
        assert sorted(p.name for p in fresh.glob("*.py")) == sorted(
            p.name for p in regen_types.BINDINGS_DIR.glob("*.py")
        )
        assert regen_types.differences(fresh) == []
