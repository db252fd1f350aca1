"""The bridge's asyncio websocket server: topics, services, auth and bounded per-client queues.

It only moves bytes: every frame is decoded and validated by `bridge.protocol`, every reply is encoded
there. Each connection has one reader (this module's handler) and one writer task, the only code that sends
on the socket. Subscriptions are per-client, per-topic deques that keep the newest `queue_length` frames,
so a client that never reads costs at most its queues plus websockets' bounded write buffer; control
replies are bounded too, because the reader stops reading while they pile up.

    server = BridgeServer("127.0.0.1", 9090, token="s3cret", info={"robot_id": 2})
    server.add_topic("belief", "steinswarm/Belief")
    server.add_service("goal", set_goal, commanding=True, args=Schema({"x": float, "y": float}))
    await server.start()
    server.publish("belief", {"seq": 1, "particles": np.zeros((50, 11, 2), np.float32)})

`publish` must be called from the event loop's thread; it never blocks.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import inspect
import itertools
import logging
import socket
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from bridge import protocol as p
from steinswarm import PROTOCOL_VERSION, __version__

log = logging.getLogger("bridge.server")

Handler = Callable[[Any], Any | Awaitable[Any]]

# A reader pauses while this many replies wait to be written; with MAX_IN_FLIGHT service calls per client this
# bounds what a client that sends requests but never reads replies can make the server hold.
CONTROL_LIMIT = 32
MAX_IN_FLIGHT = 16


class ServiceError(p.BridgeError):
    """Raised by a service handler for an expected failure: the caller gets `result: false`."""


@dataclass
class _Topic:
    name: str
    type: str
    writable: bool
    handler: Handler | None
    schema: p.Schema | None
    description: str


@dataclass
class _Service:
    name: str
    handler: Handler
    commanding: bool
    args: p.Schema | None
    description: str
    is_async: bool = False  # inspect.iscoroutinefunction(handler), asked once instead of on every call


@dataclass
class _Subscription:
    queue: deque[bytes]
    throttle_s: float
    next_send: float = 0.0
    sent: int = 0
    dropped: int = 0


@dataclass
class _Connection:
    cid: str
    ws: ServerConnection
    authed: bool
    subs: dict[str, _Subscription] = field(default_factory=dict)
    control: deque[bytes | tuple[int, str]] = field(default_factory=deque)
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    space: asyncio.Event = field(default_factory=asyncio.Event)
    in_flight: asyncio.Semaphore = field(default_factory=lambda: asyncio.Semaphore(MAX_IN_FLIGHT))
    tasks: set[asyncio.Task] = field(default_factory=set)
    closing: bool = False
    sending: bool = False  # a send is in progress (writer or an inline reply): one writer at a time
    writer_parked: bool = False  # the writer waits for an inline reply's send to finish

    def enqueue(self, frame: bytes | tuple[int, str]) -> None:
        self.control.append(frame)
        self.wake.set()

    def queued_bytes(self) -> int:
        subs = sum(len(f) for s in self.subs.values() for f in s.queue)
        return subs + sum(len(f) for f in self.control if isinstance(f, bytes))


class BridgeServer:
    """A bridge endpoint: register topics and services, `await start()`, `publish()` from the event loop.

    token: when set, operations that change state (publishing to writable topics, commanding services) need a
        successful `auth` first; a wrong token closes the connection with 4001.
    public_read: with a token set, whether read-only ops (subscribe, non-commanding services)
        work without auth.
    host: 127.0.0.1 by default; pass "0.0.0.0" (or "::") explicitly to serve other machines.
    port: 0 picks a free port; `server.port` is the bound one after `start()`.
    max_size: largest accepted frame in bytes; bigger frames close the connection with 1009.
    info: extra fields for the `info` service (e.g. {"robot_id": 3}).
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 9090,
        *,
        token: str | None = None,
        public_read: bool = False,
        max_size: int = 1 << 20,
        max_clients: int = 64,
        info: dict[str, Any] | None = None,
        ping_interval: float | None = 20.0,
        ping_timeout: float | None = 20.0,
        write_limit: int = 32 * 1024,
        close_timeout: float = 5.0,
    ) -> None:
        if token is not None and not (isinstance(token, str) and token):
            raise p.UsageError("token must be a non-empty string or None")
        if not (isinstance(max_size, int) and max_size >= 1024):
            raise p.UsageError(f"max_size must be an int of at least 1024 bytes, got {max_size!r}")
        if not (isinstance(port, int) and 0 <= port <= 65535):
            raise p.UsageError(f"port must be 0 to 65535, got {port!r}")
        self.host, self._port = host, port
        self.token, self.public_read = token, public_read
        self.max_size, self.max_clients = max_size, max_clients
        self.ping_interval, self.ping_timeout, self.write_limit = ping_interval, ping_timeout, write_limit
        self.close_timeout = close_timeout
        self.info = {"hostname": socket.gethostname(), **(info or {})}
        self._topics: dict[str, _Topic] = {}
        self._services: dict[str, _Service] = {}
        self._conns: dict[str, _Connection] = {}
        self._ids = itertools.count(1)
        self._server: Server | None = None
        self._published = 0
        self.add_service("list", self._list, description="topics and services with their types")
        self.add_service("info", self._info, description="robot id, hostname, software and protocol version")
        self.add_service("time", self._time, description="server clock in microseconds since the Unix epoch")

    # -- registration (the agent's API) ---------------------------------------------------------------------

    def add_topic(
        self,
        name: str,
        type: str,
        *,
        writable: bool = False,
        handler: Handler | None = None,
        schema: p.Schema | None = None,
        description: str = "",
    ) -> None:
        """Offer a topic. Writable topics need `handler(msg)` (sync or async), called per client publish.

        `schema` checks client publishes before the handler sees them. A client's publish reaches only the
        handler; the handler calls `server.publish` if subscribers should see it too.
        """
        _check_name(name, "topic")
        if name in self._topics:
            raise p.UsageError(f"topic {name!r} is already registered")
        if writable and handler is None:
            raise p.UsageError(f"writable topic {name!r} needs a handler")
        if not writable and handler is not None:
            raise p.UsageError(f"topic {name!r} has a handler but is not writable")
        self._topics[name] = _Topic(name, type, writable, handler, schema, description)

    def add_service(
        self,
        name: str,
        handler: Handler,
        *,
        commanding: bool = False,
        args: p.Schema | None = None,
        description: str = "",
    ) -> None:
        """Offer a service: `handler(args: dict)` (sync or async) returns the response values.

        Commanding services (those that move a robot or change its state) need auth when a token is set.
        The handler raises `ServiceError` for an expected failure (`result: false`) and `ProtocolError`
        for bad arguments (a `status` error); any other exception is logged and reported as an internal error.
        """
        _check_name(name, "service")
        if name in self._services:
            raise p.UsageError(f"service {name!r} is already registered")
        if not callable(handler):
            raise p.UsageError(f"handler of service {name!r} is not callable")
        self._services[name] = _Service(
            name, handler, commanding, args, description, inspect.iscoroutinefunction(handler)
        )

    def publish(self, topic: str, msg: Any) -> int:
        """Queue `msg` for each subscriber of `topic` (dropping its oldest); returns the subscriber count."""
        if topic not in self._topics:
            raise p.UsageError(f"unknown topic {topic!r}; add_topic() it first")
        frame = None
        count = 0
        for conn in self._conns.values():
            sub = conn.subs.get(topic)
            if sub is None:
                continue
            if frame is None:  # encoded once, shared by every subscriber
                frame = p.encode({"op": "publish", "topic": topic, "msg": msg})
            if len(sub.queue) == sub.queue.maxlen:
                sub.dropped += 1
            sub.queue.append(frame)
            conn.wake.set()
            count += 1
        self._published += 1
        return count

    # -- lifecycle ---------------------------------------------------------------------------------

    async def start(self) -> None:
        """Bind and start accepting connections."""
        if self._server is not None:
            raise p.UsageError("server already started")
        self._server = await serve(
            self._handle,
            self.host,
            self._port,
            max_size=self.max_size,
            compression=None,
            ping_interval=self.ping_interval,
            ping_timeout=self.ping_timeout,
            write_limit=self.write_limit,
            close_timeout=self.close_timeout,
            logger=logging.getLogger("bridge.server.websockets"),
        )
        log.info("bridge listening on ws://%s:%d", self.host, self.port)

    async def stop(self) -> None:
        """Close every connection (1001 going away) and stop listening."""
        if self._server is None:
            return
        server, self._server = self._server, None
        server.close(close_connections=True)
        await server.wait_closed()

    async def __aenter__(self) -> BridgeServer:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    @property
    def port(self) -> int:
        """The bound port (the real one when constructed with port 0)."""
        if self._server is not None:
            return self._server.sockets[0].getsockname()[1]
        return self._port

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "", None) else self.host
        return f"ws://{host}:{self.port}"

    def stats(self) -> dict[str, Any]:
        """Per-client queue sizes and counters: what the memory bound is checked against."""
        clients = {}
        for cid, conn in self._conns.items():
            transport = conn.ws.transport
            clients[cid] = {
                "queued_bytes": conn.queued_bytes(),
                "transport_bytes": transport.get_write_buffer_size() if transport is not None else 0,
                "control_frames": len(conn.control),
                "subscriptions": {
                    t: {"queued": len(s.queue), "sent": s.sent, "dropped": s.dropped} for t, s in conn.subs.items()
                },
            }
        total = sum(c["queued_bytes"] + c["transport_bytes"] for c in clients.values())
        return {"clients": clients, "total_queued_bytes": total, "published": self._published}

    # -- one connection ----------------------------------------------------------------------------

    async def _handle(self, ws: ServerConnection) -> None:
        cid = f"c{next(self._ids)}"
        peer = ws.remote_address
        if len(self._conns) >= self.max_clients:
            log.warning("[%s] refused %s: %d clients already", cid, peer, len(self._conns))
            await ws.close(p.CLOSE_SERVER_FULL, "server full")
            return
        conn = _Connection(cid, ws, authed=self.token is None)
        conn.space.set()
        self._conns[cid] = conn
        log.info("[%s] connected from %s", cid, peer)
        writer = asyncio.create_task(self._writer(conn), name=f"bridge-writer-{cid}")
        try:
            # recv() in a loop rather than `async for`: the async generator around it cost a few us per frame.
            # The loop ends with ConnectionClosed, or with a break once this connection is being closed.
            while True:
                await self._receive(conn, await ws.recv())
                if conn.closing:
                    break
                while len(conn.control) >= CONTROL_LIMIT:
                    conn.space.clear()
                    await conn.space.wait()
            await writer  # flushes the last status and closes with the queued code
        except ConnectionClosed:
            pass
        finally:
            self._conns.pop(cid, None)
            writer.cancel()
            for task in list(conn.tasks):
                task.cancel()
            await asyncio.gather(writer, *conn.tasks, return_exceptions=True)
            log.info("[%s] closed (%s %s)", cid, ws.close_code, ws.close_reason or "")

    async def _writer(self, conn: _Connection) -> None:
        """The only code that sends on this connection: control replies first, then ready subscriptions."""
        loop = asyncio.get_running_loop()
        ws = conn.ws
        try:
            while True:
                conn.wake.clear()
                if conn.sending:  # an inline reply is on the wire; it wakes us when done
                    conn.writer_parked = True
                    try:
                        await conn.wake.wait()
                    finally:
                        conn.writer_parked = False
                    continue
                if conn.control:
                    item = conn.control.popleft()
                    if len(conn.control) < CONTROL_LIMIT:
                        conn.space.set()
                    if isinstance(item, tuple):
                        await ws.close(*item)
                        return
                    await self._send(conn, item)
                    continue
                now = loop.time()
                ready, wait = None, None
                for topic, sub in conn.subs.items():
                    if not sub.queue:
                        continue
                    if sub.next_send <= now:
                        ready = topic
                        break
                    wait = sub.next_send - now if wait is None else min(wait, sub.next_send - now)
                if ready is not None:
                    sub = conn.subs.pop(ready)
                    conn.subs[ready] = sub  # to the back: round robin between busy topics
                    frame = sub.queue.popleft()
                    sub.next_send = now + sub.throttle_s
                    sub.sent += 1
                    await self._send(conn, frame)
                    continue
                if wait is None:
                    await conn.wake.wait()
                else:
                    with contextlib.suppress(TimeoutError):
                        await asyncio.wait_for(conn.wake.wait(), wait)
        except ConnectionClosed:
            pass

    @staticmethod
    async def _send(conn: _Connection, data: bytes) -> None:
        conn.sending = True
        try:
            await conn.ws.send(data)
        finally:
            conn.sending = False
            # Only a writer parked behind this send needs waking: anything queued meanwhile woke it already, and
            # waking an idle writer after every inline reply cost a task step per service call.
            if conn.writer_parked:
                conn.wake.set()

    async def _reply(self, conn: _Connection, data: bytes) -> None:
        """Send a service response at once when nothing else is queued or on the wire (saves the writer task's
        wake-up, about a quarter of a call's round trip); otherwise queue it behind what is there, in order.
        Awaiting the send here also applies the client's backpressure to its own requests."""
        if conn.control or conn.sending or conn.closing:
            conn.enqueue(data)
            return
        with contextlib.suppress(ConnectionClosed):
            await self._send(conn, data)

    def _error(self, conn: _Connection, msg: str, request_id: Any = None, level: str = "error") -> None:
        log.debug("[%s] %s: %s", conn.cid, level, msg)
        conn.enqueue(p.status_frame(msg, level, request_id))

    def _ok(self, conn: _Connection, request_id: Any) -> None:
        if request_id is not None:
            conn.enqueue(p.status_frame("ok", "info", request_id))

    async def _receive(self, conn: _Connection, data: bytes | str) -> None:
        try:
            await self._dispatch(conn, data)
        except Exception as exc:  # a bug here must cost one reply, never the connection
            log.exception("[%s] internal error handling a frame", conn.cid)
            self._error(conn, f"internal error: {type(exc).__name__}: {exc}")

    async def _dispatch(self, conn: _Connection, data: bytes | str) -> None:
        try:
            req = p.parse_request(p.decode(data))
        except p.ProtocolError as exc:
            self._error(conn, str(exc), exc.request_id)
            return
        if isinstance(req, p.Auth):
            self._auth(conn, req)
            return
        denied = self._denied(conn, req)
        if denied:
            self._error(conn, denied, req.id)
            return
        if isinstance(req, p.Subscribe):
            self._subscribe(conn, req)
        elif isinstance(req, p.Unsubscribe):
            if conn.subs.pop(req.topic, None) is None:
                self._error(conn, f"not subscribed to {req.topic!r}", req.id, level="warning")
            else:
                self._ok(conn, req.id)
        elif isinstance(req, p.Publish):
            await self._client_publish(conn, req)
        else:
            await self._call(conn, req)

    def _auth(self, conn: _Connection, req: p.Auth) -> None:
        if self.token is None or hmac.compare_digest(req.token.encode(), self.token.encode()):
            conn.authed = True
            self._ok(conn, req.id)
            return
        log.warning("[%s] auth failed from %s", conn.cid, conn.ws.remote_address)
        self._error(conn, "auth failed: wrong token", req.id)
        conn.enqueue((p.CLOSE_AUTH_FAILED, "auth failed"))
        conn.closing = True

    def _denied(self, conn: _Connection, req: p.Request) -> str | None:
        """Why this request needs auth first, or None."""
        if conn.authed:
            return None
        if isinstance(req, p.Publish):
            commanding = True
        elif isinstance(req, p.CallService):
            service = self._services.get(req.service)
            commanding = service is not None and service.commanding
        else:
            commanding = False
        if commanding or not self.public_read:
            what = req.service if isinstance(req, p.CallService) else req.topic
            op = p.to_frame(req)["op"]
            return f"not authenticated: send auth with the token before {op} {what!r}"
        return None

    def _subscribe(self, conn: _Connection, req: p.Subscribe) -> None:
        if req.topic not in self._topics:
            self._error(conn, f"unknown topic {req.topic!r}, known topics: {_names(self._topics)}", req.id)
            return
        old = conn.subs.get(req.topic)
        queue = deque(old.queue if old else (), maxlen=req.queue_length)
        conn.subs[req.topic] = _Subscription(queue, req.throttle_rate / 1000.0)
        self._ok(conn, req.id)

    async def _client_publish(self, conn: _Connection, req: p.Publish) -> None:
        topic = self._topics.get(req.topic)
        if topic is None:
            self._error(conn, f"unknown topic {req.topic!r}, known topics: {_names(self._topics)}", req.id)
            return
        if not topic.writable:
            self._error(conn, f"topic {req.topic!r} is read-only", req.id)
            return
        try:
            msg = topic.schema.check(req.msg, f"msg for {req.topic}") if topic.schema else req.msg
            result = topic.handler(msg)
            if inspect.isawaitable(result):
                await result
        except p.ProtocolError as exc:
            self._error(conn, str(exc), req.id)
            return
        except Exception as exc:
            log.exception("[%s] handler of topic %r failed", conn.cid, req.topic)
            self._error(conn, f"handler of topic {req.topic!r} failed: {exc}", req.id)
            return
        self._ok(conn, req.id)

    async def _call(self, conn: _Connection, req: p.CallService) -> None:
        service = self._services.get(req.service)
        if service is None:
            self._error(conn, f"unknown service {req.service!r}, known services: {_names(self._services)}", req.id)
            return
        try:
            args = service.args.check(req.args, f"args for {req.service}") if service.args else req.args
        except p.ProtocolError as exc:
            self._error(conn, str(exc), req.id)
            return
        if not service.is_async:
            # A sync handler blocks the loop either way: running it inline saves a task per call.
            await self._run_service(conn, service, args, req.id, inline=True)
            return
        await conn.in_flight.acquire()
        task = asyncio.create_task(self._run_service(conn, service, args, req.id))
        conn.tasks.add(task)
        task.add_done_callback(conn.tasks.discard)

    async def _run_service(
        self, conn: _Connection, service: _Service, args: dict, request_id: Any, inline: bool = False
    ) -> None:
        try:
            values = service.handler(args)
            if inspect.isawaitable(values):
                values = await values
            frame = {"op": "service_response", "service": service.name, "result": True, "values": values}
        except p.ProtocolError as exc:
            self._error(conn, str(exc), request_id)
            return
        except ServiceError as exc:
            frame = _failed(service.name, str(exc))
        except Exception as exc:
            log.exception("[%s] service %r failed", conn.cid, service.name)
            frame = _failed(service.name, f"internal error: {type(exc).__name__}: {exc}")
        finally:
            if not inline:
                conn.in_flight.release()
        if request_id is not None:
            frame["id"] = request_id
        try:
            data = p.encode(frame)
        except p.UsageError as exc:
            log.error("[%s] service %r returned an unsendable value: %s", conn.cid, service.name, exc)
            data = p.encode({**_failed(service.name, f"internal error: {exc}"), "id": request_id})
        await self._reply(conn, data)

    # -- built-in services -------------------------------------------------------------------------

    def _list(self, args: dict) -> dict[str, Any]:
        topics = [
            {"name": t.name, "type": t.type, "writable": t.writable, "description": t.description}
            | ({"schema": t.schema.describe()} if t.schema else {})
            for t in self._topics.values()
        ]
        services = [
            {"name": s.name, "commanding": s.commanding, "description": s.description}
            | ({"args": s.args.describe()} if s.args else {})
            for s in self._services.values()
        ]
        return {"topics": topics, "services": services}

    def _info(self, args: dict) -> dict[str, Any]:
        return {
            "robot_id": None,
            **self.info,
            "software_version": __version__,
            "protocol_version": PROTOCOL_VERSION,
            "auth_required": self.token is not None,
            "public_read": self.public_read,
            "max_size": self.max_size,
        }

    def _time(self, args: dict) -> dict[str, Any]:
        return {"utime": time.time_ns() // 1000}


def _failed(service: str, msg: str) -> dict[str, Any]:
    return {"op": "service_response", "service": service, "result": False, "values": {"error": msg}}


def _check_name(name: Any, what: str) -> None:
    if not (isinstance(name, str) and 0 < len(name) <= p.MAX_NAME_LENGTH):
        raise p.UsageError(f"{what} name must be a string of 1 to {p.MAX_NAME_LENGTH} characters, got {name!r}")


def _names(table: dict[str, Any], limit: int = 12) -> str:
    names = list(table)
    shown = ", ".join(names[:limit])
    return shown + (f", ... ({len(names)} in all)" if len(names) > limit else "") if names else "none"
