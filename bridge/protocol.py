"""The bridge wire protocol without I/O: two codecs, arrays, the op table, validation, request/response matching.

Every frame is one websocket message holding one map with a string `op` and an optional `id` (int or str) that
every reply echoes: a binary message holds msgpack (`encode`/`decode`, arrays as dtype + shape + bytes), a text
message rosbridge v2 JSON (`encode_json`/`decode_json`, arrays as nested lists, uint8 as base64); `MSGPACK` and
`JSON` bundle them as `Codec`s. `OPS` is the table of client ops (fields and parser), shared by both codecs. This
module turns frames into validated `Request`/`Reply` objects and back; it must not import asyncio or
websockets (the server and client only move bytes) and must not import torch (tensors are recognised by duck
typing when torch happens to be loaded already).

Errors come in two kinds, after h11: `ProtocolError` means the peer sent something invalid (the text is
sent back to it in a `status` frame), `UsageError` means the local program misused this API. Both live in
`bridge.errors` under `BridgeError` and are re-exported here."""

from __future__ import annotations

import base64
import itertools
import json
import math
import re
import sys
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import msgpack
import numpy as np

from bridge.errors import BridgeError as BridgeError  # re-exported: every bridge error lives in bridge.errors
from bridge.errors import ProtocolError, UsageError

# Ops a server sends (what a client accepts); the ops a client sends are the keys of `OPS` below.
SERVER_OPS = ("publish", "service_response", "status")
STATUS_LEVELS = ("info", "warning", "error")
SET_LEVELS = (*STATUS_LEVELS, "none")  # rosbridge set_level: statuses below it are not sent

# Application close codes (4000-4999 are free for the protocol's own errors).
CLOSE_AUTH_FAILED = 4001
CLOSE_SERVER_FULL = 4003

# Bounds on request fields: a peer can ask for a lot, never for unbounded memory.
MAX_QUEUE_LENGTH = 100
MAX_THROTTLE_MS = 3_600_000
MAX_NAME_LENGTH = 256
MAX_DEPTH = 32

# Little-endian (or byte-order-free) numeric dtypes that travel as arrays. Object dtypes never do.
ARRAY_DTYPES = frozenset(
    ["|b1", "|u1", "|i1", "<u2", "<i2", "<u4", "<i4", "<u8", "<i8", "<f2", "<f4", "<f8", "<c8", "<c16"]
)
_ARRAY_KEYS = frozenset(["dtype", "shape", "data"])


# --------------------------------------------------------------------------------------------------
# Arrays


def encode_array(arr: np.ndarray) -> dict[str, Any]:
    """The wire map of an array: little-endian dtype string, shape list, raw C-order bytes."""
    dtype = _WIRE_DTYPES.get(arr.dtype)
    if dtype is not None:  # the common case: a little-endian numeric dtype (tobytes() is always C order)
        return {"dtype": dtype, "shape": list(arr.shape), "data": arr.tobytes()}
    if arr.dtype.hasobject or arr.dtype.fields is not None:
        raise UsageError(f"cannot send an array of dtype {arr.dtype}, expected a plain numeric dtype")
    if arr.dtype.byteorder == ">":
        arr = arr.astype(arr.dtype.newbyteorder("<"))
    arr = np.ascontiguousarray(arr)
    dtype = arr.dtype.str
    if dtype not in ARRAY_DTYPES:
        raise UsageError(f"cannot send an array of dtype {dtype}, expected one of {sorted(ARRAY_DTYPES)}")
    return {"dtype": dtype, "shape": list(arr.shape), "data": arr.tobytes()}


# Wire dtype string -> numpy dtype, and numpy dtype -> wire string (native '=' dtypes hash like '<' ones here).
_DTYPES: dict[str, np.dtype] = {s: np.dtype(s) for s in ARRAY_DTYPES}
_WIRE_DTYPES: dict[np.dtype, str] = {dt: s for s, dt in _DTYPES.items()}


def _where(path: Any) -> str:
    """Format a lazily built path `((("frame", "values"), "particles"), 3)` as `frame.values.particles[3]`."""
    if isinstance(path, str):
        return path
    parts = []
    while isinstance(path, tuple):
        path, key = path
        parts.append(f"[{key}]" if isinstance(key, int) else f".{key}")
    return str(path) + "".join(reversed(parts))


