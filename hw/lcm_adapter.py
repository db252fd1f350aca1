"""An asyncio adapter around one `lcm.LCM` instance: typed subscribe and publish, handled from the event loop.

The LCM instance is read from the event loop (`loop.add_reader(lc.fileno(), ...)`), so every callback runs on
the loop thread and only that thread is ever inside `handle`. The same adapter also works without a loop:
`drain()` handles whatever is pending, which is how the synchronously stepped simulator and tests use it. This
works for `memq://` too: its fileno is a pipe that becomes readable when a message is queued.

`memq://` buses are per LCM instance, so everything that must talk over one in-process bus has to share one
adapter: pass it around, or use `LcmAdapter.shared(url)`, which hands out one adapter per URL.

Diagnostics per channel: messages received, undecodable messages (skipped and counted, never raised), callback
errors (logged and counted, never kill the reader), receive rate over a sliding window, time since the last
message, and the age of the last message's `utime` against the wall clock.

This module must not know about robots, the agent or torch.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import deque
from collections.abc import Callable
from typing import Any, NamedTuple, Protocol, TypeVar

from hw.channels import MBOT_LCM_URL
from hw.errors import AdapterClosed, ConfigError
from hw.lcm_support import import_lcm

lcm = import_lcm()  # a missing system library is named here, in one line

log = logging.getLogger(__name__)
READ_BATCH = 64  # messages handled per wake-up of the event loop at most


class LcmMessage(Protocol):
    """What lcm-gen generates: `encode()` and a static `decode(bytes)`."""

    def encode(self) -> bytes: ...

    @staticmethod
    def decode(data: bytes) -> Any: ...


M = TypeVar("M")


class ChannelStats(NamedTuple):
    """A snapshot of one channel's traffic as seen by this adapter."""

    channel: str
    received: int  # messages delivered by LCM on this channel
    undecodable: int  # messages a typed subscriber could not decode (skipped)
    callback_errors: int  # exceptions raised by subscriber callbacks (logged, swallowed)
    published: int  # messages this adapter published on the channel
    rate_hz: float  # receive rate over the sliding window (0 with fewer than 2 messages in it)
    since_last_s: float  # seconds since the last message arrived (inf if none)
    msg_age_s: float  # wall clock now minus the last decoded message's utime (nan if none carried one)


class _Route:
    """One LCM subscription on a channel pattern, fanned out to typed handlers, with its statistics."""

    def __init__(self, pattern: str, window_s: float) -> None:
        self.pattern = pattern
        self.window_s = window_s
        self.lcm_sub: lcm.LCMSubscription | None = None
        self.handlers: list[Subscription] = []
        self.times: deque[float] = deque(maxlen=4096)
        self.received = 0
        self.undecodable = 0
        self.callback_errors = 0
        self.last_utime: int | None = None


class Subscription:
    """A typed (or raw) subscription; `unsubscribe()` stops delivery."""

    def __init__(
        self,
        adapter: LcmAdapter,
        route: _Route,
        msg_type: type | None,
        callback: Callable[..., None],
    ) -> None:
        self.adapter = adapter
        self.channel = route.pattern
        self.msg_type = msg_type
        self._route = route
        self._callback = callback
        self.active = True

    def unsubscribe(self) -> None:
        """Stop delivering to this callback (idempotent)."""
        if self.active:
            self.active = False
            self.adapter._remove(self)

    def _deliver(self, channel: str, data: bytes) -> None:
        route = self._route
        if self.msg_type is None:
            payload: Any = data
        else:
            try:
                payload = self.msg_type.decode(data)
            except Exception as exc:  # lcm-gen raises ValueError or struct.error on bad bytes
                route.undecodable += 1
                log.debug(
                    "undecodable message on %s: expected %s, %d bytes (%s)",
                    channel,
                    self.msg_type.__name__,
                    len(data),
                    exc,
                )
                return
            utime = getattr(payload, "utime", None)
            if isinstance(utime, int):
                route.last_utime = utime
        try:
            if self.msg_type is None:
                self._callback(channel, payload)
            else:
                self._callback(payload, channel)
        except Exception:
            route.callback_errors += 1
            log.exception("subscriber callback on %s raised", channel)


