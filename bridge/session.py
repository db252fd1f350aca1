"""Both ends of a bridge connection without I/O: the server's `Session` and the client's `ClientSession`.

The server side holds auth, subscriptions, queues, throttle and requests in flight for one client connection.

A `Session` is fed every frame the client sends (`receive(data, now)`), hands out what should go on the wire
(`frames_to_send(now)`) and says when a throttled subscription becomes ready (`next_wakeup()`). It never touches
a socket, an event loop or a clock (`now` is passed in, in whatever unit of seconds the caller's clock has), so
the server's policy is tested without sockets; `bridge.server` is the asyncio pump around it.

Binary frames are msgpack, text frames rosbridge v2 JSON: the session picks the codec per frame, answers in the
codec of the request and delivers a subscription in the codec it was made in. Both codecs share one op table:
each entry of `protocol.OPS` (the fields and the parser) is handled here by the method `op_<name>`.

Handlers registered on the server are called from here. A handler that returns an awaitable (an async function)
is handed back from `receive` as `Pending` work: the I/O layer awaits `pending.awaitable` and reports the outcome
with `finish(pending, result, exc)`, which queues the reply. This module must not import asyncio or websockets."""

from __future__ import annotations

import hmac
import inspect
import logging
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from bridge import protocol as p
from bridge.errors import ProtocolError, ServiceError, UsageError

log = logging.getLogger("bridge.server")

Handler = Callable[[Any], Any | Awaitable[Any]]

# Reading from a client pauses while this many replies wait to be sent, or while this many of its handler calls
# run: that bounds what a client that sends requests but never reads replies can make the server hold.
CONTROL_LIMIT = 32
MAX_IN_FLIGHT = 16

# rosbridge's set_level: statuses below the level are not sent. A JSON client starts at "error" like rosbridge
# (roslibpy has no handler for status frames), a msgpack one at "info" (acknowledgements of requests with an id).
_RANK = {"info": 0, "warning": 1, "error": 2, "none": 3}
_DEFAULT_RANK = {"msgpack": 0, "json": 2}


@dataclass
class Topic:
    name: str
    type: str
    writable: bool
    handler: Handler | None
    schema: p.Schema | None
    description: str
    sent_frames: int = 0  # subscription frames of this topic sent to any client, over the server's life
    sent_bytes: int = 0


@dataclass
class Service:
    name: str
    handler: Handler
    commanding: bool
    args: p.Schema | None
    description: str
    type: str


class Endpoint:
    """What a server offers, shared by all its sessions: topics, services, the token and the read policy.

    Names are looked up without a leading `/`, so `/belief` and `belief` are the same topic."""

    def __init__(self, token: str | None = None, public_read: bool = False) -> None:
        self.token, self.public_read = token, public_read
        self.topics: dict[str, Topic] = {}
        self.services: dict[str, Service] = {}

    def add_topic(self, topic: Topic) -> None:
        _check_name(topic.name, "topic")
        if topic.name in self.topics:
            raise UsageError(f"topic {topic.name!r} is already registered")
        if topic.writable and topic.handler is None:
            raise UsageError(f"writable topic {topic.name!r} needs a handler")
        if not topic.writable and topic.handler is not None:
            raise UsageError(f"topic {topic.name!r} has a handler but is not writable")
        self.topics[topic.name] = topic

    def add_service(self, service: Service) -> None:
        _check_name(service.name, "service")
        if service.name in self.services:
            raise UsageError(f"service {service.name!r} is already registered")
        if not callable(service.handler):
            raise UsageError(f"handler of service {service.name!r} is not callable")
        self.services[service.name] = service

    def topic(self, name: str) -> Topic | None:
        return self.topics.get(name[1:] if name[:1] == "/" else name)

    def service(self, name: str) -> Service | None:
        return self.services.get(name[1:] if name[:1] == "/" else name)

    def token_ok(self, token: str) -> bool:
        """Whether `token` is the server's (compared in constant time); always true without a token."""
        return self.token is None or hmac.compare_digest(token.encode(), self.token.encode())