def decode_array(obj: Mapping[str, Any], where: Any = "array") -> np.ndarray:
    """A numpy array from its wire map, checking dtype, shape and byte count; raises ProtocolError."""
    dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    dt = _DTYPES.get(dtype) if type(dtype) is str else None
    if dt is None:
        raise ProtocolError(
            f"{_where(where)}: dtype {dtype!r} is not supported, expected one of {sorted(ARRAY_DTYPES)}"
        )
    if not isinstance(shape, list):
        raise ProtocolError(f"{_where(where)}: shape must be a list of non-negative ints, got {shape!r}")
    count = 1
    for n in shape:
        if type(n) is not int or n < 0:
            raise ProtocolError(f"{_where(where)}: shape must be a list of non-negative ints, got {shape!r}")
        count *= n
    if not isinstance(data, bytes):
        raise ProtocolError(f"{_where(where)}: data must be bytes, got {type(data).__name__}")
    if count * dt.itemsize != len(data):
        raise ProtocolError(
            f"{_where(where)}: {len(data)} bytes do not match dtype {dtype} and shape {shape} "
            f"(expected {count * dt.itemsize} bytes)"
        )
    try:
        # Over a bytearray copy, so the array is writable (torch.from_numpy warns on read-only arrays);
        # cheaper than frombuffer(...).reshape(...).copy().
        return np.ndarray(shape, dt, bytearray(data))
    except (ValueError, OverflowError) as exc:  # e.g. a zero-size array with a dimension past numpy's limits
        raise ProtocolError(f"{_where(where)}: shape {shape} is not a valid array shape ({exc})") from None


def _default(obj: Any) -> Any:
    """msgpack's hook for values it cannot pack itself: arrays, numpy scalars, torch tensors."""
    if isinstance(obj, np.ndarray):
        return encode_array(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(obj, torch.Tensor):
        return encode_array(obj.detach().cpu().numpy())
    if isinstance(obj, tuple | set | frozenset):
        return list(obj)
    raise UsageError(f"cannot send a value of type {type(obj).__name__}")


def _restore(obj: Any, path: Any, depth: int) -> Any:
    """Turn array maps back into numpy arrays, everywhere in a decoded value, in place.

    `path` is built as nested tuples and only formatted into text for an error message: decoding a belief
    summary visits every value, and formatting a path string for each one cost more than the decoding.
    Containers are updated in place (msgpack made them fresh for us), so only maps and lists are visited,
    never rebuilt.
    """
    if depth > MAX_DEPTH:
        raise ProtocolError(f"{_where(path)}: nested deeper than {MAX_DEPTH} levels")
    if type(obj) is dict:
        if len(obj) == 3 and obj.keys() == _ARRAY_KEYS:
            return decode_array(obj, path)
        items = obj.items()
    else:
        items = enumerate(obj)
    depth += 1
    for k, v in items:
        t = type(v)
        if t is dict or t is list:
            obj[k] = _restore(v, (path, k), depth)
    return obj


# --------------------------------------------------------------------------------------------------
# Frames


class _Packers(threading.local):
    """One msgpack Packer per thread, reused: building one per frame cost a tenth of encoding a belief.
    (A Packer empties its buffer when packing fails, so a refused value never leaks into the next frame.)"""

    def __init__(self) -> None:
        self.packer = msgpack.Packer(default=_default, use_bin_type=True)


_packers = _Packers()


def encode(frame: Mapping[str, Any]) -> bytes:
    """Bytes of one frame (a map with `op`); numpy arrays and torch tensors become array maps."""
    try:
        return _packers.packer.pack(frame)
    except (TypeError, ValueError, OverflowError) as exc:
        raise UsageError(f"cannot encode frame: {exc}") from exc


def decode(data: bytes | str) -> dict[str, Any]:
    """The map in one frame, with arrays restored; raises ProtocolError for anything that is not a map."""
    if isinstance(data, str):
        raise ProtocolError("expected a binary frame holding msgpack, got a text frame")
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several unrelated types for corrupt input
        detail = str(exc) or "not valid msgpack"
        raise ProtocolError(f"undecodable frame ({type(exc).__name__}: {detail})") from exc
    if not isinstance(obj, dict):
        raise ProtocolError(f"frame must be a msgpack map, got {type(obj).__name__}")
    request_id = obj.get("id")
    if not isinstance(request_id, int | str) or isinstance(request_id, bool):
        request_id = None
    try:
        # Only the values: a top-level map is a frame even if it happens to look like an array.
        for k, v in obj.items():
            t = type(v)
            if t is dict or t is list:
                obj[k] = _restore(v, ("frame", k), 1)
        return obj
    except ProtocolError as exc:
        exc.request_id = request_id
        raise


# --------------------------------------------------------------------------------------------------
# JSON frames (rosbridge v2 on text frames): arrays as nested lists, uint8 arrays and bytes as base64


def _json_default(obj: Any) -> Any:
    """json's hook for values it cannot encode itself: arrays, numpy scalars, torch tensors, bytes."""
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(obj, torch.Tensor):
        obj = obj.detach().cpu().numpy()
    if isinstance(obj, np.ndarray):
        if obj.dtype == np.uint8:  # rosbridge sends uint8[] as base64, C order
            return base64.b64encode(obj.tobytes()).decode("ascii")
        if obj.dtype.kind not in "biuf":
            raise UsageError(f"cannot send an array of dtype {obj.dtype} as JSON, expected a real numeric dtype")
        return obj.tolist()  # nested lists, row-major
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, bytes | bytearray):
        return base64.b64encode(obj).decode("ascii")
    if isinstance(obj, tuple | set | frozenset):
        return list(obj)
    raise UsageError(f"cannot send a value of type {type(obj).__name__}")


