"""The bridge's asyncio client: service calls with timeouts, subscriptions, publishing, automatic reconnect.

    async with BridgeClient("ws://robot2.local:9090", token="s3cret") as client:
        info = await client.call("info")
        sub = await client.subscribe("belief", throttle_rate=100)
        async for msg in sub:
            ...

It only moves bytes: the pure `bridge.session.ClientSession` numbers requests, tracks their deadlines and
classifies what arrives; frames are built and checked by `bridge.protocol`. When a connection drops, pending
requests fail with `ConnectionLost`, and a background task reconnects with jittered exponential backoff
(never a tight loop, also after an established connection closes), authenticates again, re-subscribes every
live subscription and calls `on_reconnect`. A wrong token stops reconnecting: it would never succeed."""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import logging
import math
import random
from collections import deque
from collections.abc import Awaitable, Callable
from typing import Any

from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from bridge import protocol as p

# Re-exported: every bridge error lives in bridge.errors.
from bridge.errors import ConnectionLost as ConnectionLost
from bridge.errors import RequestRefused as RequestRefused
from bridge.errors import RequestTimeout as RequestTimeout
from bridge.errors import ServiceFailed as ServiceFailed
from bridge.session import ClientSession

log = logging.getLogger("bridge.client")

_TIMED_OUT = object()  # what the request timer resolves an overdue request's future with

# Seconds the background reader keeps reading after something that may bring frames nobody asked for (a timed-out
# request, a publish without wait, an unsubscribe), when the client has no request_timeout to go by.
STRAY_WINDOW = 5.0


def normalize_url(url: str) -> str:
    """`host:port`, `host` or a full `ws://` URL -> a ws:// URL (port 9090 by default)."""
    if "://" not in url:
        url = f"ws://{url}"
    scheme, rest = url.split("://", 1)
    hostport = rest.split("/", 1)[0]
    if ":" not in hostport.rsplit("]", 1)[-1]:
        url = f"{scheme}://{hostport}:9090" + rest[len(hostport) :]
    return url


class Subscription:
    """Messages of one topic: iterate with `async for`, or pass `callback=` to `subscribe`.

    Holds at most `queue_length` undelivered messages locally, dropping the oldest, like the server does.
    """

    def __init__(self, client: BridgeClient, topic: str, throttle_rate: float, queue_length: int, callback):
        self.client, self.topic = client, topic
        self.throttle_rate, self.queue_length = throttle_rate, queue_length
        self.callback = callback
        self.received = 0
        self.dropped = 0
        self._queue: deque[Any] = deque(maxlen=queue_length)
        self._ready = asyncio.Event()
        self._closed = False

    def _deliver(self, msg: Any) -> None:
        self.received += 1
        if self.callback is not None:
            try:
                result = self.callback(msg)
                if inspect.isawaitable(result):
                    self.client._spawn(result)
            except Exception:
                log.exception("callback of subscription %r failed", self.topic)
            return
        if len(self._queue) == self._queue.maxlen:
            self.dropped += 1
        self._queue.append(msg)
        self._ready.set()

    def __aiter__(self) -> Subscription:
        return self

    async def __anext__(self) -> Any:
        while not self._queue:
            if self._closed:
                raise StopAsyncIteration
            self._ready.clear()
            await self._ready.wait()
        return self._queue.popleft()

    async def get(self, timeout: float | None = None) -> Any:
        """The next message; RequestTimeout after `timeout` s, StopAsyncIteration once closed."""
        try:
            return await asyncio.wait_for(self.__anext__(), timeout)
        except TimeoutError:
            raise RequestTimeout(f"no message on {self.topic!r} within {timeout} s") from None

    async def close(self) -> None:
        """Unsubscribe (best effort when disconnected) and end iteration."""
        if self._closed:
            return
        self._closed = True
        self._ready.set()
        self.client._subs.pop(self.topic, None)
        self.client._expect_strays()  # publishes already on the way
        if self.client.connected:
            with contextlib.suppress(p.BridgeError):
                await self.client._request(p.to_frame(p.Unsubscribe(self.topic)))


