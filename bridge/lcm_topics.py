"""Expose an MBot's LCM channels as bridge topics (what `steinswarm bridge serve --lcm URL` runs).

Readable channels are decoded with the `mbot_lcm_msgs` types and published to subscribers as maps (numeric
arrays as numpy arrays, nested structs as maps); command channels are writable topics, commanding, so they
need the token when the server has one. Velocity commands are range-checked, and because the MBot board
latches the last MBOT_VEL_CMD forever, a deadman sends a zero twist when no command arrived for
`cmd_timeout` seconds and when the bridge stops. The types module is imported lazily (`hw.mbot_lcm_msgs` by
default) and can be injected."""

from __future__ import annotations

import asyncio
import importlib
import logging
import math
import time
from dataclasses import dataclass
from types import ModuleType
from typing import Any

import numpy as np

from bridge import protocol as p
from bridge.server import BridgeServer

log = logging.getLogger("bridge.lcm")

# channel -> (LCM type, writable). Writable channels are the ones that command the board.
CHANNELS: dict[str, tuple[str, bool]] = {
    "MBOT_VEL_CMD": ("twist2D_t", True),
    "MBOT_ODOMETRY_RESET": ("pose2D_t", True),
    "MBOT_ODOMETRY": ("pose2D_t", False),
    "MBOT_VEL": ("twist2D_t", False),
    "SLAM_POSE": ("pose2D_t", False),
    "MBOT_TIMESYNC": ("timestamp_t", False),
    "MBOT_MOTOR_VEL": ("mbot_motor_vel_t", False),
    "MBOT_MOTOR_PWM": ("mbot_motor_pwm_t", False),
    "MBOT_ENCODERS": ("mbot_encoders_t", False),
    "MBOT_IMU": ("mbot_imu_t", False),
    "LIDAR": ("lidar_t", False),
}

_DTYPES = {
    "float": "<f4",
    "double": "<f8",
    "int8_t": "|i1",
    "int16_t": "<i2",
    "int32_t": "<i4",
    "int64_t": "<i8",
    "byte": "|u1",
    "boolean": "|b1",
}

TWIST_SCHEMA = p.Schema({"vx": float, "vy": float, "wz": float}, {"utime": int})
POSE_SCHEMA = p.Schema({"x": float, "y": float, "theta": float}, {"utime": int})


def lcm_to_dict(msg: Any) -> dict[str, Any]:
    """An lcm-gen message as a map: numeric arrays become numpy arrays, nested structs maps."""
    out: dict[str, Any] = {}
    for name, typename, dims in zip(msg.__slots__, msg.__typenames__, msg.__dimensions__, strict=True):
        value = getattr(msg, name)
        if dims is None:
            out[name] = lcm_to_dict(value) if hasattr(value, "__slots__") else value
        elif typename in _DTYPES:
            out[name] = np.asarray(value, dtype=_DTYPES[typename])
        else:
            out[name] = [lcm_to_dict(v) for v in value]
    return out


@dataclass
class Limits:
    """Largest velocity command the bridge forwards (MBot teleop's own ceilings by default)."""

    max_speed: float = 1.0  # m/s, per axis
    max_turn: float = 5.0  # rad/s