@dataclass
class Subscription:
    name: str  # as the client spelled it (`/belief` or `belief`): deliveries carry this spelling
    codec: p.Codec
    queue: deque[bytes | str]  # encoded frames, newest kept
    throttle_s: float
    next_send: float = 0.0
    sent: int = 0
    dropped: int = 0


class Close(NamedTuple):
    """In `frames_to_send`: close the connection with this code (nothing follows it)."""

    code: int
    reason: str


@dataclass(eq=False)
class Pending:
    """A handler's awaitable for the I/O layer to run; report its outcome with `Session.finish`."""

    awaitable: Awaitable[Any]
    kind: str  # "call_service" or "publish"
    name: str  # service or topic, as the request spelled it
    request_id: int | str | None
    codec: p.Codec


@dataclass
class Session:
    """The protocol state of one connection (see the module docstring)."""

    endpoint: Endpoint
    cid: str = "c?"
    authed: bool = False
    subs: dict[str, Subscription] = field(default_factory=dict)  # by bare topic name
    control: deque[bytes | str | Close] = field(default_factory=deque)  # replies, sent before any subscription
    advertised: set[str] = field(default_factory=set)
    in_flight: int = 0
    closing: bool = False  # auth failed: a Close is queued, nothing more is read or sent
    level: str | None = None  # set_level; None: the codec's default

    def __post_init__(self) -> None:
        self.authed = self.authed or self.endpoint.token is None

    # -- the pump's interface ----------------------------------------------------------------------

    def receive(self, data: bytes | str, now: float) -> list[Pending]:
        """Handle one frame from the client; returns handler work to run (usually none)."""
        if self.closing:
            return []
        codec = p.JSON if type(data) is str else p.MSGPACK
        try:
            try:
                frame = codec.decode(data)
                rid = _frame_id(frame)
                name = _op_name(frame, rid)
                req = _OPS[name].parse(frame, rid)
            except ProtocolError as exc:
                self._refuse(codec, str(exc), exc.request_id)
                return []
            return _HANDLERS[name](self, req, codec, now)
        except Exception as exc:  # a bug here must cost one reply, never the connection
            log.exception("[%s] internal error handling a frame", self.cid)
            self._status(codec, f"internal error: {type(exc).__name__}: {exc}", None, "error")
            return []

    def frames_to_send(self, now: float) -> list[bytes | str | Close]:
        """Replies first, then the oldest frame of each subscription that is due (none past a `Close`)."""
        out: list[bytes | str | Close] = list(self.control)
        self.control.clear()
        if self.closing:
            return out
        for name, sub in self.subs.items():
            if sub.queue and sub.next_send <= now:
                frame = sub.queue.popleft()
                out.append(frame)
                sub.next_send = now + sub.throttle_s
                sub.sent += 1
                topic = self.endpoint.topics[name]
                topic.sent_frames += 1
                topic.sent_bytes += len(frame)
        return out

    def next_wakeup(self) -> float | None:
        """The earliest time a queued subscription frame becomes due (replies are due at once), or None."""
        times = [sub.next_send for sub in self.subs.values() if sub.queue]
        return min(times) if times else None

    @property
    def paused(self) -> bool:
        """Whether the pump should stop reading from this client until replies drain or handlers finish."""
        return len(self.control) >= CONTROL_LIMIT or self.in_flight >= MAX_IN_FLIGHT

    def offer(self, topic: str, msg: Any, cache: dict[tuple[str, str], bytes | str]) -> float | None:
        """Queue `msg` of `topic` if subscribed, dropping the oldest; `cache` shares the encodings between sessions.
        Returns None when not subscribed, else when the subscription may next send (the clock of `frames_to_send`;
        0 when at once): a writer that will look by then need not be woken, so a throttled subscriber costs
        nothing per publish but the queueing.

        In JSON, NaN and inf go out as null; a message the JSON codec cannot encode at all reaches a JSON
        subscriber as a status warning in its place. One msgpack cannot encode raises UsageError to the publisher."""
        sub = self.subs.get(topic)
        if sub is None:
            return None
        key = (sub.codec.name, sub.name)
        frame = cache.get(key)
        if frame is None:
            try:
                frame = sub.codec.encode({"op": "publish", "topic": sub.name, "msg": msg})
            except UsageError as exc:
                if sub.codec is p.MSGPACK:
                    raise
                frame = p.status_frame(f"message on {sub.name} not sent: {exc}", "warning", None, sub.codec)
            cache[key] = frame
        if len(sub.queue) == sub.queue.maxlen:
            sub.dropped += 1
        sub.queue.append(frame)
        return sub.next_send

    def finish(self, pending: Pending, result: Any = None, exc: BaseException | None = None) -> None:
        """Queue the reply to a handler that the I/O layer awaited (`exc`: what it raised)."""
        self.in_flight -= 1
        if pending.kind == "publish":
            self._published(pending.name, pending.request_id, pending.codec, exc)
        else:
            self._respond(pending.name, pending.request_id, pending.codec, result, exc)

    def queued_bytes(self) -> int:
        subs = sum(len(f) for s in self.subs.values() for f in s.queue)
        return subs + sum(len(f) for f in self.control if not isinstance(f, Close))

    # -- replies -----------------------------------------------------------------------------------

    def _status(self, codec: p.Codec, msg: str, rid: Any, level: str) -> None:
        rank = _RANK[self.level] if self.level is not None else _DEFAULT_RANK[codec.name]
        if _RANK[level] >= rank:
            self.control.append(p.status_frame(msg, level, rid, codec))

    def _ok(self, codec: p.Codec, rid: Any) -> None:
        if rid is not None:
            self._status(codec, "ok", rid, "info")

    def _refuse(self, codec: p.Codec, msg: str, rid: Any, service: str | None = None) -> None:
        """A `status` error; for a JSON service call also a failed `service_response`, which is what rosbridge
        clients wait for (roslibpy's blocking call would otherwise wait out its timeout)."""
        log.debug("[%s] error: %s", self.cid, msg)
        self._status(codec, msg, rid, "error")
        if service is not None and codec is p.JSON and rid is not None:
            self.control.append(codec.encode(_failed(service, msg, rid)))

    def _respond(self, service: str, rid: Any, codec: p.Codec, values: Any, exc: BaseException | None) -> None:
        if exc is None:
            frame = {"op": "service_response", "service": service, "result": True, "values": values}
            if rid is not None:
                frame["id"] = rid
        elif isinstance(exc, ProtocolError):
            self._refuse(codec, str(exc), rid, service)
            return
        elif isinstance(exc, ServiceError):
            frame = _failed(service, str(exc), rid)
        else:
            log.error("[%s] service %r failed", self.cid, service, exc_info=exc)
            frame = _failed(service, f"internal error: {type(exc).__name__}: {exc}", rid)
        try:
            data = codec.encode(frame)
        except UsageError as err:
            log.error("[%s] service %r returned an unsendable value: %s", self.cid, service, err)
            data = codec.encode(_failed(service, f"internal error: {err}", rid))
        self.control.append(data)

    def _published(self, topic: str, rid: Any, codec: p.Codec, exc: BaseException | None) -> None:
        if exc is None:
            self._ok(codec, rid)
        elif isinstance(exc, ProtocolError):
            self._refuse(codec, str(exc), rid)
        else:
            log.error("[%s] handler of topic %r failed", self.cid, topic, exc_info=exc)
            self._refuse(codec, f"handler of topic {topic!r} failed: {exc}", rid)

    def _denied(self, op: str, name: str, commanding: bool) -> str | None:
        """Why this request needs auth first, or None."""
        if self.authed or not (commanding or not self.endpoint.public_read):
            return None
        return f"not authenticated: send auth with the token before {op} {name!r}"

    def _topic(self, op: str, req: Any, codec: p.Codec, write: bool, type_: str | None = None) -> Any:
        """The topic `req.topic` names, or None after refusing the request: not authenticated, unknown, read-only
        (for `write`), or another type than `type_` (when given)."""
        topic = self.endpoint.topic(req.topic)
        denied = self._denied(op, req.topic, write)
        if denied or topic is None:
            self._refuse(
                codec, denied or f"unknown topic {req.topic!r}, known topics: {_names(self.endpoint.topics)}", req.id
            )
        elif write and not topic.writable:
            self._refuse(codec, f"topic {req.topic!r} is read-only", req.id)
        elif type_ is not None and type_ != topic.type:
            self._refuse(codec, f"{op}: topic {req.topic!r} has type {topic.type}, got type {type_!r}", req.id)
        else:
            return topic
        return None

    # -- the ops (one method per entry of protocol.OPS) --------------------------------------------

    def op_auth(self, req: p.Auth, codec: p.Codec, now: float) -> list[Pending]:
        if self.endpoint.token_ok(req.token):
            self.authed = True
            self._ok(codec, req.id)
            return []
        log.warning("[%s] auth failed", self.cid)
        self._refuse(codec, "auth failed: wrong token", req.id)
        self.control.append(Close(p.CLOSE_AUTH_FAILED, "auth failed"))
        self.closing = True
        return []

    def op_subscribe(self, req: p.Subscribe, codec: p.Codec, now: float) -> list[Pending]:
        topic = self._topic("subscribe", req, codec, write=False, type_=req.type)
        if topic is not None:
            old = self.subs.get(topic.name)  # subscribing again replaces the parameters, keeping queued frames
            keep = old.queue if old is not None and old.codec is codec and old.name == req.topic else ()
            queue = deque(keep, maxlen=req.queue_length)
            self.subs[topic.name] = Subscription(req.topic, codec, queue, req.throttle_rate / 1000.0)
            self._ok(codec, req.id)
        return []

    def op_unsubscribe(self, req: p.Unsubscribe, codec: p.Codec, now: float) -> list[Pending]:
        denied = self._denied("unsubscribe", req.topic, False)
        if denied:
            self._refuse(codec, denied, req.id)
        elif self.subs.pop(p.bare_name(req.topic), None) is None:
            self._status(codec, f"not subscribed to {req.topic!r}", req.id, "warning")
        else:
            self._ok(codec, req.id)
        return []

    def op_advertise(self, req: p.Advertise, codec: p.Codec, now: float) -> list[Pending]:
        """rosbridge's announcement of a publisher: accepted for writable topics of the same type."""
        topic = self._topic("advertise", req, codec, write=True, type_=req.type)
        if topic is not None:
            self.advertised.add(topic.name)
            self._ok(codec, req.id)
        return []

    def op_unadvertise(self, req: p.Unadvertise, codec: p.Codec, now: float) -> list[Pending]:
        try:
            self.advertised.remove(p.bare_name(req.topic))
        except KeyError:
            self._status(codec, f"not advertised: {req.topic!r}", req.id, "warning")
        else:
            self._ok(codec, req.id)
        return []

    def op_publish(self, req: p.Publish, codec: p.Codec, now: float) -> list[Pending]:
        topic = self._topic("publish", req, codec, write=True)
        if topic is None:
            return []
        try:
            msg = req.msg
            if topic.schema is not None:
                msg = topic.schema.check(msg, f"msg for {topic.name}", from_json=codec is p.JSON)
            result = topic.handler(msg)
        except Exception as exc:
            self._published(req.topic, req.id, codec, exc)
            return []
        if inspect.isawaitable(result):
            self.in_flight += 1
            return [Pending(result, "publish", req.topic, req.id, codec)]
        if isinstance(result, str):  # published, with a note for the publisher (e.g. a clamped command)
            self._status(codec, result, req.id, "warning")
            return []
        self._ok(codec, req.id)
        return []

    def op_call_service(self, req: p.CallService, codec: p.Codec, now: float) -> list[Pending]:
        service = self.endpoint.service(req.service)
        denied = (
            None if self.authed else self._denied("call_service", req.service, bool(service and service.commanding))
        )
        if denied or service is None:
            msg = denied or f"unknown service {req.service!r}, known services: {_names(self.endpoint.services)}"
            self._refuse(codec, msg, req.id, req.service)
            return []
        try:
            args = req.args
            if service.args is not None:
                args = service.args.check(args, f"args for {service.name}", from_json=codec is p.JSON)
            values = service.handler(args)
        except Exception as exc:
            self._respond(req.service, req.id, codec, None, exc)
            return []
        if type(values) not in _PLAIN and inspect.isawaitable(values):  # the type test saves an ABC check per call
            self.in_flight += 1
            return [Pending(values, "call_service", req.service, req.id, codec)]
        self._respond(req.service, req.id, codec, values, None)
        return []

    def op_set_level(self, req: p.SetLevel, codec: p.Codec, now: float) -> list[Pending]:
        self.level = req.level
        self._ok(codec, req.id)
        return []


