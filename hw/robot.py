"""The robot interface the agent drives an MBot through: latest pose, velocity commands, deadman, heartbeat.

    async with MBotInterface(adapter, RobotConfig(kinematics="omni")) as robot:
        pose = await robot.wait_for_pose(timeout=2.0)
        robot.drive_world(0.2, 0.0)          # world-frame m/s, converted with the current heading
        ...
    # leaving the block (normally, by exception or by cancellation) publishes a zero twist

Safety model. The MBot board latches the last `MBOT_VEL_CMD` and has no per-command timeout, so this interface
sends a zero twist itself:
- when the pose goes stale (no pose for `stale_pose_s`): `drive` then refuses to move and the deadman task
  zeroes a moving robot;
- when the caller stops commanding (no `drive` for `command_timeout_s`) while the last command was non-zero;
- on a rejected command (non-finite values), on any exception or cancellation that leaves the `async with`
  block, and on `close()`.
For the case where the whole process dies (SIGKILL, a hung event loop) it publishes
a heartbeat that the separate `steinswarm watchdog` process watches; see `hw.watchdog`.

`drive`, `drive_world` and `stop` only publish (LCM publish never waits on the network), so they are plain
methods callable from async code. Pose callbacks run on the event loop through the `LcmAdapter`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

from hw.channels import (
    MBOT_ODOMETRY,
    MBOT_ODOMETRY_RESET,
    MBOT_VEL,
    MBOT_VEL_CMD,
    SLAM_POSE,
    STEINSWARM_HEARTBEAT,
)
from hw.errors import CommandError, ConfigError, PoseTimeout
from hw.kinematics import ZERO_TWIST, Twist, clamp_twist, unicycle_tracking, world_to_body
from hw.lcm_adapter import LcmAdapter, Subscription
from hw.mbot_lcm_msgs import pose2D_t, timestamp_t, twist2D_t

log = logging.getLogger(__name__)

KINEMATICS = ("omni", "differential")
POSE_SOURCES = {"slam": SLAM_POSE, "odometry": MBOT_ODOMETRY}
DEADMAN_MAX_SLEEP = 0.1  # s: the longest the deadman sleeps (while stopped, or with a far deadline)


def now_utime() -> int:
    """Wall-clock time as LCM `utime`: int64 microseconds since the Unix epoch."""
    return time.time_ns() // 1000


@dataclass(frozen=True)
class RobotConfig:
    """How the interface drives one MBot. Defaults suit an omni MBot planning from SLAM_POSE."""

    kinematics: str = "omni"  # "omni" (vx, vy, wz) or "differential" (Classic: vy is always 0)
    pose_source: str = "slam"  # "slam" -> SLAM_POSE, "odometry" -> MBOT_ODOMETRY
    max_linear: float = 0.6  # m/s, limit on |(vx, vy)| (MBot motion-controller template speed)
    max_angular: float = 2.0  # rad/s, limit on |wz|
    stale_pose_s: float | None = 0.5  # pose older than this stops the robot; None: drive without a pose
    command_timeout_s: float | None = 0.5  # no drive() for this long zeroes a moving robot; None: off
    deadman_period_s: float = 0.02  # the least time between two deadman checks (`MBotInterface.deadman_delay`)
    heartbeat_hz: float = 10.0  # heartbeat rate for `steinswarm watchdog`; 0 disables
    heartbeat_channel: str = STEINSWARM_HEARTBEAT
    command_channel: str = MBOT_VEL_CMD
    heading_gain: float = 2.0  # 1/s, differential drive: wz = gain * heading error in drive_world
    pose_extrapolation_s: float = 0.3  # `pose_now` carries the pose forward at most this long; 0: never

    def __post_init__(self) -> None:
        if self.kinematics not in KINEMATICS:
            raise ConfigError(f"kinematics must be one of {KINEMATICS}, got {self.kinematics!r}")
        if self.pose_source not in POSE_SOURCES:
            raise ConfigError(f"pose_source must be one of {tuple(POSE_SOURCES)}, got {self.pose_source!r}")
        for name in ("max_linear", "max_angular", "deadman_period_s", "heading_gain"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive finite number, got {value!r}")
        if not (isinstance(self.pose_extrapolation_s, int | float) and 0 <= self.pose_extrapolation_s <= 1):
            raise ConfigError(f"pose_extrapolation_s must be in [0, 1], got {self.pose_extrapolation_s!r}")
        for name in ("stale_pose_s", "command_timeout_s"):
            value = getattr(self, name)
            if value is not None and not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive number or None, got {value!r}")
        if not (isinstance(self.heartbeat_hz, int | float) and 0 <= self.heartbeat_hz < 1000):
            raise ConfigError(f"heartbeat_hz must be in [0, 1000), got {self.heartbeat_hz!r}")

    @property
    def pose_channel(self) -> str:
        return POSE_SOURCES[self.pose_source]


class PoseSample(NamedTuple):
    """A pose as received: x, y (m), theta (rad), the message's utime and the local monotonic receive time."""

    x: float
    y: float
    theta: float
    utime: int
    received: float