# allow_nan=False: NaN and infinity are not JSON (encode_json writes null for them). ensure_ascii (the default)
# escapes every non-ASCII character, so a lone surrogate a client sent (valid in JSON text as \\ud800) and that an
# error message echoes still encodes as UTF-8 (found by the fuzz test: it made websockets' send fail).
_json_encoder = json.JSONEncoder(default=_json_default, allow_nan=False, separators=(",", ":"))


def encode_json(frame: Mapping[str, Any]) -> str:
    """Text of one frame as rosbridge JSON; UsageError for values JSON cannot hold (complex arrays, objects).

    NaN and infinity have no JSON form: outgoing ones become `null` (a status with `pose_age_s: inf` before the
    first pose stays readable), so the text is always valid JSON. Incoming ones are refused by `decode_json`."""
    try:
        try:
            return _json_encoder.encode(frame)
        except ValueError:  # what allow_nan=False raises: take the slow path that writes null for them
            return _json_encoder.encode(_nulls(frame))
    except (ValueError, TypeError, OverflowError, RecursionError) as exc:
        raise UsageError(f"cannot encode frame as JSON: {exc}") from exc


def _nulls(obj: Any) -> Any:
    """`obj` with every non-finite float replaced by None (arrays and numpy scalars turned into lists first)."""
    if isinstance(obj, np.ndarray | np.generic) or type(obj).__name__ == "Tensor":
        obj = _json_default(obj)
    if type(obj) is float:
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _nulls(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_nulls(v) for v in obj]
    return obj


def _refuse_constant(name: str) -> Any:
    raise ProtocolError(f"{name} is not a JSON number: NaN and infinity are refused, expected finite numbers")


def _json_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise ProtocolError(f"number {text[:24]} is out of range, expected a finite double")
    return value


def _json_int(text: str) -> int:
    value = int(text) if len(text) <= 21 else None
    if value is None or not -(2**63) <= value < 2**64:
        raise ProtocolError(f"integer {text[:24]} is out of range, expected -2**63 to 2**64 - 1")
    return value


_json_decoder = json.JSONDecoder(parse_float=_json_float, parse_int=_json_int, parse_constant=_refuse_constant)
_JSON_TYPES = {dict: "object", list: "array", str: "string", int: "number", float: "number", bool: "bool"}


def _too_deep(obj: Any, depth: int) -> bool:
    if depth > MAX_DEPTH:
        return True
    values = obj.values() if type(obj) is dict else obj
    return any(type(v) in (dict, list) and _too_deep(v, depth + 1) for v in values)


_JSON_STRING = re.compile(r'"(?:[^"\\]|\\.)*"')
_DEPTH_STEP = np.zeros(256, np.int8)
_DEPTH_STEP[[ord("["), ord("{")]], _DEPTH_STEP[[ord("]"), ord("}")]] = 1, -1