class BridgeClient:
    """A connection to one bridge server, kept alive across drops.

    token: sent in `auth` right after every (re)connect.
    request_timeout: default seconds to wait for any reply.
    reconnect: reconnect automatically after a drop (backoff from `backoff_initial` doubling to `backoff_max`,
        each delay scaled by a random factor in [0.5, 1]).
    on_reconnect: called (sync or async) after each successful reconnect and re-subscription.
    """

    def __init__(
        self,
        url: str,
        *,
        token: str | None = None,
        request_timeout: float = 5.0,
        reconnect: bool = True,
        backoff_initial: float = 0.5,
        backoff_max: float = 10.0,
        on_reconnect: Callable[[], Any | Awaitable[Any]] | None = None,
        max_size: int = 1 << 20,
        ping_interval: float | None = 20.0,
        ping_timeout: float | None = 20.0,
        open_timeout: float = 5.0,
    ) -> None:
        if backoff_initial <= 0 or backoff_max < backoff_initial:
            raise p.UsageError("backoff needs 0 < backoff_initial <= backoff_max")
        self.url = normalize_url(url)
        self.token = token
        self.request_timeout = request_timeout
        self.reconnect = reconnect
        self.backoff_initial, self.backoff_max = backoff_initial, backoff_max
        self.on_reconnect = on_reconnect
        self.on_status: Callable[[p.Status], Any] | None = None
        self._ws_options = {
            "max_size": max_size,
            "compression": None,
            "ping_interval": ping_interval,
            "ping_timeout": ping_timeout,
            "open_timeout": open_timeout,
        }
        self._ws: ClientConnection | None = None
        self._proto = ClientSession()  # request ids, deadlines, what each frame is: no I/O
        self._table = self._proto.requests  # the outstanding requests (len() of it is what tests look at)
        self._timer: asyncio.TimerHandle | None = None  # the one timer behind every request's timeout
        self._timer_at = math.inf
        self._blocked: dict[int, asyncio.Task] = {}  # requests whose task is inside send or recv, by id
        self._reader: asyncio.Task | None = None  # the task inside ws.recv() (a caller or the background reader)
        self._wake_reader = asyncio.Event()
        self._link_down = False  # the current connection closed: the background reader must notice
        self._strays_until = 0.0  # loop time until which unrequested frames may arrive (see _expect_strays)
        self._subs: dict[str, Subscription] = {}
        self._runner: asyncio.Task | None = None
        self._tasks: set[asyncio.Task] = set()
        self._connected = asyncio.Event()
        self._closing = False
        self.reconnects = 0  # successful reconnects
        self.attempts = 0  # reconnect attempts, successful or not
        self.close_code: int | None = None
        self.dropped_at: float | None = None  # loop time the last connection was found closed (None while up)

    # -- lifecycle ---------------------------------------------------------------------------------

    async def connect(self) -> None:
        """Open the first connection (ConnectionLost if it fails), then keep it up in the background."""
        if self._runner is not None:
            raise p.UsageError("client already connected")
        ws = await self._open()
        self._runner = asyncio.create_task(self._run(ws), name=f"bridge-client-{self.url}")
        try:
            await self._after_open(ws)
        except BaseException:
            await self.close()
            raise

    async def close(self) -> None:
        """Close the connection and stop reconnecting."""
        self._closing = True
        for sub in list(self._subs.values()):
            sub._closed = True
            sub._ready.set()
        ws = self._ws
        if ws is not None:
            await ws.close()
            self.close_code = ws.close_code  # the background reader may not have noticed the close yet
        if self._runner is not None:
            self._runner.cancel()
            await asyncio.gather(self._runner, return_exceptions=True)
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        if self._timer is not None:
            self._timer.cancel()
            self._timer, self._timer_at = None, math.inf

    async def __aenter__(self) -> BridgeClient:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    async def wait_connected(self, timeout: float | None = None) -> None:
        """Wait until the connection is up (after a drop, until the reconnect succeeded)."""
        try:
            await asyncio.wait_for(self._connected.wait(), timeout)
        except TimeoutError:
            raise ConnectionLost(f"not connected to {self.url} within {timeout} s") from None

    # -- API ---------------------------------------------------------------------------------------

    async def call(self, service: str, args: dict[str, Any] | None = None, timeout: float | None = None) -> Any:
        """Call a service, return its `values`; ServiceFailed on `result: false`, RequestRefused on errors."""
        frame = {"op": "call_service", "service": service, "args": dict(args or {})}
        reply = await self._request(frame, timeout)
        if not isinstance(reply, p.ServiceResponse):
            raise RequestRefused(f"expected a service_response from {service!r}, got {reply!r}")
        if not reply.result:
            error = reply.values.get("error") if isinstance(reply.values, dict) else reply.values
            raise ServiceFailed(f"service {service!r} failed: {error}", reply.values)
        return reply.values

    async def subscribe(
        self,
        topic: str,
        throttle_rate: float = 0,
        queue_length: int = 1,
        callback: Callable[[Any], Any] | None = None,
        timeout: float | None = None,
    ) -> Subscription:
        """Subscribe to a topic; the server confirms it (RequestRefused for unknown topics or missing auth).

        throttle_rate: at least this many ms between two messages;
        queue_length: how many of the newest messages each side keeps.
        """
        if topic in self._subs:
            raise p.UsageError(f"already subscribed to {topic!r}; close that subscription first")
        sub = Subscription(self, topic, throttle_rate, queue_length, callback)
        await self._request(p.to_frame(p.Subscribe(topic, throttle_rate, queue_length)), timeout)
        self._subs[topic] = sub
        self._wake_reader.set()  # publishes arrive unasked from now on
        return sub

    async def resubscribe(self, topic: str, throttle_rate: float, timeout: float | None = None) -> None:
        """Change the throttle rate (ms) of a subscription in place: the server replaces its parameters and keeps
        what is queued, the callback stays. The new rate holds across reconnects even if this request fails."""
        sub = self._subs.get(topic)
        if sub is None:
            raise p.UsageError(f"not subscribed to {topic!r}; subscribe first")
        sub.throttle_rate = throttle_rate
        await self._request(p.to_frame(p.Subscribe(topic, throttle_rate, sub.queue_length)), timeout)

    async def publish(self, topic: str, msg: Any, *, wait: bool = True, timeout: float | None = None) -> str | None:
        """Publish to a writable topic; with wait=True, await the server's acknowledgement (or its error) and
        return its warning, if it published with one (e.g. a velocity clamped to the robot's limit), else None."""
        if wait:
            reply = await self._request(p.to_frame(p.Publish(topic, msg)), timeout)
            if isinstance(reply, p.Status) and reply.level == "warning":
                return reply.msg
            return None
        else:
            await self._send(p.encode(p.to_frame(p.Publish(topic, msg))))
            self._expect_strays()  # a refusal comes back as a status without id

    # -- internals ---------------------------------------------------------------------------------

    async def _open(self) -> ClientConnection:
        try:
            return await connect(self.url, **self._ws_options)
        except (OSError, TimeoutError, InvalidHandshake, InvalidURI) as exc:
            raise ConnectionLost(f"cannot connect to {self.url}: {exc}") from exc

    async def _after_open(self, ws: ClientConnection) -> None:
        """Authenticate and re-subscribe on a fresh connection, then mark it usable."""
        self._ws = ws
        if self.token is not None:
            await self._request(p.to_frame(p.Auth(self.token)), ready=False)
        for sub in list(self._subs.values()):
            try:
                frame = p.to_frame(p.Subscribe(sub.topic, sub.throttle_rate, sub.queue_length))
                await self._request(frame, ready=False)
            except RequestRefused as exc:
                log.warning("re-subscribing to %r failed: %s", sub.topic, exc)
        self.dropped_at = None
        self._connected.set()

    async def _run(self, ws: ClientConnection) -> None:
        """Read frames; after a drop, reconnect with jittered exponential backoff until closed."""
        await self._read(ws)
        self._dropped(ws)
        attempt = 0
        while self.reconnect and not self._closing and self.close_code != p.CLOSE_AUTH_FAILED:
            # Sleep before every attempt, also right after an established connection closed: a server that
            # accepts and drops at once must not be hammered.
            delay = min(self.backoff_max, self.backoff_initial * 2**attempt) * random.uniform(0.5, 1.0)
            attempt += 1
            self.attempts += 1
            log.info("reconnecting to %s in %.2f s (attempt %d)", self.url, delay, attempt)
            await asyncio.sleep(delay)
            try:
                ws = await self._open()
            except ConnectionLost as exc:
                log.debug("reconnect attempt %d failed: %s", attempt, exc)
                continue
            reader = asyncio.create_task(self._read(ws))
            try:
                await self._after_open(ws)
            except p.BridgeError as exc:
                log.warning("reconnected to %s but setup failed: %s", self.url, exc)
                await ws.close()
            else:
                attempt = 0
                self.reconnects += 1
                log.info("reconnected to %s", self.url)
                if self.on_reconnect is not None:
                    try:
                        result = self.on_reconnect()
                        if inspect.isawaitable(result):
                            self._spawn(result)
                    except Exception:
                        log.exception("on_reconnect callback failed")
            await reader
            self._dropped(ws)

    def _dropped(self, ws: ClientConnection) -> None:
        """Bookkeeping after a connection closed: nothing may keep waiting on it."""
        self.dropped_at = asyncio.get_running_loop().time()
        self._connected.clear()
        self._ws = None
        self.close_code = ws.close_code
        for waiter in self._proto.lost():
            if not waiter.done():
                waiter.set_exception(ConnectionLost(f"connection to {self.url} lost ({ws.close_code})"))
        if self.close_code == p.CLOSE_AUTH_FAILED:
            log.error("auth refused by %s: not reconnecting", self.url)

    def _reading_needed(self) -> bool:
        """Whether frames may arrive that no waiting caller will read: then the background reader reads."""
        return bool(
            self._subs
            or self._link_down
            or self._proto.outstanding
            or (self._strays_until and asyncio.get_running_loop().time() < self._strays_until)
        )

    async def _read_one(self, ws: ClientConnection, task: asyncio.Task | None) -> None:
        """Read and dispatch one frame as the connection's reader (`_reader`: one task inside recv at a time)."""
        self._reader = task
        try:
            data = await ws.recv()
        finally:
            self._reader = None
        self._dispatch(data)

    async def _read(self, ws: ClientConnection) -> None:
        """The background reader: reads and dispatches frames whenever `_reading_needed` and no caller reads.

        With no subscription and no request outstanding nothing can arrive, so it waits (woken when that
        changes, or when the connection closes) and leaves `recv` to the next caller: a caller reading its
        own reply is woken straight from the socket, one event-loop step sooner than through this task."""
        wake = self._wake_reader
        task = asyncio.current_task()
        self._link_down = False

        def down(_: asyncio.Future) -> None:
            self._link_down = True
            wake.set()

        closed = asyncio.ensure_future(ws.wait_closed())
        closed.add_done_callback(down)
        try:
            while True:
                if self._reader is not None or not self._reading_needed():
                    wake.clear()
                    await wake.wait()
                    continue
                await self._read_one(ws, task)
        except ConnectionClosed:
            pass
        finally:
            closed.remove_done_callback(down)
            closed.cancel()

    def _dispatch(self, data: bytes | str) -> None:
        try:
            kind, reply, waiter = self._proto.receive(data)
        except p.ProtocolError as exc:
            log.warning("invalid frame from %s: %s", self.url, exc)
            return
        if kind == "publish":
            sub = self._subs.get(reply.topic)
            if sub is not None:
                sub._deliver(reply.msg)
            return
        if kind == "reply":
            if not waiter.done():
                waiter.set_result(reply)
            return
        if isinstance(reply, p.Status):
            log.log(
                logging.WARNING if reply.level != "info" else logging.INFO,
                "status from server: %s",
                reply.msg,
            )
            if self.on_status is not None:
                self.on_status(reply)

    async def _request(self, frame: dict[str, Any], timeout: float | None = None, ready: bool = True) -> p.Reply:
        """Send a request frame with a fresh id, await the reply echoing it; status errors raise RequestRefused.

        Timeouts come from one timer for all requests (`_expire`), not from `asyncio.timeout` per call: arming
        and cancelling a timer for every request was the client's largest cost after encoding. The timer
        resolves an overdue request's future with `_TIMED_OUT`, or cancels its task when the request is still
        stuck in `send` (the peer stopped reading and the buffers are full)."""
        if (ready and not self._connected.is_set()) or self._ws is None:
            raise ConnectionLost(f"not connected to {self.url}")
        loop = asyncio.get_running_loop()
        future = loop.create_future()
        timeout = self.request_timeout if timeout is None else timeout
        deadline = math.inf if timeout is None else loop.time() + timeout
        rid, data = self._proto.request(frame, future, deadline)
        if deadline < self._timer_at:
            self._arm(loop, deadline)
        ws = self._ws
        try:
            task = asyncio.current_task()
            self._blocked[rid] = task
            try:
                await ws.send(data)
                # Read our own reply when nobody else is reading (see `_read`); otherwise the reader wakes us.
                while self._reader is None and not future.done():
                    await self._read_one(ws, task)
            except asyncio.CancelledError:
                # `_expire` took this request out of `_blocked` when it cancelled it; any other cancel is the caller's.
                if rid not in self._blocked and task.uncancel() == 0:
                    raise RequestTimeout(f"no reply to {frame['op']} within {timeout} s") from None
                raise
            except ConnectionClosed as exc:
                raise ConnectionLost(f"connection to {self.url} lost: {exc}") from exc
            finally:
                self._blocked.pop(rid, None)
            reply = await future
        finally:
            self._proto.cancel(rid)
            if self._reader is None and self._reading_needed():
                self._wake_reader.set()
        if reply is _TIMED_OUT:
            raise RequestTimeout(f"no reply to {frame['op']} within {timeout} s")
        if isinstance(reply, p.Status) and reply.level == "error":
            raise RequestRefused(reply.msg)
        return reply

    def _arm(self, loop: asyncio.AbstractEventLoop, deadline: float) -> None:
        """(Re)arm the one request timer for `deadline`."""
        if self._timer is not None:
            self._timer.cancel()
        self._timer_at = deadline
        self._timer = loop.call_at(deadline, self._expire, loop, deadline)

    def _expire(self, loop: asyncio.AbstractEventLoop, deadline: float) -> None:
        """Fail every overdue request, then re-arm for the next deadline (if any request is still pending)."""
        self._timer, self._timer_at = None, math.inf
        now = max(loop.time(), deadline)
        for rid, _, waiter in self._proto.expire(now):
            if not waiter.done():
                waiter.set_result(_TIMED_OUT)
            task = self._blocked.pop(rid, None)
            if task is not None:
                task.cancel()
            self._expect_strays(now)  # its late reply may still come
        deadline = self._proto.next_deadline()
        if deadline is not None:
            self._arm(loop, deadline)

    def _expect_strays(self, now: float | None = None) -> None:
        """Frames that no caller waits for may arrive for a while: keep the background reader reading."""
        now = asyncio.get_running_loop().time() if now is None else now
        window = self.request_timeout if self.request_timeout else STRAY_WINDOW
        self._strays_until = max(self._strays_until, now + window)
        self._wake_reader.set()

    async def _send(self, data: bytes) -> None:
        ws = self._ws
        if ws is None:
            raise ConnectionLost(f"not connected to {self.url}")
        try:
            await ws.send(data)
        except ConnectionClosed as exc:
            raise ConnectionLost(f"connection to {self.url} lost: {exc}") from exc

    def _spawn(self, coro: Awaitable[Any]) -> None:
        task = asyncio.ensure_future(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)
