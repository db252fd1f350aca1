"""The bridge's asyncio websocket server: the I/O pump around `bridge.session`.

All protocol policy (auth, subscriptions and their keep-newest queues, throttling, replies, handler calls) lives
in the pure `Session`, one per connection; this module reads frames into it, sends what it hands out and sleeps
until its next wake-up. Binary frames are msgpack, text frames rosbridge v2 JSON, on the same port. Each
connection has one reader (this module's handler) and one writer task; only one of them sends at a time (the
reader sends replies itself when the writer is idle, saving a task wake-up per call, and `publish` writes a frame
that is due straight to an idle connection whose socket keeps up, saving one per frame). A client that never reads
costs at most its queues plus websockets' bounded write buffer; the reader stops reading it while replies or
handler calls pile up (`Session.paused`).

    server = BridgeServer("127.0.0.1", 9090, token="s3cret", info={"robot_id": 2})
    server.add_topic("belief", "steinswarm/Belief")
    server.add_service("goal", set_goal, commanding=True, args=Schema({"x": float, "y": float}))
    await server.start()
    server.publish("belief", {"seq": 1, "particles": np.zeros((50, 11, 2), np.float32)})

`publish` must be called from the event loop's thread; it never blocks.
"""

from __future__ import annotations

import asyncio
import itertools
import logging
import math
import socket
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed
from websockets.protocol import State

from bridge import protocol as p
from bridge import services
from bridge.errors import ServiceError as ServiceError  # re-exported: every bridge error lives in bridge.errors
from bridge.session import CONTROL_LIMIT as CONTROL_LIMIT
from bridge.session import MAX_IN_FLIGHT as MAX_IN_FLIGHT
from bridge.session import Close, Endpoint, Pending, Service, Session, Topic

log = logging.getLogger("bridge.server")

Handler = Callable[[Any], Any | Awaitable[Any]]


@dataclass(eq=False)
class _Connection:
    """The asyncio side of one connection; its protocol state is `session`."""

    session: Session
    ws: ServerConnection
    wake: asyncio.Event = field(default_factory=asyncio.Event)  # the writer has something to look at
    space: asyncio.Event = field(default_factory=asyncio.Event)  # the session may have stopped being paused
    tasks: set[asyncio.Task] = field(default_factory=set)
    sending: bool = False  # the reader or the writer is sending: one at a time
    writer_parked: bool = False  # the writer waits for the reader's send to finish
    # when the writer looks again by itself (loop clock): a frame due later needs no wake-up (inf: it waits
    # for one; -inf: it is not waiting)
    wake_at: float = -math.inf