def _nested_too_deep(text: str) -> bool:
    """Whether brackets outside strings nest deeper than MAX_DEPTH, found before json builds anything: a 3 KB
    frame of 1500 nested lists costs the parser 1500 lists, and a flood of them made the garbage collector
    stall an agent's control loop (found by the fuzz test). Few frames have more than MAX_DEPTH brackets at all."""
    if text.count("[") + text.count("{") <= MAX_DEPTH + 1:
        return False
    outside = _JSON_STRING.sub("", text).encode("utf-8", "surrogatepass")
    depth = np.cumsum(_DEPTH_STEP[np.frombuffer(outside, np.uint8)], dtype=np.int64)
    return bool(depth.size) and int(depth.max()) > MAX_DEPTH + 1  # + 1: the frame's own object


def decode_json(data: str) -> dict[str, Any]:
    """The object in one text frame; raises ProtocolError for invalid JSON, NaN/inf, huge numbers, non-objects."""
    if _nested_too_deep(data):
        raise ProtocolError(f"frame: nested deeper than {MAX_DEPTH} levels")
    try:
        obj = _json_decoder.decode(data)
    except ProtocolError:
        raise
    except json.JSONDecodeError as exc:
        raise ProtocolError(
            f"undecodable text frame: expected a binary frame holding msgpack or a text frame holding a JSON "
            f"object, got invalid JSON ({exc})"
        ) from None
    except RecursionError:
        raise ProtocolError(f"frame: nested deeper than {MAX_DEPTH} levels") from None
    if type(obj) is not dict:
        raise ProtocolError(f"frame must be a JSON object, got {_JSON_TYPES.get(type(obj), 'null')}")
    if _too_deep(obj, 0):  # like msgpack: the frame's values start at depth 1
        request_id = obj.get("id")
        raise ProtocolError(
            f"frame: nested deeper than {MAX_DEPTH} levels",
            request_id if type(request_id) in (int, str) else None,
        )
    if obj.get("op") == "subscribe" and obj.get("queue_length") == 0 and type(obj["queue_length"]) is int:
        del obj["queue_length"]  # rosbridge's default 0 ("no queue"): ours keeps the newest one
    return obj


def bare_name(name: str) -> str:
    """A topic or service name without its leading `/` (rosbridge clients write `/belief` for `belief`)."""
    return name[1:] if name[:1] == "/" else name


@dataclass(frozen=True)
class Codec:
    """One wire encoding: msgpack on binary frames, rosbridge JSON on text frames."""

    name: str
    encode: Any  # frame -> bytes | str; UsageError for values it cannot hold
    decode: Any  # bytes | str -> frame; ProtocolError for anything invalid


MSGPACK = Codec("msgpack", encode, decode)
JSON = Codec("json", encode_json, decode_json)


def codec_of(data: bytes | str) -> Codec:
    """The codec of a received frame: text frames are JSON, binary ones msgpack."""
    return JSON if type(data) is str else MSGPACK


# --------------------------------------------------------------------------------------------------
# Typed ops


@dataclass(frozen=True)
class Auth:
    token: str
    id: int | str | None = None


@dataclass(frozen=True)
class Subscribe:
    topic: str
    throttle_rate: float = 0.0  # ms between two messages sent to this client
    queue_length: int = 1
    id: int | str | None = None
    type: str | None = None  # rosbridge's message type; checked against the topic's when given


@dataclass(frozen=True)
class Unsubscribe:
    topic: str
    id: int | str | None = None


@dataclass(frozen=True)
class Advertise:
    topic: str
    type: str
    id: int | str | None = None


@dataclass(frozen=True)
class Unadvertise:
    topic: str
    id: int | str | None = None


@dataclass(frozen=True)
class SetLevel:
    level: str
    id: int | str | None = None


@dataclass(frozen=True)
class Publish:
    topic: str
    msg: Any
    id: int | str | None = None


@dataclass(frozen=True)
class CallService:
    service: str
    args: dict[str, Any] = field(default_factory=dict)
    id: int | str | None = None


@dataclass(frozen=True)
class ServiceResponse:
    service: str
    result: bool
    values: Any = None
    id: int | str | None = None


@dataclass(frozen=True)
class Status:
    level: str
    msg: str
    id: int | str | None = None


Request = Auth | Subscribe | Unsubscribe | Advertise | Unadvertise | Publish | CallService | SetLevel
Reply = Publish | ServiceResponse | Status