class LcmTopics:
    """LCM <-> bridge: subscribes the readable channels, forwards writes of the writable ones."""

    def __init__(
        self,
        server: BridgeServer,
        lc: Any,
        types: ModuleType | str = "hw.mbot_lcm_msgs",
        *,
        channels: dict[str, tuple[str, bool]] | None = None,
        limits: Limits | None = None,
        cmd_timeout: float = 0.5,
    ) -> None:
        self.server, self.lc = server, lc
        self.types = importlib.import_module(types) if isinstance(types, str) else types
        self.limits = limits or Limits()
        self.cmd_timeout = cmd_timeout
        self._deadman: asyncio.TimerHandle | None = None
        self._moving = False
        self._subscriptions = []
        self.channels: dict[str, tuple[str, bool]] = {}
        for channel, (typename, writable) in (channels or CHANNELS).items():
            cls = self._type(typename)
            if cls is None:
                log.warning("no LCM type %s in %s: channel %s not exposed", typename, self.types.__name__, channel)
                continue
            self.channels[channel] = (typename, writable)
            kind = f"mbot_lcm_msgs/{typename}"
            if writable:
                schema = TWIST_SCHEMA if typename == "twist2D_t" else POSE_SCHEMA
                handler = self._writer(channel, cls)
                description = f"LCM channel {channel} (commanding)"
                server.add_topic(channel, kind, writable=True, handler=handler, schema=schema, description=description)
            else:
                server.add_topic(channel, kind, description=f"LCM channel {channel}")
            # Writable channels are readable too: subscribers see every command on the bus, whoever sent it.
            self._subscriptions.append(lc.subscribe(channel, self._reader(channel, cls)))

    def _type(self, name: str) -> type | None:
        cls = getattr(self.types, name, None)
        if cls is None:
            try:
                cls = getattr(importlib.import_module(f"{self.types.__name__}.{name}"), name)
            except (ImportError, AttributeError):
                return None
        return cls

    def _reader(self, channel: str, cls: type):
        def on_message(_channel: str, data: bytes) -> None:
            try:
                msg = cls.decode(data)
            except Exception as exc:  # a foreign or corrupt message on our channel
                log.warning("cannot decode %s as %s: %s", channel, cls.__name__, exc)
                return
            self.server.publish(channel, lcm_to_dict(msg))

        return on_message

    def _writer(self, channel: str, cls: type):
        def on_publish(msg: dict[str, Any]) -> str | None:
            note = None
            if cls.__name__ == "twist2D_t":
                msg, note = self._clamp_twist(msg, channel)
            out = cls()
            for key, value in msg.items():
                setattr(out, key, value)
            out.utime = msg.get("utime", time.time_ns() // 1000)
            self.lc.publish(channel, out.encode())
            if channel == "MBOT_VEL_CMD":
                self._arm_deadman(cls, moving=any(msg[k] != 0.0 for k in ("vx", "vy", "wz")))
            if note is not None:
                log.warning("%s", note)
            return note  # the session answers the publisher with this warning instead of "ok"

        return on_publish

    def _clamp_twist(self, msg: dict[str, Any], channel: str) -> tuple[dict[str, Any], str | None]:
        """The twist with each component clamped to its limit (a robot told to go too fast goes at the limit, not
        on with its previous command), and a note saying what was clamped (None when nothing was)."""
        out, clamped = dict(msg), []
        for key, limit, unit in (
            ("vx", self.limits.max_speed, "m/s"),
            ("vy", self.limits.max_speed, "m/s"),
            ("wz", self.limits.max_turn, "rad/s"),
        ):
            if abs(msg[key]) > limit:
                out[key] = math.copysign(limit, msg[key])
                clamped.append(f"{key} {msg[key]:g} {unit} clamped to {out[key]:g} {unit} (the limit)")
        return out, (f"msg for {channel}: {'; '.join(clamped)}" if clamped else None)

    def _arm_deadman(self, cls: type, moving: bool) -> None:
        if self._deadman is not None:
            self._deadman.cancel()
            self._deadman = None
        self._moving = moving
        if moving:
            loop = asyncio.get_running_loop()
            self._deadman = loop.call_later(self.cmd_timeout, self._stop_robot, "command timeout")

    def _stop_robot(self, why: str) -> None:
        cls = self._type("twist2D_t")
        if cls is None or "MBOT_VEL_CMD" not in self.channels:
            return
        log.warning("sending zero twist on MBOT_VEL_CMD: %s", why)
        zero = cls()
        zero.utime = time.time_ns() // 1000
        self.lc.publish("MBOT_VEL_CMD", zero.encode())
        self._moving = False
        self._deadman = None

    def attach(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        """Handle LCM traffic on the event loop (the only thread that calls `lc.handle`)."""
        loop = loop or asyncio.get_running_loop()
        loop.add_reader(self.lc.fileno(), self.lc.handle)

    def close(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        """Stop handling LCM; a robot that was moving gets a zero twist."""
        if self._deadman is not None:
            self._deadman.cancel()
        if self._moving:
            self._stop_robot("bridge shutting down")
        loop = loop or asyncio.get_running_loop()
        loop.remove_reader(self.lc.fileno())
        for sub in self._subscriptions:
            self.lc.unsubscribe(sub)
        self._subscriptions.clear()
