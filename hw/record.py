"""Record a run's LCM traffic to an LCM log file (the format `lcm-logger` writes and `lcm-logplayer` plays).

The recorder subscribes raw bytes on a channel regex of an `LcmAdapter` and writes each message with
`lcm.EventLog`, so it records `memq://` buses too, which an external `lcm-logger` cannot see. On `udpm://` the
bundled `lcm-logger` does the same job from outside the process.
"""

from __future__ import annotations

import os
import time

from hw.errors import ConfigError
from hw.lcm_adapter import LcmAdapter, Subscription, lcm


class LcmRecorder:
    """Write every message matching `channels` on `adapter` to the LCM log at `path` until `close()`."""

    def __init__(
        self, adapter: LcmAdapter, path: str | os.PathLike[str], channels: str = ".*", overwrite: bool = False
    ) -> None:
        path = os.fspath(path)
        if os.path.exists(path) and not overwrite:
            raise ConfigError(f"log file {path!r} exists; pass overwrite=True to replace it")
        try:
            self._log: lcm.EventLog | None = lcm.EventLog(path, "w", overwrite=True)
        except (OSError, ValueError) as exc:
            raise ConfigError(f"cannot open lcm log {path!r} for writing: {exc}") from exc
        self.path = path
        self.events = 0
        self._sub: Subscription | None = adapter.subscribe_raw(channels, self._write)

    def _write(self, channel: str, data: bytes) -> None:
        if self._log is not None:
            self._log.write_event(time.time_ns() // 1000, channel, data)
            self.events += 1

    def close(self) -> None:
        """Stop recording and flush the file (idempotent)."""
        if self._sub is not None:
            self._sub.unsubscribe()
            self._sub = None
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> LcmRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