def _type_name(value: Any) -> str:
    return "nil" if value is None else type(value).__name__


_MISSING = object()


def _get(frame: Mapping[str, Any], key: str, kind: type | tuple[type, ...], rid: Any, required: bool = True):
    value = frame.get(key, _MISSING)
    if type(value) is kind:  # the common case, checked first: decoded values have exactly their type
        return value
    op = frame.get("op")
    if value is _MISSING:
        if required:
            raise ProtocolError(f"{op}: missing field '{key}'", rid)
        return None
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if isinstance(value, bool) and bool not in kinds:
        raise ProtocolError(f"{op}: field '{key}' must be {_kind_names(kinds)}, got bool", rid)
    if not isinstance(value, kinds):
        raise ProtocolError(f"{op}: field '{key}' must be {_kind_names(kinds)}, got {_type_name(value)}", rid)
    return value


def _kind_names(kinds: tuple[type, ...]) -> str:
    names = {int: "an int", float: "a number", str: "a string", dict: "a map", bool: "a bool", list: "a list"}
    return " or ".join(dict.fromkeys(names.get(k, k.__name__) for k in kinds))


def _name(frame: Mapping[str, Any], key: str, rid: Any) -> str:
    value = _get(frame, key, str, rid)
    if not value or len(value) > MAX_NAME_LENGTH:
        raise ProtocolError(f"{frame['op']}: field '{key}' must be 1 to {MAX_NAME_LENGTH} characters", rid)
    return value


def _frame_id(frame: Mapping[str, Any]) -> int | str | None:
    rid = frame.get("id", _MISSING)
    if type(rid) is int or type(rid) is str:
        return rid
    if rid is _MISSING:
        return None
    if isinstance(rid, bool) or not isinstance(rid, int | str):
        raise ProtocolError(f"field 'id' must be an int or a string, got {_type_name(rid)}")
    return rid


def _op(frame: Mapping[str, Any], accepted: tuple[str, ...], rid: Any, side: str) -> str:
    op = frame.get("op")
    if type(op) is str and op in accepted:
        return op
    if op is None:
        raise ProtocolError("missing field 'op'", rid)
    if not isinstance(op, str):
        raise ProtocolError(f"field 'op' must be a string, got {_type_name(op)}", rid)
    if op not in accepted:
        raise ProtocolError(f"unknown op {op!r} from a {side}, expected one of {', '.join(accepted)}", rid)
    return op


def _parse_auth(frame: Mapping[str, Any], rid: Any) -> Auth:
    if "token" not in frame and "mac" in frame:
        raise ProtocolError(
            'auth: only token auth is supported, send {"op": "auth", "token": ...}; '
            "rosauth mac/client/dest/rand fields are not",
            rid,
        )
    return Auth(_get(frame, "token", str, rid), rid)


def _parse_subscribe(frame: Mapping[str, Any], rid: Any) -> Subscribe:
    throttle = _get(frame, "throttle_rate", (int, float), rid, required=False)
    throttle = 0.0 if throttle is None else float(throttle)
    if not (math.isfinite(throttle) and 0 <= throttle <= MAX_THROTTLE_MS):
        raise ProtocolError(f"subscribe: throttle_rate must be 0 to {MAX_THROTTLE_MS} ms, got {throttle}", rid)
    length = _get(frame, "queue_length", int, rid, required=False)
    length = 1 if length is None else length
    if not 1 <= length <= MAX_QUEUE_LENGTH:
        raise ProtocolError(f"subscribe: queue_length must be 1 to {MAX_QUEUE_LENGTH}, got {length}", rid)
    if frame.get("fragment_size") is not None:
        raise ProtocolError(
            f"subscribe: fragment_size is not supported (messages are never fragmented), "
            f"got {frame['fragment_size']!r}; leave it out",
            rid,
        )
    compression = frame.get("compression")
    if compression is not None and not (type(compression) is str and compression == "none"):
        raise ProtocolError(f"subscribe: compression {compression!r} is not supported, expected 'none'", rid)
    return Subscribe(_name(frame, "topic", rid), throttle, length, rid, _type_field(frame, rid))


def _parse_unsubscribe(frame: Mapping[str, Any], rid: Any) -> Unsubscribe:
    return Unsubscribe(_name(frame, "topic", rid), rid)


