"""The agent's exceptions: one base, `AgentError`, for everything this package raises on purpose."""

from __future__ import annotations

from steinswarm.errors import SteinswarmError


class AgentError(SteinswarmError):
    """Base of the agent's errors."""


class ConfigError(AgentError):
    """An agent config file or value is missing, malformed or out of range; the message names the key."""


class SummaryError(AgentError):
    """A belief summary from a neighbour is malformed (wrong keys, shapes, dtypes, NaNs); it is dropped."""
