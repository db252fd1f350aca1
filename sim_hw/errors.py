"""Exceptions of the simulated MBot: every error raised by `sim_hw` derives from `SimHwError`."""

from __future__ import annotations

from steinswarm.errors import SteinswarmError


class SimHwError(SteinswarmError):
    """Base of every error raised by the simulator."""


class SimConfigError(SimHwError, ValueError):
    """A simulator configuration value is out of range or of the wrong kind."""


class SceneError(SimHwError, ValueError):
    """A scene file is missing, malformed, or has a value of the wrong kind (`sim_hw.scene`)."""