def _parse_advertise(frame: Mapping[str, Any], rid: Any) -> Advertise:
    return Advertise(_name(frame, "topic", rid), _type_field(frame, rid, required=True), rid)


def _parse_unadvertise(frame: Mapping[str, Any], rid: Any) -> Unadvertise:
    return Unadvertise(_name(frame, "topic", rid), rid)


def _parse_publish(frame: Mapping[str, Any], rid: Any) -> Publish:
    topic = _name(frame, "topic", rid)
    if "msg" not in frame:
        raise ProtocolError("publish: missing field 'msg'", rid)
    return Publish(topic, frame["msg"], rid)


def _parse_call_service(frame: Mapping[str, Any], rid: Any) -> CallService:
    service = _name(frame, "service", rid)
    args = _get(frame, "args", dict, rid, required=False)
    return CallService(service, {} if args is None else args, rid)


def _parse_set_level(frame: Mapping[str, Any], rid: Any) -> SetLevel:
    level = _get(frame, "level", str, rid)
    if level not in SET_LEVELS:
        raise ProtocolError(f"set_level: level must be one of {', '.join(SET_LEVELS)}, got {level!r}", rid)
    return SetLevel(level, rid)


def _type_field(frame: Mapping[str, Any], rid: Any, required: bool = False) -> str | None:
    kind = _get(frame, "type", str, rid, required=required)
    if required and not kind:
        raise ProtocolError(f"{frame['op']}: field 'type' must be a non-empty string", rid)
    return kind or None


@dataclass(frozen=True)
class Op:
    """One client op on the wire: the fields it may carry (`?` = optional) and its parser.

    The server's per-connection `Session` handles each op in its method `op_<name>` (checked at import there),
    so an op is this entry plus that method; both codecs share them."""

    fields: tuple[str, ...]
    parse: Any  # (frame, request id) -> the typed request; raises ProtocolError


OPS: dict[str, Op] = {
    "auth": Op(("token",), _parse_auth),
    "subscribe": Op(
        ("topic", "type?", "throttle_rate?", "queue_length?", "fragment_size?", "compression?"), _parse_subscribe
    ),
    "unsubscribe": Op(("topic",), _parse_unsubscribe),
    "advertise": Op(("topic", "type"), _parse_advertise),
    "unadvertise": Op(("topic",), _parse_unadvertise),
    "publish": Op(("topic", "msg"), _parse_publish),
    "call_service": Op(("service", "args?"), _parse_call_service),
    "set_level": Op(("level",), _parse_set_level),
}
CLIENT_OPS = tuple(OPS)


frame_id = _frame_id  # the request id of a decoded frame (None when absent); ProtocolError if not int or str


def op_name(frame: Mapping[str, Any], rid: Any = None) -> str:
    """The client op a decoded frame names (a key of `OPS`); ProtocolError otherwise."""
    op = frame.get("op")
    if type(op) is str and op in OPS:
        return op
    return _op(frame, CLIENT_OPS, rid, "client")


def parse_request(frame: Mapping[str, Any]) -> Request:
    """A validated client-to-server op from a decoded frame; raises ProtocolError naming the problem."""
    rid = _frame_id(frame)
    return OPS[_op(frame, CLIENT_OPS, rid, "client")].parse(frame, rid)


def parse_reply(frame: Mapping[str, Any]) -> Reply:
    """A validated server-to-client op from a decoded frame; raises ProtocolError naming the problem."""
    rid = _frame_id(frame)
    op = _op(frame, SERVER_OPS, rid, "server")
    if op == "publish":
        topic = _name(frame, "topic", rid)
        if "msg" not in frame:
            raise ProtocolError("publish: missing field 'msg'", rid)
        return Publish(topic, frame["msg"], rid)
    if op == "service_response":
        return ServiceResponse(_name(frame, "service", rid), _get(frame, "result", bool, rid), frame.get("values"), rid)
    level = _get(frame, "level", str, rid)
    if level not in STATUS_LEVELS:
        raise ProtocolError(f"status: level must be one of {', '.join(STATUS_LEVELS)}, got {level!r}", rid)
    return Status(level, _get(frame, "msg", str, rid), rid)


