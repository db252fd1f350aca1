"""A simulated MBot that behaves like the board plus SLAM at the LCM level.

Subscribes `MBOT_VEL_CMD` (twist2D_t, latched like the real board: the last command runs until another
arrives) and `MBOT_ODOMETRY_RESET`. At every control tick (default 25 Hz, the 2024 firmware rate) it
publishes `MBOT_ODOMETRY` (pose2D_t) and `MBOT_VEL` (twist2D_t, measured body velocity). It publishes
`SLAM_POSE` (default 10 Hz) in the world frame, and `MBOT_TIMESYNC` at 1 Hz as MBot's serial server does.
Odometry starts at (0, 0, 0) like the board after boot; `MBOT_ODOMETRY_RESET` sets it. SLAM_POSE is the true
pose plus noise.

Noise (all seeded by `(seed, robot_id)`, off by default):
- actuation: each tick the true twist is cmd * (1 + N(0, actuation_scale)) + N(0, actuation_additive), per
  component, so the robot does not do exactly what it was told;
- odometry drift: odometry integrates the true twist plus N(0, odometry_drift) per component and tick (m/s,
  rad/s), so it wanders away from the truth like wheel odometry;
- SLAM: N(0, slam_xy_std) on x and y, N(0, slam_theta_std) on theta;
- latency: commands act `command_latency_s` after they arrive; SLAM poses are published `slam_latency_s` after
  the instant they describe (and stamped with that instant, as a real SLAM stamps its scan time).
Non-finite commands are not obeyed: the robot latches a zero twist and counts them in `rejected_commands`.

One robot alone: `SimMBot(adapter)` makes its own `World`; several robots: create one `World` and pass it to
each `SimMBot` (each with its own adapter: every real MBot has its own LCM bus). Step with `world.step()` or
run in real time with `await world.run()`; `SimMBot.step()` / `SimMBot.run()` forward to its world.
"""

from __future__ import annotations

import asyncio
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from hw.channels import MBOT_ODOMETRY, MBOT_ODOMETRY_RESET, MBOT_TIMESYNC, MBOT_VEL, MBOT_VEL_CMD, SLAM_POSE
from hw.kinematics import ZERO_TWIST, Twist, clamp_twist, integrate_pose, wrap_angle
from hw.lcm_adapter import LcmAdapter
from hw.mbot_lcm_msgs import pose2D_t, timestamp_t, twist2D_t
from sim_hw.errors import SimConfigError
from sim_hw.world import MBOT_RADIUS, World

_EPS = 1e-9


def _check_nonneg(owner: object, names: tuple[str, ...]) -> None:
    for name in names:
        value = getattr(owner, name)
        if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
            raise SimConfigError(f"{name} must be a finite number >= 0, got {value!r}")


@dataclass(frozen=True)
class NoiseConfig:
    """Seeded noise of one simulated MBot (all zero: a perfect robot)."""

    actuation_scale: float = 0.0  # relative std of the realized twist per component and tick
    actuation_additive: float = 0.0  # additive std per component and tick (m/s, rad/s)
    odometry_drift: float = 0.0  # std of the odometry twist error per component and tick (m/s, rad/s)
    slam_xy_std: float = 0.0  # m
    slam_theta_std: float = 0.0  # rad
    command_latency_s: float = 0.0
    slam_latency_s: float = 0.0

    def __post_init__(self) -> None:
        _check_nonneg(self, tuple(self.__dataclass_fields__))