class LcmAdapter:
    """One `lcm.LCM` instance for one URL, read from the asyncio event loop (or drained by hand).

    Use as `adapter = LcmAdapter("memq://")`, `adapter.subscribe(SLAM_POSE, pose2D_t, cb)`,
    `adapter.publish(MBOT_VEL_CMD, twist)`. Callbacks are `cb(msg, channel)` for typed subscriptions and
    `cb(channel, data)` for raw ones. `attach()` starts reading from the running loop (done automatically by
    `subscribe` when a loop is running); `drain()` handles pending messages synchronously.
    """

    _shared: dict[str, tuple[LcmAdapter, int]] = {}  # noqa: RUF012  (process-wide registry by design)

    def __init__(
        self,
        url: str = MBOT_LCM_URL,
        *,
        rate_window_s: float = 2.0,
        queue_capacity: int = 30,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not isinstance(url, str) or "://" not in url:
            raise ConfigError(f"lcm url must look like 'provider://...', got {url!r}")
        if not rate_window_s > 0:
            raise ConfigError(f"rate_window_s must be > 0, got {rate_window_s!r}")
        if not (isinstance(queue_capacity, int) and queue_capacity >= 1):
            raise ConfigError(f"queue_capacity must be an int >= 1, got {queue_capacity!r}")
        try:
            self._lc: lcm.LCM | None = lcm.LCM(url)
        except RuntimeError as exc:
            raise ConfigError(f"cannot open lcm url {url!r}: {exc}") from exc
        self.url = url
        self.rate_window_s = float(rate_window_s)
        self.queue_capacity = queue_capacity
        self._clock = clock
        self._routes: dict[str, _Route] = {}
        self._published: dict[str, int] = {}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._fd = self._lc.fileno()
        self._shared_key: str | None = None

    # ---- sharing -------------------------------------------------------------------------------------------
    @classmethod
    def shared(cls, url: str = MBOT_LCM_URL) -> LcmAdapter:
        """The process-wide adapter for `url` (created on first use); pair each call with `close()`."""
        entry = cls._shared.get(url)
        if entry is None:
            adapter = cls(url)
            adapter._shared_key = url
            cls._shared[url] = (adapter, 1)
            return adapter
        adapter, refs = entry
        cls._shared[url] = (adapter, refs + 1)
        return adapter

    # ---- event loop ----------------------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._lc is None

    @property
    def attached(self) -> bool:
        return self._loop is not None and not self._loop.is_closed()

    def attach(self, loop: asyncio.AbstractEventLoop | None = None) -> None:
        """Read this LCM instance from `loop` (default: the running loop). Idempotent for the same loop."""
        lc = self._require_open()
        loop = loop or asyncio.get_running_loop()
        if self._loop is loop:
            return
        self.detach()
        loop.add_reader(lc.fileno(), self._on_readable)
        self._loop = loop

    def detach(self) -> None:
        """Stop reading from the event loop (messages then wait for `drain()` or a later `attach()`)."""
        if self._loop is not None:
            if not self._loop.is_closed():
                with contextlib.suppress(Exception):
                    self._loop.remove_reader(self._fd)
            self._loop = None

    def _on_readable(self) -> None:
        # handle_timeout(0) rather than handle(): a spurious wake-up must never block the loop. Everything already
        # pending (a simulator tick publishes odometry and velocity together) in one wake-up, at most
        # READ_BATCH, so that a flood cannot starve the loop.
        for _ in range(READ_BATCH):
            if self._lc is None or self._lc.handle_timeout(0) <= 0:
                break

    def drain(self, max_messages: int = 100_000) -> int:
        """Handle every message already pending (synchronously, on the caller's thread); returns the count."""
        lc = self._require_open()
        handled = 0
        while handled < max_messages and lc.handle_timeout(0) > 0:
            handled += 1
        return handled

    # ---- subscribe / publish -------------------------------------------------------------------------------
    def subscribe(self, channel: str, msg_type: type[M], callback: Callable[[M, str], None]) -> Subscription:
        """Deliver each message on `channel` decoded as `msg_type` to `callback(msg, channel)`.

        `channel` is an LCM channel regex (usually just the name). Messages that do not decode (wrong type or
        corrupt) are skipped and counted in `stats(channel).undecodable`.
        """
        if not (isinstance(msg_type, type) and callable(getattr(msg_type, "decode", None))):
            raise ConfigError(f"msg_type must be an lcm-gen message class, got {msg_type!r}")
        return self._add(channel, msg_type, callback)

    def subscribe_raw(self, channel: str, callback: Callable[[str, bytes], None]) -> Subscription:
        """Deliver the raw bytes of each message on `channel` (a regex) to `callback(channel, data)`."""
        return self._add(channel, None, callback)

    def publish(self, channel: str, msg: LcmMessage | bytes) -> None:
        """Encode (if needed) and publish `msg` on `channel`. Never blocks on the network."""
        lc = self._require_open()
        if not isinstance(channel, str) or not channel:
            raise ConfigError(f"channel must be a non-empty string, got {channel!r}")
        if isinstance(msg, bytes | bytearray | memoryview):
            data = bytes(msg)
        elif callable(getattr(msg, "encode", None)):
            data = msg.encode()
        else:
            raise ConfigError(f"publish expects an lcm message or bytes, got {type(msg).__name__}")
        lc.publish(channel, data)
        self._published[channel] = self._published.get(channel, 0) + 1

    def _add(self, channel: str, msg_type: type | None, callback: Callable[..., None]) -> Subscription:
        lc = self._require_open()
        if not isinstance(channel, str) or not channel:
            raise ConfigError(f"channel must be a non-empty string, got {channel!r}")
        if not callable(callback):
            raise ConfigError(f"callback must be callable, got {callback!r}")
        route = self._routes.get(channel)
        if route is None:
            route = _Route(channel, self.rate_window_s)
            route.lcm_sub = lc.subscribe(channel, lambda ch, data, r=route: self._dispatch(r, ch, data))
            route.lcm_sub.set_queue_capacity(self.queue_capacity)
            self._routes[channel] = route
        sub = Subscription(self, route, msg_type, callback)
        route.handlers.append(sub)
        if self._loop is None:
            with contextlib.suppress(RuntimeError):  # no running loop: caller drains by hand
                self.attach()
        return sub

    def _remove(self, sub: Subscription) -> None:
        route = sub._route
        if sub in route.handlers:
            route.handlers.remove(sub)
        if not route.handlers and self._lc is not None and route.lcm_sub is not None:
            self._lc.unsubscribe(route.lcm_sub)
            route.lcm_sub = None
            self._routes.pop(route.pattern, None)

    def _dispatch(self, route: _Route, channel: str, data: bytes) -> None:
        route.received += 1
        route.times.append(self._clock())
        for sub in list(route.handlers):
            if sub.active:
                sub._deliver(channel, data)

    # ---- diagnostics ---------------------------------------------------------------------------------------
    def stats(self, channel: str) -> ChannelStats:
        """Traffic statistics for a subscribed channel pattern (zeros if never subscribed)."""
        route = self._routes.get(channel)
        published = self._published.get(channel, 0)
        if route is None:
            return ChannelStats(channel, 0, 0, 0, published, 0.0, float("inf"), float("nan"))
        now = self._clock()
        times = [t for t in route.times if t >= now - route.window_s]
        rate = (len(times) - 1) / (times[-1] - times[0]) if len(times) >= 2 and times[-1] > times[0] else 0.0
        since_last = now - route.times[-1] if route.times else float("inf")
        msg_age = time.time() - route.last_utime * 1e-6 if route.last_utime is not None else float("nan")
        return ChannelStats(
            channel,
            route.received,
            route.undecodable,
            route.callback_errors,
            published,
            rate,
            since_last,
            msg_age,
        )

    def all_stats(self) -> list[ChannelStats]:
        """Statistics of every subscribed channel pattern, sorted by name."""
        return [self.stats(name) for name in sorted(self._routes)]

    # ---- lifetime ------------------------------------------------------------------------------------------
    def close(self) -> None:
        """Detach and drop the LCM instance (for shared adapters: once the last user closed it)."""
        if self._lc is None:
            return
        if self._shared_key is not None:
            adapter, refs = self._shared.get(self._shared_key, (self, 1))
            if refs > 1:
                self._shared[self._shared_key] = (adapter, refs - 1)
                return
            self._shared.pop(self._shared_key, None)
        self.detach()
        for route in list(self._routes.values()):
            for sub in list(route.handlers):
                sub.active = False
            if route.lcm_sub is not None:
                self._lc.unsubscribe(route.lcm_sub)
        self._routes.clear()
        self._lc = None

    def __enter__(self) -> LcmAdapter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _require_open(self) -> lcm.LCM:
        if self._lc is None:
            raise AdapterClosed(f"lcm adapter for {self.url!r} is closed")
        return self._lc

    def __repr__(self) -> str:
        state = "closed" if self._lc is None else ("attached" if self.attached else "manual")
        return f"LcmAdapter({self.url!r}, {state})"