def to_frame(op: Request | Reply) -> dict[str, Any]:
    """The wire map of a typed op (omitting `id` when it is None)."""
    if isinstance(op, Auth):
        frame: dict[str, Any] = {"op": "auth", "token": op.token}
    elif isinstance(op, Subscribe):
        frame = {"op": "subscribe", "topic": op.topic, "throttle_rate": op.throttle_rate}
        frame["queue_length"] = op.queue_length
        if op.type is not None:
            frame["type"] = op.type
    elif isinstance(op, Advertise):
        frame = {"op": "advertise", "topic": op.topic, "type": op.type}
    elif isinstance(op, Unadvertise):
        frame = {"op": "unadvertise", "topic": op.topic}
    elif isinstance(op, SetLevel):
        frame = {"op": "set_level", "level": op.level}
    elif isinstance(op, Unsubscribe):
        frame = {"op": "unsubscribe", "topic": op.topic}
    elif isinstance(op, Publish):
        frame = {"op": "publish", "topic": op.topic, "msg": op.msg}
    elif isinstance(op, CallService):
        frame = {"op": "call_service", "service": op.service, "args": op.args}
    elif isinstance(op, ServiceResponse):
        frame = {"op": "service_response", "service": op.service, "result": op.result, "values": op.values}
    elif isinstance(op, Status):
        frame = {"op": "status", "level": op.level, "msg": op.msg}
    else:
        raise UsageError(f"not a bridge op: {op!r}")
    if op.id is not None:
        frame["id"] = op.id
    return frame


def status_frame(
    msg: str, level: str = "error", request_id: int | str | None = None, codec: Codec = MSGPACK
) -> bytes | str:
    """Encoded `status` frame: what the server sends back for a problem (or `ok` acknowledgements)."""
    return codec.encode(to_frame(Status(level, msg, request_id)))


# --------------------------------------------------------------------------------------------------
# Message schemas: the checks "NaN where a number is required" and "missing field" need


@dataclass(frozen=True)
class Array:
    """Schema entry for an array field: optional dtype, shape (None = any size on that axis), finiteness."""

    dtype: str | None = None
    shape: tuple[int | None, ...] | None = None
    finite: bool = True


@dataclass(frozen=True)
class Schema:
    """Fields a message (topic msg or service args) must have, by type: float means a finite number.

    Types: `float` (finite int or float), `int`, `bool`, `str`, `bytes`, `list`, `dict`, or an `Array`.
    Fields not named in `required` or `optional` are refused, so a typo never passes silently.
    """

    required: Mapping[str, Any] = field(default_factory=dict)
    optional: Mapping[str, Any] = field(default_factory=dict)

    def check(self, value: Any, where: str, from_json: bool = False) -> dict[str, Any]:
        """`value` if it fits the schema (ints promoted where floats are asked for); else ProtocolError.

        from_json: the value came in a JSON frame, so `Array` fields may arrive as nested lists (uint8 ones
        also as base64 text) and are converted; msgpack senders must send arrays."""
        if not isinstance(value, dict):
            raise ProtocolError(f"{where} must be a map, got {_type_name(value)}")
        unknown = [k for k in value if k not in self.required and k not in self.optional]
        if unknown:
            expected = ", ".join([*self.required, *self.optional]) or "no fields"
            raise ProtocolError(f"{where}: unknown field {unknown[0]!r}, expected {expected}")
        out = dict(value)
        for key, kind in self.required.items():
            if key not in value:
                raise ProtocolError(f"{where}: missing field '{key}'")
            out[key] = _check_value(value[key], kind, f"{where}.{key}", from_json)
        for key, kind in self.optional.items():
            if key in value:
                out[key] = _check_value(value[key], kind, f"{where}.{key}", from_json)
        return out

    def describe(self) -> dict[str, str]:
        """Field name -> type name (for the `list` service)."""
        fields = {k: _describe(v) for k, v in self.required.items()}
        fields.update({f"{k}?": _describe(v) for k, v in self.optional.items()})
        return fields


def _describe(kind: Any) -> str:
    if isinstance(kind, Array):
        shape = "" if kind.shape is None else str(list(kind.shape)).replace("None", "*")
        return f"array{'' if kind.dtype is None else ' ' + kind.dtype}{shape and ' ' + shape}"
    return getattr(kind, "__name__", str(kind))


