"""The watchdog for a dead agent: zero `MBOT_VEL_CMD` when the agent's heartbeat stops.

The board latches the last command, so an agent killed with SIGKILL would leave its robot driving. This
watchdog runs as its own small process (`steinswarm watchdog`) next to the agent, listens to the agent's
heartbeat (`STEINSWARM_HEARTBEAT`, timestamp_t, sent by `MBotInterface`) and publishes a zero twist when no
heartbeat arrived for `timeout_s` (default 0.5 s). It arms at the first heartbeat and re-arms when heartbeats
come back, so it never fights a teleop session that runs without an agent.

`WatchdogCore` is the pure state machine; `run_watchdog` is the thin LCM/asyncio shell around it.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

from hw.channels import MBOT_VEL_CMD, STEINSWARM_HEARTBEAT
from hw.errors import ConfigError
from hw.lcm_adapter import LcmAdapter
from hw.mbot_lcm_msgs import timestamp_t, twist2D_t

log = logging.getLogger(__name__)


@dataclass
class WatchdogCore:
    """Heartbeat timeout state machine: `heartbeat(now)` on each beat, `poll(now)` says when to send zero."""

    timeout_s: float = 0.5
    zero_repeats: int = 3  # zero twists sent per trip, one per poll (UDP can drop one)
    last_beat: float = -math.inf
    armed: bool = False
    pending_zeros: int = 0
    trips: int = 0

    def __post_init__(self) -> None:
        if not (
            isinstance(self.timeout_s, int | float) and math.isfinite(self.timeout_s) and self.timeout_s > 0
        ):
            raise ConfigError(
                f"watchdog timeout must be a positive number of seconds, got {self.timeout_s!r}"
            )
        if not (isinstance(self.zero_repeats, int) and self.zero_repeats >= 1):
            raise ConfigError(f"zero_repeats must be an int >= 1, got {self.zero_repeats!r}")

    def heartbeat(self, now: float) -> None:
        self.last_beat = now
        self.armed = True
        self.pending_zeros = 0

    def poll(self, now: float) -> bool:
        """True when a zero twist should be published at this poll."""
        if self.armed and now - self.last_beat > self.timeout_s:
            self.armed = False
            self.trips += 1
            self.pending_zeros = self.zero_repeats
        if self.pending_zeros > 0:
            self.pending_zeros -= 1
            return True
        return False


async def run_watchdog(
    adapter: LcmAdapter,
    *,
    timeout_s: float = 0.5,
    heartbeat_channel: str = STEINSWARM_HEARTBEAT,
    command_channel: str = MBOT_VEL_CMD,
    poll_s: float | None = None,
    stop: asyncio.Event | None = None,
    on_trip: Callable[[int], None] | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> WatchdogCore:
    """Watch heartbeats until `stop` is set (or forever); returns the core with its trip count."""
    core = WatchdogCore(timeout_s=timeout_s)
    poll = poll_s if poll_s is not None else min(0.05, timeout_s / 5)
    stop = stop or asyncio.Event()
    sub = adapter.subscribe(heartbeat_channel, timestamp_t, lambda msg, ch: core.heartbeat(clock()))
    zero = twist2D_t()
    try:
        while not stop.is_set():
            trips_before = core.trips
            if core.poll(clock()):
                zero.utime = time.time_ns() // 1000
                adapter.publish(command_channel, zero)
                if core.trips != trips_before:
                    log.warning(
                        "no heartbeat on %s for %.3f s: zeroed %s",
                        heartbeat_channel,
                        timeout_s,
                        command_channel,
                    )
                    if on_trip is not None:
                        on_trip(core.trips)
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), timeout=poll)
    finally:
        sub.unsubscribe()
    return core