class MBotInterface:
    """Latest pose, body/world velocity commands with limits, deadman and heartbeat for one MBot over LCM."""

    def __init__(
        self,
        adapter: LcmAdapter,
        config: RobotConfig | None = None,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.adapter = adapter
        self.config = config or RobotConfig()
        self._clock = clock
        self._pose: PoseSample | None = None
        self._velocity: twist2D_t | None = None
        self._pose_event = asyncio.Event()
        self._subs: list[Subscription] = []
        self._tasks: list[asyncio.Task[None]] = []
        self.last_command: Twist = ZERO_TWIST
        self.last_command_time = -math.inf
        self.stop_reason: str | None = None  # why the last zero twist was sent ("stop", "stale pose", ...)
        self.zero_count = 0  # zero twists sent by stop/deadman paths
        self.started = False

    # ---- lifetime ------------------------------------------------------------------------------------------
    async def start(self) -> MBotInterface:
        """Subscribe to the pose (and measured velocity) and start the deadman and heartbeat tasks."""
        if self.started:
            return self
        self.adapter.attach()
        self._subs.append(self.adapter.subscribe(self.config.pose_channel, pose2D_t, self._on_pose))
        self._subs.append(self.adapter.subscribe(MBOT_VEL, twist2D_t, self._on_velocity))
        self._tasks.append(asyncio.create_task(self._deadman_loop(), name="mbot-deadman"))
        if self.config.heartbeat_hz > 0:
            self._tasks.append(asyncio.create_task(self._heartbeat_loop(), name="mbot-heartbeat"))
        self.started = True
        return self

    async def close(self, reason: str = "shutdown") -> None:
        """Send a zero twist, stop the background tasks and unsubscribe (idempotent)."""
        # Zero first and synchronously: if closing is itself interrupted the robot is already stopped.
        self.stop(reason)
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._tasks.clear()
        for sub in self._subs:
            sub.unsubscribe()
        self._subs.clear()
        self.started = False

    async def __aenter__(self) -> MBotInterface:
        return await self.start()

    async def __aexit__(self, exc_type: object, exc: object, tb: object) -> None:
        if exc_type is None:
            reason = "shutdown"
        elif isinstance(exc, asyncio.CancelledError):
            reason = "cancelled"
        else:
            reason = "exception"
        await self.close(reason)

    # ---- pose ----------------------------------------------------------------------------------------------
    def _on_pose(self, msg: pose2D_t, channel: str) -> None:
        if not all(math.isfinite(v) for v in (msg.x, msg.y, msg.theta)):
            log.warning("ignoring non-finite pose on %s: (%r, %r, %r)", channel, msg.x, msg.y, msg.theta)
            return
        self._pose = PoseSample(msg.x, msg.y, msg.theta, msg.utime, self._clock())
        self._pose_event.set()

    def _on_velocity(self, msg: twist2D_t, channel: str) -> None:
        self._velocity = msg

    def pose(self) -> PoseSample | None:
        """The latest pose (from SLAM_POSE or MBOT_ODOMETRY per config), or None before the first one."""
        return self._pose

    def pose_now(self) -> PoseSample | None:
        """The latest pose carried forward to now: by the latest measured velocity (MBOT_VEL, body frame, turned
        into the world by the pose's heading) over the time since the pose arrived, at most
        `pose_extrapolation_s`. SLAM_POSE comes at 10 Hz, and a busy process reads it late: the robot is where it
        drove since, not where it was (in the 32-robot loopback swarm the pose was 0.05 s old at the median and
        up to 0.3 s). The latest pose as it came without a measured velocity or with extrapolation off. The
        velocity is the latest MBOT_VEL however old (the board sends it with every odometry message, 25 Hz)."""
        p, v, limit = self._pose, self._velocity, self.config.pose_extrapolation_s
        if p is None or v is None or limit <= 0:
            return p
        age = min(max(self._clock() - p.received, 0.0), limit)
        c, s = math.cos(p.theta), math.sin(p.theta)
        return p._replace(
            x=p.x + age * (c * v.vx - s * v.vy),
            y=p.y + age * (s * v.vx + c * v.vy),
            theta=math.remainder(p.theta + age * v.wz, math.tau),
        )

    @property
    def pose_age(self) -> float:
        """Seconds since the latest pose arrived (local monotonic clock); inf before the first one."""
        return math.inf if self._pose is None else self._clock() - self._pose.received

    @property
    def pose_stale(self) -> bool:
        """True when no pose arrived within `stale_pose_s` (never, if staleness is disabled)."""
        limit = self.config.stale_pose_s
        return limit is not None and self.pose_age > limit

    def measured_velocity(self) -> Twist | None:
        """The latest measured body velocity from MBOT_VEL, or None."""
        v = self._velocity
        return None if v is None else Twist(v.vx, v.vy, v.wz)

    async def wait_for_pose(self, timeout: float, max_age: float | None = None) -> PoseSample:
        """Wait until a pose no older than `max_age` (default: `stale_pose_s`, else any) is available."""
        limit = max_age if max_age is not None else self.config.stale_pose_s
        deadline = self._clock() + timeout
        while True:
            pose = self._pose
            if pose is not None and (limit is None or self.pose_age <= limit):
                return pose
            remaining = deadline - self._clock()
            if remaining <= 0:
                raise PoseTimeout(
                    f"no pose on {self.config.pose_channel} fresher than {limit} s within {timeout} s "
                    f"(latest age {self.pose_age:.3f} s)"
                )
            self._pose_event.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._pose_event.wait(), timeout=remaining)

    # ---- commands ------------------------------------------------------------------------------------------
    def drive(self, vx: float, vy: float = 0.0, wz: float = 0.0) -> Twist:
        """Command a body-frame twist (m/s, m/s, rad/s), clamped to the limits; returns what was sent.

        Differential robots ignore vy (as the board does). With a stale pose a zero twist is sent instead.
        Non-finite values send a zero twist and raise `CommandError`.
        """
        try:
            twist = Twist(float(vx), float(vy), float(wz))
        except (TypeError, ValueError) as exc:
            self.stop("rejected command")
            raise CommandError(f"velocity must be three numbers, got ({vx!r}, {vy!r}, {wz!r})") from exc
        if not all(math.isfinite(v) for v in twist):
            self.stop("rejected command")
            raise CommandError(f"velocity must be finite, got ({vx!r}, {vy!r}, {wz!r}); sent zero twist")
        if self.config.kinematics == "differential":
            twist = Twist(twist.vx, 0.0, twist.wz)
        if self.pose_stale:
            self.stop("stale pose")
            return ZERO_TWIST
        twist = clamp_twist(twist, self.config.max_linear, self.config.max_angular)
        self._publish(twist)
        if twist != ZERO_TWIST:
            self.stop_reason = None
        return twist

    def body_twist_for_world(self, vx_w: float, vy_w: float, wz: float = 0.0) -> Twist | None:
        """The body twist realizing a world-frame velocity at the current heading (None without a pose)."""
        pose = self._pose
        if pose is None:
            return None
        if self.config.kinematics == "omni":
            vx_b, vy_b = world_to_body(vx_w, vy_w, pose.theta)
            return Twist(vx_b, vy_b, wz)
        return unicycle_tracking(vx_w, vy_w, pose.theta, self.config.heading_gain)

    def drive_world(self, vx_w: float, vy_w: float, wz: float = 0.0) -> Twist:
        """Command a world-frame planar velocity (m/s) using the latest heading; returns the body twist sent.

        Omni: the velocity is rotated into the body frame and `wz` is passed through. Differential: unicycle
        tracking (turn towards the velocity, forward speed scaled by cos of the heading error); `wz` ignored.
        """
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in (vx_w, vy_w, wz)):
            self.stop("rejected command")
            raise CommandError(f"world velocity must be finite numbers, got ({vx_w!r}, {vy_w!r}, {wz!r})")
        twist = self.body_twist_for_world(vx_w, vy_w, wz)
        if twist is None or self.pose_stale:
            self.stop("stale pose")
            return ZERO_TWIST
        return self.drive(*twist)

    def stop(self, reason: str = "stop") -> None:
        """Publish a zero twist now."""
        self._publish(ZERO_TWIST)
        self.stop_reason = reason
        self.zero_count += 1

    def reset_odometry(self, x: float = 0.0, y: float = 0.0, theta: float = 0.0) -> None:
        """Set the board's odometry pose (MBOT_ODOMETRY_RESET)."""
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in (x, y, theta)):
            raise CommandError(f"odometry reset must be finite numbers, got ({x!r}, {y!r}, {theta!r})")
        msg = pose2D_t()
        msg.utime, msg.x, msg.y, msg.theta = now_utime(), float(x), float(y), float(theta)
        self.adapter.publish(MBOT_ODOMETRY_RESET, msg)

    def _publish(self, twist: Twist) -> None:
        msg = twist2D_t()
        msg.utime = now_utime()
        msg.vx, msg.vy, msg.wz = twist
        self.adapter.publish(self.config.command_channel, msg)
        self.last_command = twist
        self.last_command_time = self._clock()

    def diagnostics(self) -> dict[str, object]:
        """A status snapshot: pose age and rate, last command, last stop reason, channel stats."""
        pose = self.adapter.stats(self.config.pose_channel)
        return {
            "pose_channel": self.config.pose_channel,
            "pose_age_s": self.pose_age,
            "pose_rate_hz": pose.rate_hz,
            "pose_undecodable": pose.undecodable,
            "pose_msg_age_s": pose.msg_age_s,
            "last_command": tuple(self.last_command),
            "stop_reason": self.stop_reason,
            "zero_count": self.zero_count,
            "channels": {st.channel: st._asdict() for st in self.adapter.all_stats()},
        }

    # ---- background tasks ----------------------------------------------------------------------------------
    def check_deadman(self) -> str | None:
        """Zero a moving robot if its pose is stale or commands stopped coming; returns the reason or None."""
        if self.last_command == ZERO_TWIST:
            return None
        reason = None
        if self.pose_stale:
            reason = "stale pose"
        elif (
            self.config.command_timeout_s is not None
            and self._clock() - self.last_command_time > self.config.command_timeout_s
        ):
            reason = "command timeout"
        if reason is not None:
            log.warning("deadman: %s, sending zero twist", reason)
            self.stop(reason)
        return reason

    def deadman_delay(self) -> float:
        """s until the deadman needs to look again: when a moving robot's pose or command would go stale, at
        least `deadman_period_s` and at most `DEADMAN_MAX_SLEEP` (a command may start the robot meanwhile). At
        20 commands a second the check runs about 10 times a second, not once per period."""
        c, now = self.config, self._clock()
        due = DEADMAN_MAX_SLEEP
        if self.last_command != ZERO_TWIST:
            if c.stale_pose_s is not None:
                due = min(due, c.stale_pose_s - self.pose_age)
            if c.command_timeout_s is not None:
                due = min(due, self.last_command_time + c.command_timeout_s - now)
        return max(c.deadman_period_s, due)

    async def _deadman_loop(self) -> None:
        while True:
            try:
                self.check_deadman()
            except Exception:  # publishing failed: keep trying, never let the deadman die
                log.exception("deadman check failed")
            await asyncio.sleep(self.deadman_delay())

    async def _heartbeat_loop(self) -> None:
        period = 1.0 / self.config.heartbeat_hz
        loop = asyncio.get_running_loop()
        msg = timestamp_t()
        due = loop.time()
        while True:
            msg.utime = now_utime()
            try:
                self.adapter.publish(self.config.heartbeat_channel, msg)
            except Exception:
                log.exception("heartbeat publish failed")
            # Absolute deadlines keep the rate under load; after a long stall, restart from now (no burst).
            due += period
            now = loop.time()
            if due < now - period:
                due = now
            await asyncio.sleep(max(0.0, due - now))