def _array_from_json(value: list | str, kind: Array, where: str) -> np.ndarray:
    """An array from its JSON form: nested lists in row-major order, or base64 text for uint8."""
    if isinstance(value, str):
        try:
            return np.frombuffer(base64.b64decode(value, validate=True), np.uint8).copy()
        except ValueError as exc:
            raise ProtocolError(f"{where}: not valid base64 for a uint8 array ({exc})") from None
    try:
        arr = np.array(value, dtype=kind.dtype)
    except (ValueError, TypeError, OverflowError) as exc:
        raise ProtocolError(f"{where}: expected nested lists of numbers of equal lengths ({exc})") from None
    if arr.dtype.kind not in "biuf":
        raise ProtocolError(f"{where}: expected nested lists of numbers, got elements of type {arr.dtype}")
    return arr


def _check_value(value: Any, kind: Any, where: str, from_json: bool = False) -> Any:
    if isinstance(kind, Array):
        if from_json and (type(value) is list or (type(value) is str and kind.dtype == "|u1")):
            value = _array_from_json(value, kind, where)
        if not isinstance(value, np.ndarray):
            raise ProtocolError(f"{where} must be an array, got {_type_name(value)}")
        if kind.dtype is not None and value.dtype.str != kind.dtype:
            raise ProtocolError(f"{where} has dtype {value.dtype.str}, expected {kind.dtype}")
        if kind.shape is not None and (
            value.ndim != len(kind.shape)
            or any(want is not None and got != want for got, want in zip(value.shape, kind.shape, strict=True))
        ):
            expected = tuple("*" if n is None else n for n in kind.shape)
            raise ProtocolError(f"{where} has shape {value.shape}, expected {expected}".replace("'", ""))
        if kind.finite and value.dtype.kind in "fc" and not np.isfinite(value).all():
            raise ProtocolError(f"{where} holds NaN or inf, expected finite numbers")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ProtocolError(f"{where} must be a number, got {_type_name(value)}")
        if not math.isfinite(value):
            raise ProtocolError(f"{where} is {value}, expected a finite number")
        return float(value)
    if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
        raise ProtocolError(f"{where} must be an int, got {_type_name(value)}")
    if not isinstance(value, kind):
        raise ProtocolError(f"{where} must be {_kind_names((kind,))}, got {_type_name(value)}")
    return value


# --------------------------------------------------------------------------------------------------
# Request/response matching


class RequestTable:
    """Outstanding requests by id: the client allocates an id, stores what waits for the reply, and matches.

    Holds arbitrary waiter objects (the asyncio client stores futures) with a deadline each, in whatever
    clock the caller uses; knows nothing of how waiters are woken or how time passes. Deadlines let one
    timer serve every request (`expire` at `next_deadline`) instead of arming and cancelling one per call.
    """

    def __init__(self) -> None:
        self._ids = itertools.count(1)
        self._pending: dict[int | str, tuple[str, Any, float]] = {}

    def open(self, kind: str, waiter: Any, deadline: float = math.inf) -> int:
        """Register a request of `kind` (an op name) answered by `deadline`, and return its fresh id."""
        rid = next(self._ids)
        self._pending[rid] = (kind, waiter, deadline)
        return rid

    def match(self, reply: Reply) -> Any | None:
        """The waiter of the request this reply answers (removing it), or None for unsolicited frames."""
        if reply.id is None or isinstance(reply, Publish):
            return None
        entry = self._pending.pop(reply.id, None)
        return None if entry is None else entry[1]

    def cancel(self, rid: int | str) -> None:
        """Forget a request (timed out or abandoned); a late reply then matches nothing."""
        self._pending.pop(rid, None)

    def expire(self, now: float) -> list[tuple[int | str, str, Any]]:
        """`(id, kind, waiter)` of every request whose deadline is not after `now`, forgetting them."""
        due = [(rid, kind, waiter) for rid, (kind, waiter, deadline) in self._pending.items() if deadline <= now]
        for rid, _, _ in due:
            del self._pending[rid]
        return due

    def next_deadline(self) -> float | None:
        """The earliest deadline still pending, or None when no request has one."""
        deadline = min((entry[2] for entry in self._pending.values()), default=math.inf)
        return None if deadline == math.inf else deadline

    def drain(self) -> list[Any]:
        """Every waiter still outstanding, forgetting them all (the connection was lost)."""
        waiters = [entry[1] for entry in self._pending.values()]
        self._pending.clear()
        return waiters

    def __len__(self) -> int:
        return len(self._pending)
