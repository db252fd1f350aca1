"""Exceptions of the hardware layer: every error raised by `hw` derives from `HwError`."""

from __future__ import annotations

from steinswarm.errors import SteinswarmError


class HwError(SteinswarmError):
    """Base of every error raised by the hardware layer."""


class ConfigError(HwError, ValueError):
    """A configuration value is out of range or of the wrong kind."""


class CommandError(HwError, ValueError):
    """A velocity command was rejected (non-finite or wrong kind); a zero twist was sent instead."""


class PoseTimeout(HwError, TimeoutError):
    """No fresh pose arrived within the requested time."""


class AdapterClosed(HwError, RuntimeError):
    """The LCM adapter was used after `close()`."""