_frame_id, _op_name, _OPS = p.frame_id, p.op_name, p.OPS
_PLAIN = frozenset([dict, list, str, int, float, bool, type(None)])  # handler results that are never awaitable

# Every op of the wire table has its handler here; a missing one fails at import, not at the first request.
_HANDLERS: dict[str, Callable[[Session, Any, p.Codec, float], list[Pending]]] = {
    name: getattr(Session, f"op_{name}") for name in p.OPS
}


def _failed(service: str, msg: str, rid: Any = None) -> dict[str, Any]:
    frame = {"op": "service_response", "service": service, "result": False, "values": {"error": msg}}
    if rid is not None:  # a frame without an id leaves the key out; `"id": None` is no valid id
        frame["id"] = rid
    return frame


def _check_name(name: Any, what: str) -> None:
    if not (isinstance(name, str) and 0 < len(name) <= p.MAX_NAME_LENGTH):
        raise UsageError(f"{what} name must be a string of 1 to {p.MAX_NAME_LENGTH} characters, got {name!r}")


def _names(table: dict[str, Any], limit: int = 12) -> str:
    names = list(table)
    shown = ", ".join(names[:limit])
    return shown + (f", ... ({len(names)} in all)" if len(names) > limit else "") if names else "none"


class ClientSession:
    """The client end of a connection, without I/O: request ids and deadlines, and what each received frame is.

    `BridgeClient` is the asyncio pump around it: `request` gives the bytes to send for a request frame,
    `receive` classifies every frame that arrives, `expire(now)` / `next_deadline()` drive the one request timer,
    `lost()` hands back every waiter when the connection drops. Waiters are opaque (the client stores futures)."""

    def __init__(self, codec: p.Codec = p.MSGPACK) -> None:
        self.codec = codec
        self.requests = p.RequestTable()

    def request(self, frame: dict[str, Any], waiter: Any, deadline: float) -> tuple[int, bytes | str]:
        """Give `frame` a fresh id answered by `deadline`; returns the id and the encoded frame."""
        rid = self.requests.open(frame["op"], waiter, deadline)
        frame["id"] = rid
        try:
            return rid, self.codec.encode(frame)
        except UsageError:
            self.requests.cancel(rid)
            raise

    def receive(self, data: bytes | str) -> tuple[str, p.Reply, Any]:
        """`("publish", reply, None)`, `("reply", reply, waiter)` for an answer to an open request, or
        `("unsolicited", reply, None)` (a status without a matching id, a late reply); ProtocolError if invalid."""
        reply = p.parse_reply(p.codec_of(data).decode(data))
        if isinstance(reply, p.Publish):
            return "publish", reply, None
        waiter = self.requests.match(reply)
        return ("unsolicited", reply, None) if waiter is None else ("reply", reply, waiter)

    def cancel(self, rid: int | str) -> None:
        self.requests.cancel(rid)

    def expire(self, now: float) -> list[tuple[int | str, str, Any]]:
        return self.requests.expire(now)

    def next_deadline(self) -> float | None:
        return self.requests.next_deadline()

    def lost(self) -> list[Any]:
        """Every waiter still outstanding (the connection dropped), forgetting them."""
        return self.requests.drain()

    @property
    def outstanding(self) -> int:
        return len(self.requests)