@dataclass(frozen=True)
class SimConfig:
    """Board and SLAM behaviour of one simulated MBot."""

    kinematics: str = "omni"  # "omni" or "differential" (the Classic ignores vy)
    control_hz: float = 25.0  # integration and odometry rate when the robot makes its own world
    slam_hz: float = 10.0  # SLAM_POSE rate; 0 disables SLAM
    timesync_hz: float = 1.0  # MBOT_TIMESYNC rate; 0 disables it
    max_linear: float = 1.5  # m/s, saturation of the realized |(vx, vy)|
    max_angular: float = 6.0  # rad/s, saturation of the realized |wz|
    radius: float = MBOT_RADIUS
    seed: int = 0
    noise: NoiseConfig = field(default_factory=NoiseConfig)

    def __post_init__(self) -> None:
        if self.kinematics not in ("omni", "differential"):
            raise SimConfigError(f"kinematics must be 'omni' or 'differential', got {self.kinematics!r}")
        _check_nonneg(self, ("slam_hz", "timesync_hz"))
        for name in ("control_hz", "max_linear", "max_angular", "radius"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise SimConfigError(f"{name} must be a positive finite number, got {value!r}")
        if not isinstance(self.noise, NoiseConfig):
            raise SimConfigError(f"noise must be a NoiseConfig, got {type(self.noise).__name__}")


class SimMBot:
    """One simulated MBot on one LCM adapter, living in a `World`."""

    def __init__(
        self,
        adapter: LcmAdapter,
        config: SimConfig | None = None,
        *,
        robot_id: int = 0,
        start: tuple[float, float, float] = (0.0, 0.0, 0.0),
        world: World | None = None,
    ) -> None:
        self.adapter = adapter
        self.config = config or SimConfig()
        self.robot_id = robot_id
        self.world = world if world is not None else World(dt=1.0 / self.config.control_hz)
        self.body = self.world.add_body(robot_id, start, self.config.radius)
        self.rng = np.random.default_rng(np.random.SeedSequence([self.config.seed, robot_id]))
        self.odometry = (0.0, 0.0, 0.0)
        self.latched: Twist = ZERO_TWIST
        self.measured: Twist = ZERO_TWIST
        self.commands_received = 0
        self.rejected_commands = 0
        self._pending: deque[tuple[float, Twist]] = deque()  # (arrival sim time, command)
        self._slam_history: deque[tuple[float, float, float, float]] = deque()  # (t, x, y, theta) true
        self._next_slam = 0.0
        self._next_timesync = 0.0
        self._subs = [
            adapter.subscribe(MBOT_VEL_CMD, twist2D_t, self._on_command),
            adapter.subscribe(MBOT_ODOMETRY_RESET, pose2D_t, self._on_odometry_reset),
        ]
        self.world.attach(self)

    # ---- LCM input -----------------------------------------------------------------------------------------
    def _on_command(self, msg: twist2D_t, channel: str) -> None:
        self.commands_received += 1
        cmd = Twist(msg.vx, msg.vy, msg.wz)
        if not all(math.isfinite(v) for v in cmd):
            self.rejected_commands += 1
            cmd = ZERO_TWIST
        self._pending.append((self.world.t, cmd))

    def _on_odometry_reset(self, msg: pose2D_t, channel: str) -> None:
        if all(math.isfinite(v) for v in (msg.x, msg.y, msg.theta)):
            self.odometry = (float(msg.x), float(msg.y), wrap_angle(float(msg.theta)))

    # ---- world callbacks -----------------------------------------------------------------------------------
    def start_realtime(self) -> None:
        # A robot built outside the event loop has a manually drained adapter: read it from the loop now.
        self.adapter.attach()

    def before_step(self, world: World, dt: float) -> None:
        latency = self.config.noise.command_latency_s
        while self._pending and self._pending[0][0] + latency <= world.t + _EPS:
            self.latched = self._pending.popleft()[1]
        cmd = self.latched
        if self.config.kinematics == "differential":
            cmd = Twist(cmd.vx, 0.0, cmd.wz)
        noise = self.config.noise
        if cmd != ZERO_TWIST and (noise.actuation_scale > 0 or noise.actuation_additive > 0):
            scale = 1.0 + noise.actuation_scale * self.rng.standard_normal(3)  # 3
            add = noise.actuation_additive * self.rng.standard_normal(3)  # 3
            if self.config.kinematics == "differential":
                add[1] = 0.0
            cmd = Twist(*(np.asarray(cmd) * scale + add).tolist())
        self.body.twist = clamp_twist(cmd, self.config.max_linear, self.config.max_angular)

    def after_step(self, world: World, dt: float) -> None:
        noise = self.config.noise
        true = self.body.twist
        if noise.odometry_drift > 0:
            err = noise.odometry_drift * self.rng.standard_normal(3)  # 3
            if self.config.kinematics == "differential":
                err[1] = 0.0
            self.measured = Twist(*(np.asarray(true) + err).tolist())
        else:
            self.measured = true
        self.odometry = integrate_pose(*self.odometry, self.measured, dt)
        utime = world.utime()
        self._publish_pose(MBOT_ODOMETRY, utime, *self.odometry)
        vel = twist2D_t()
        vel.utime = utime
        vel.vx, vel.vy, vel.wz = self.measured
        self.adapter.publish(MBOT_VEL, vel)
        if self.config.slam_hz > 0:
            self._slam_history.append((world.t, self.body.x, self.body.y, self.body.theta))
            if world.t + _EPS >= self._next_slam:
                self._next_slam += 1.0 / self.config.slam_hz
                self._publish_slam(world)
        if self.config.timesync_hz > 0 and world.t + _EPS >= self._next_timesync:
            self._next_timesync += 1.0 / self.config.timesync_hz
            sync = timestamp_t()
            sync.utime = utime
            self.adapter.publish(MBOT_TIMESYNC, sync)

    def _publish_slam(self, world: World) -> None:
        noise = self.config.noise
        target = world.t - noise.slam_latency_s
        hist = self._slam_history
        # The newest recorded instant not after `target`: SLAM reports a scan taken slam_latency_s ago.
        while len(hist) > 1 and hist[1][0] <= target + _EPS:
            hist.popleft()
        t, x, y, theta = hist[0]
        if noise.slam_xy_std > 0 or noise.slam_theta_std > 0:
            n = self.rng.standard_normal(3)  # 3
            x += noise.slam_xy_std * n[0]
            y += noise.slam_xy_std * n[1]
            theta = wrap_angle(theta + noise.slam_theta_std * n[2])
        self._publish_pose(SLAM_POSE, world.epoch_utime + round(t * 1e6), x, y, theta)

    def _publish_pose(self, channel: str, utime: int, x: float, y: float, theta: float) -> None:
        msg = pose2D_t()
        msg.utime, msg.x, msg.y, msg.theta = utime, x, y, theta
        self.adapter.publish(channel, msg)

    # ---- convenience ---------------------------------------------------------------------------------------
    @property
    def true_pose(self) -> tuple[float, float, float]:
        return self.body.x, self.body.y, self.body.theta

    def step(self, n: int = 1) -> None:
        """Step this robot's world `n` ticks (all robots in a shared world advance together)."""
        self.world.step(n)

    async def run(self, duration: float | None = None, stop: asyncio.Event | None = None) -> None:
        """Run this robot's world in real time (see `World.run`)."""
        await self.world.run(duration=duration, stop=stop)

    def close(self) -> None:
        """Stop listening to LCM (the body stays in the world with its last twist zeroed)."""
        for sub in self._subs:
            sub.unsubscribe()
        self._subs.clear()
        self.latched = ZERO_TWIST
        self.body.twist = ZERO_TWIST
        if self in self.world.controllers:
            self.world.controllers.remove(self)