class BridgeServer:
    """A bridge endpoint: register topics and services, `await start()`, `publish()` from the event loop.

    token: when set, operations that change state (publishing to writable topics, commanding services) need a
        successful `auth` first; a wrong token closes the connection with 4001.
    public_read: with a token set, whether read-only ops (subscribe, non-commanding services)
        work without auth.
    host: 127.0.0.1 by default; pass "0.0.0.0" (or "::") explicitly to serve other machines.
    port: 0 picks a free port; `server.port` is the bound one after `start()`.
    max_size: largest accepted frame in bytes (binary or text); bigger frames close the connection with 1009.
    info: extra fields for the `info` service (e.g. {"robot_id": 3}).
    process_request: websockets' hook `(connection, request) -> Response | None`, called before each handshake:
        a Response answers a plain HTTP request (the view server serves its page so), None goes on to the websocket.
    clock: the time (s since the epoch) that the `time` service answers; an agent passes its own.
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
        process_request: Callable[[ServerConnection, Any], Any] | None = None,
        clock: Callable[[], float] = time.time,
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
        self.process_request = process_request
        self.clock = clock  # s, what the `time` service answers (an agent's clock)
        self.info = {"hostname": socket.gethostname(), **(info or {})}
        self.endpoint = Endpoint(token, public_read)
        self._conns: dict[str, _Connection] = {}
        self._ids = itertools.count(1)
        self._server: Server | None = None
        self._published = 0
        services.register(self)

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
        """Offer a topic of message type `type` (a schema name such as `steinswarm/BeliefSummary`).

        Writable topics need `handler(msg)` (sync or async), called per client publish. `schema` checks client
        publishes before the handler sees them. A client's publish reaches only the handler; the handler calls
        `server.publish` if subscribers should see it too. Clients may write the name with a leading `/`.
        """
        self.endpoint.add_topic(Topic(name, type, writable, handler, schema, description))

    def add_service(
        self,
        name: str,
        handler: Handler,
        *,
        commanding: bool = False,
        args: p.Schema | None = None,
        description: str = "",
        type: str | None = None,
    ) -> None:
        """Offer a service: `handler(args: dict)` (sync or async) returns the response values.

        Commanding services (those that move a robot or change its state) need auth when a token is set.
        The handler raises `ServiceError` for an expected failure (`result: false`) and `ProtocolError`
        for bad arguments (a `status` error); any other exception is logged and reported as an internal error.
        `type` is the service type rosapi reports (default `steinswarm/<Name>`).
        """
        kind = type or "steinswarm/" + "".join(part.capitalize() for part in str(name).replace("/", "_").split("_"))
        self.endpoint.add_service(Service(name, handler, commanding, args, description, kind))

    def publish(self, topic: str, msg: Any) -> int:
        """Queue `msg` for each subscriber of `topic` (dropping its oldest); returns the subscriber count."""
        if topic not in self.endpoint.topics:
            raise p.UsageError(f"unknown topic {topic!r}; add_topic() it first")
        cache: dict[tuple[str, str], bytes | str] = {}  # one encoding per codec and spelling, shared
        count = 0
        now = -math.inf
        for conn in self._conns.values():
            due = conn.session.offer(topic, msg, cache)
            if due is None:
                continue
            count += 1
            if due >= conn.wake_at:
                continue  # the writer looks by itself before then
            if now == -math.inf:
                now = asyncio.get_running_loop().time()
            if not (due <= now and self._send_now(conn, now)):
                conn.wake.set()
        self._published += 1
        return count

    def subscribers(self, topic: str) -> int:
        """How many connections are subscribed to `topic` now (in either spelling and codec)."""
        return sum(1 for conn in self._conns.values() if p.bare_name(topic) in conn.session.subs)

    @property
    def clients(self) -> int:
        """How many connections are open."""
        return len(self._conns)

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
            process_request=self.process_request,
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
            session = conn.session
            clients[cid] = {
                "queued_bytes": session.queued_bytes(),
                "transport_bytes": transport.get_write_buffer_size() if transport is not None else 0,
                "control_frames": len(session.control),
                "subscriptions": {
                    t: {"queued": len(s.queue), "sent": s.sent, "dropped": s.dropped, "codec": s.codec.name}
                    for t, s in session.subs.items()
                },
            }
        total = sum(c["queued_bytes"] + c["transport_bytes"] for c in clients.values())
        return {
            "clients": clients,
            "total_queued_bytes": total,
            "published": self._published,
            "topics": {
                name: {"sent_frames": t.sent_frames, "sent_bytes": t.sent_bytes}
                for name, t in self.endpoint.topics.items()
            },
        }

    # -- one connection: the pump ------------------------------------------------------------------

    async def _handle(self, ws: ServerConnection) -> None:
        cid = f"c{next(self._ids)}"
        peer = ws.remote_address
        if len(self._conns) >= self.max_clients:
            log.warning("[%s] refused %s: %d clients already", cid, peer, len(self._conns))
            await ws.close(p.CLOSE_SERVER_FULL, "server full")
            return
        conn = _Connection(Session(self.endpoint, cid), ws)
        session = conn.session
        self._conns[cid] = conn
        log.info("[%s] connected from %s", cid, peer)
        loop = asyncio.get_running_loop()
        writer = asyncio.create_task(self._writer(conn), name=f"bridge-writer-{cid}")
        try:
            # recv() in a loop rather than `async for`: the async generator around it cost a few us per frame.
            while not session.closing:
                data = await ws.recv()
                for pending in session.receive(data, loop.time()):
                    task = loop.create_task(self._run(conn, pending))
                    conn.tasks.add(task)
                    task.add_done_callback(conn.tasks.discard)
                if conn.sending:  # the writer is on the wire; it takes the replies next
                    conn.wake.set()
                elif session.control:
                    # Reply at once from here: saves the writer task's wake-up, about a quarter of a call's
                    # round trip. Awaiting the send also applies the client's backpressure to its own requests.
                    await self._flush(conn)
                while session.paused:
                    conn.space.clear()
                    await conn.space.wait()
            conn.wake.set()
            await writer  # flushes the last status and closes with the queued code (unless the reader did)
        except ConnectionClosed:
            pass
        finally:
            self._conns.pop(cid, None)
            writer.cancel()
            for task in list(conn.tasks):
                task.cancel()
            await asyncio.gather(writer, *conn.tasks, return_exceptions=True)
            log.info("[%s] closed (%s %s)", cid, ws.close_code, ws.close_reason or "")

    async def _run(self, conn: _Connection, pending: Pending) -> None:
        """Await a handler's awaitable and hand the outcome to the session."""
        try:
            result, exc = await pending.awaitable, None
        except Exception as err:  # CancelledError is not one: a closing connection drops the work
            result, exc = None, err
        conn.session.finish(pending, result, exc)
        conn.space.set()
        conn.wake.set()

    async def _flush(self, conn: _Connection) -> bool:
        """Send everything the session has due; False once the connection is closed by a queued `Close`."""
        loop = asyncio.get_running_loop()
        ws, session = conn.ws, conn.session
        conn.sending = True
        try:
            while frames := session.frames_to_send(loop.time()):
                conn.space.set()
                for frame in frames:
                    if isinstance(frame, Close):
                        await ws.close(frame.code, frame.reason)
                        return False
                    await ws.send(frame)
            return True
        finally:
            conn.sending = False
            # Only a writer parked behind this send needs waking: anything queued meanwhile woke it already, and
            # waking an idle writer after every inline reply cost a task step per service call.
            if conn.writer_parked:
                conn.wake.set()

    @staticmethod
    def _send_now(conn: _Connection, now: float) -> bool:
        """Write what is due straight to the socket from `publish`, as `websockets.broadcast` does, when nothing
        else is on the wire, no reply waits and the socket's write buffer is empty; False leaves it to the writer.

        It saves the writer task's wake-up and `send`'s coroutine per frame, most of a subscriber's cost to its
        server. An empty buffer means the client keeps up; one that does not gets its frames from the writer,
        which waits for the buffer to drain (websockets' backpressure), so its queue keeps only the newest."""
        ws, session = conn.ws, conn.session
        if conn.sending or session.control or session.closing or ws.protocol.state is not State.OPEN:
            return False
        # (the bridge never sends a fragmented message, so no `send` can be halfway through one here)
        if ws.transport is None or ws.transport.get_write_buffer_size():
            return False
        try:
            for frame in session.frames_to_send(now):  # subscription frames only: no reply is queued
                if type(frame) is str:
                    ws.protocol.send_text(frame.encode())
                else:
                    ws.protocol.send_binary(frame)
            ws.send_data()
        except Exception as exc:  # the connection is failing: its reader and writer see it and close
            log.debug("[%s] direct send failed: %s", session.cid, exc)
            conn.wake.set()
        conn.space.set()
        return True

    async def _writer(self, conn: _Connection) -> None:
        """Sends what the reader does not: subscription frames, async replies, throttled frames when due."""
        session = conn.session
        try:
            while True:
                conn.wake.clear()
                if conn.sending:  # the reader is sending replies; it wakes us when done
                    conn.writer_parked = True
                    try:
                        await conn.wake.wait()
                    finally:
                        conn.writer_parked = False
                    continue
                if not await self._flush(conn):
                    return
                if session.closing:
                    return
                due = session.next_wakeup()
                conn.wake_at = math.inf if due is None else due
                try:
                    if due is None:
                        await conn.wake.wait()
                    else:
                        async with asyncio.timeout_at(due):
                            await conn.wake.wait()
                except TimeoutError:
                    pass
                finally:
                    conn.wake_at = -math.inf
        except ConnectionClosed:
            pass
