"""The bridge protocol core without sockets: frames, arrays, validation, schemas, request matching."""

from __future__ import annotations

import contextlib
import math
import subprocess
import sys
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge import protocol as p

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("dtype", ["<f4", "<f8", "<i4", "<i8", "|u1", "|b1", "<i2", "<f2"])
def test_array_round_trip_keeps_dtype_shape_and_values(dtype):
    """Arrays of every supported dtype decode to equal numpy arrays of the same dtype and shape."""
    rng = np.random.default_rng(0)
    arr = (rng.standard_normal((3, 4, 2)) * 10).astype(dtype)
    out = p.decode(p.encode({"op": "publish", "topic": "t", "msg": {"a": arr}}))["msg"]["a"]
    assert out.dtype == arr.dtype and out.shape == arr.shape
    np.testing.assert_array_equal(out, arr)
    out[0, 0, 0] = 1  # writable (torch.from_numpy would warn on read-only arrays)


def test_array_wire_map_is_little_endian_c_order():
    """A big-endian, non-contiguous array travels as '<f4', C-order little-endian bytes."""
    arr = np.arange(6, dtype=">f4").reshape(2, 3).T  # 3 x 2 view, big-endian
    wire = msgpack.unpackb(p.encode({"x": arr}))["x"]
    assert wire["dtype"] == "<f4" and wire["shape"] == [3, 2]
    assert wire["data"] == np.ascontiguousarray(arr, dtype="<f4").tobytes()


def test_torch_tensor_encodes_as_array():
    """A torch tensor (when torch is loaded) encodes like the numpy array it holds."""
    torch = pytest.importorskip("torch")
    t = torch.arange(12, dtype=torch.float32).reshape(3, 4)
    out = p.decode(p.encode({"op": "publish", "topic": "t", "msg": t}))["msg"]
    np.testing.assert_array_equal(out, t.numpy())


def test_protocol_module_does_not_import_torch_asyncio_or_websockets():
    """Importing bridge.protocol pulls in none of torch, asyncio, websockets."""
    code = (
        "import sys, bridge.protocol; print(sorted(m for m in ('torch', 'asyncio', 'websockets') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_bridge_package_does_not_import_torch():
    """Server, client, CLI and LCM exposure all import without torch."""
    modules = "bridge.server, bridge.client, bridge.cli, bridge.lcm_topics"
    code = f"import sys, {modules}; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def _array(dtype="<f4", shape=(2, 3), nbytes=None):
    n = math.prod(shape) * np.dtype(dtype).itemsize if nbytes is None else nbytes
    return {"dtype": dtype, "shape": list(shape), "data": b"\0" * n}


@pytest.mark.parametrize(
    ("obj", "message"),
    [
        (_array(nbytes=23), "23 bytes do not match dtype <f4 and shape [2, 3] (expected 24 bytes)"),
        (_array(dtype="|O"), "dtype '|O' is not supported"),
        (_array(dtype=">f4"), "dtype '>f4' is not supported"),
        ({"dtype": "<f4", "shape": [-1], "data": b""}, "shape must be a list of non-negative ints"),
        ({"dtype": "<f4", "shape": "2", "data": b""}, "shape must be a list of non-negative ints"),
        ({"dtype": "<f4", "shape": [1], "data": "abcd"}, "data must be bytes, got str"),
        ({"dtype": "<f4", "shape": [2**63, 0], "data": b""}, "is not a valid array shape"),  # past numpy's limits
        ({"dtype": "<f4", "shape": [1] * 70, "data": b"\0" * 4}, "is not a valid array shape"),  # too many axes
    ],
)
def test_bad_array_maps_are_refused_naming_the_problem(obj, message):
    """Array maps with mismatched bytes, odd dtypes or bad shapes raise ProtocolError saying why."""
    data = msgpack.packb({"op": "publish", "topic": "t", "id": 7, "msg": {"a": obj}})
    with pytest.raises(p.ProtocolError, match=r"frame\.msg\.a: ") as info:
        p.decode(data)
    assert message in str(info.value)
    assert info.value.request_id == 7


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"\xc1", "undecodable frame"),
        (b"\x92\x01", "undecodable frame"),  # truncated array
        (msgpack.packb([1, 2]), "frame must be a msgpack map, got list"),
        (msgpack.packb(3), "frame must be a msgpack map, got int"),
        (msgpack.packb({1: 2}), "undecodable frame"),  # non-string key
        ("{}", "expected a binary frame holding msgpack, got a text frame"),
    ],
)
def test_undecodable_frames_raise_protocol_error(data, message):
    """Bytes that are not one msgpack map raise ProtocolError (never another exception)."""
    with pytest.raises(p.ProtocolError, match=message):
        p.decode(data)


def test_frame_shaped_like_an_array_is_still_a_frame():
    """A top-level map with dtype/shape/data keys is a frame (missing op), not an array (fuzz regression)."""
    frame = p.decode(msgpack.packb({"dtype": "<f4", "shape": [0], "data": b""}))
    with pytest.raises(p.ProtocolError, match="missing field 'op'"):
        p.parse_request(frame)


def test_deep_nesting_is_refused():
    """A frame nested deeper than MAX_DEPTH is refused instead of recursing without end."""
    value: object = 1
    for _ in range(p.MAX_DEPTH + 5):
        value = [value]
    with pytest.raises(p.ProtocolError, match="nested deeper than"):
        p.decode(msgpack.packb({"op": "publish", "topic": "t", "msg": value}))


@pytest.mark.parametrize(
    ("frame", "message"),
    [
        ({"id": 1}, "missing field 'op'"),
        ({"op": 3}, "field 'op' must be a string, got int"),
        ({"op": "fly"}, "unknown op 'fly' from a client, expected one of auth, subscribe"),
        ({"op": "service_response", "service": "x", "result": True}, "unknown op 'service_response'"),
        ({"op": "subscribe"}, "subscribe: missing field 'topic'"),
        ({"op": "subscribe", "topic": 5}, "subscribe: field 'topic' must be a string, got int"),
        ({"op": "subscribe", "topic": ""}, "subscribe: field 'topic' must be 1 to 256 characters"),
        (
            {"op": "subscribe", "topic": "t", "throttle_rate": "x"},
            "throttle_rate' must be an int or a number",
        ),
        ({"op": "subscribe", "topic": "t", "throttle_rate": math.nan}, "throttle_rate must be 0 to"),
        ({"op": "subscribe", "topic": "t", "throttle_rate": -5}, "throttle_rate must be 0 to"),
        ({"op": "subscribe", "topic": "t", "queue_length": 0}, "queue_length must be 1 to 100, got 0"),
        ({"op": "subscribe", "topic": "t", "queue_length": 10**6}, "queue_length must be 1 to 100"),
        ({"op": "subscribe", "topic": "t", "queue_length": True}, "queue_length' must be an int, got bool"),
        ({"op": "publish", "topic": "t"}, "publish: missing field 'msg'"),
        ({"op": "call_service"}, "call_service: missing field 'service'"),
        ({"op": "call_service", "service": "s", "args": [1]}, "field 'args' must be a map, got list"),
        ({"op": "auth"}, "auth: missing field 'token'"),
        ({"op": "auth", "token": None}, "field 'token' must be a string, got nil"),
        ({"op": "unsubscribe", "topic": ["t"]}, "field 'topic' must be a string, got list"),
        ({"op": "auth", "token": "x", "id": 1.5}, "field 'id' must be an int or a string, got float"),
    ],
)
def test_invalid_requests_name_the_problem(frame, message):
    """Every malformed client op raises ProtocolError whose text names the field and what arrived."""
    with pytest.raises(p.ProtocolError) as info:
        p.parse_request(frame)
    assert message in str(info.value)


def test_request_id_is_kept_on_validation_errors():
    """A ProtocolError carries the offending request's id so the status reply can echo it."""
    with pytest.raises(p.ProtocolError) as info:
        p.parse_request({"op": "subscribe", "id": "q1"})
    assert info.value.request_id == "q1"


def test_valid_requests_parse_with_defaults():
    """Valid ops parse into typed requests; subscribe defaults to no throttle and queue_length 1."""
    assert p.parse_request({"op": "subscribe", "topic": "t"}) == p.Subscribe("t", 0.0, 1)
    assert p.parse_request({"op": "call_service", "service": "s", "id": 4}) == p.CallService("s", {}, 4)
    assert p.parse_request({"op": "publish", "topic": "t", "msg": None}) == p.Publish("t", None)
    for op in [
        p.Auth("k", 1),
        p.Subscribe("t", 50.0, 3, "a"),
        p.Unsubscribe("t"),
        p.CallService("s", {"x": 1}),
    ]:
        assert p.parse_request(p.decode(p.encode(p.to_frame(op)))) == op


def test_replies_parse_and_round_trip():
    """Server ops round-trip through the wire; a bad status level is refused."""
    for op in [p.ServiceResponse("s", True, {"a": 1}, 3), p.Status("warning", "w", "x"), p.Publish("t", [1])]:
        assert p.parse_reply(p.decode(p.encode(p.to_frame(op)))) == op
    with pytest.raises(p.ProtocolError, match="level must be one of info, warning, error, got 'fatal'"):
        p.parse_reply({"op": "status", "level": "fatal", "msg": "x"})
    with pytest.raises(p.ProtocolError, match="unknown op 'auth' from a server"):
        p.parse_reply({"op": "auth", "token": "x"})


def test_schema_checks_numbers_fields_and_arrays():
    """Schemas refuse NaN/inf, missing, mistyped, unknown fields, arrays of wrong shape or dtype."""
    schema = p.Schema({"vx": float, "n": int, "traj": p.Array("<f4", (None, 2))}, {"note": str})
    good = {"vx": 1, "n": 2, "traj": np.zeros((5, 2), np.float32)}
    out = schema.check(good, "msg")
    assert out["vx"] == 1.0 and isinstance(out["vx"], float)
    cases = [
        ({**good, "vx": math.nan}, "msg.vx is nan, expected a finite number"),
        ({**good, "vx": math.inf}, "msg.vx is inf, expected a finite number"),
        ({**good, "vx": "fast"}, "msg.vx must be a number, got str"),
        ({**good, "vx": True}, "msg.vx must be a number, got bool"),
        ({"n": 2, "traj": good["traj"]}, "msg: missing field 'vx'"),
        ({**good, "n": 2.5}, "msg.n must be an int, got float"),
        ({**good, "vz": 0.0}, "msg: unknown field 'vz', expected vx, n, traj, note"),
        ({**good, "traj": np.zeros((5, 3), np.float32)}, "msg.traj has shape (5, 3), expected (*, 2)"),
        ({**good, "traj": np.zeros((5, 2), np.float64)}, "msg.traj has dtype <f8, expected <f4"),
        ({**good, "traj": np.full((5, 2), np.nan, np.float32)}, "msg.traj holds NaN or inf"),
        ({**good, "traj": [[0, 0]]}, "msg.traj must be an array, got list"),
        ({**good, "note": 3}, "msg.note must be a string, got int"),
        ([1], "msg must be a map, got list"),
    ]
    for value, message in cases:
        with pytest.raises(p.ProtocolError) as info:
            schema.check(value, "msg")
        assert message in str(info.value), (message, str(info.value))


def test_request_table_matches_replies_by_id():
    """Replies wake the waiter of the id they echo; unknown, cancelled ids and publishes match nothing."""
    table = p.RequestTable()
    a, b = table.open("call_service", "A"), table.open("subscribe", "B")
    assert a != b
    assert table.match(p.ServiceResponse("s", True, None, b)) == "B"
    assert table.match(p.ServiceResponse("s", True, None, b)) is None  # answered once
    assert table.match(p.Publish("t", 1, a)) is None
    assert table.match(p.Status("error", "x", 999)) is None
    table.cancel(a)
    assert table.match(p.Status("error", "x", a)) is None
    c = table.open("auth", "C")
    assert table.drain() == ["C"] and len(table) == 0 and c > b


def test_request_table_expires_requests_by_deadline():
    """Requests past their deadline expire once, in any clock; the next deadline is the earliest pending one."""
    table = p.RequestTable()
    assert table.next_deadline() is None
    a = table.open("call_service", "A", deadline=10.0)
    b = table.open("call_service", "B", deadline=5.0)
    c = table.open("subscribe", "C")  # no deadline
    assert table.next_deadline() == 5.0
    assert table.expire(4.9) == []
    assert table.expire(5.0) == [(b, "call_service", "B")]
    assert table.expire(5.0) == [] and table.next_deadline() == 10.0
    assert table.match(p.ServiceResponse("s", True, None, b)) is None  # a late reply matches nothing
    table.cancel(a)
    assert table.next_deadline() is None and table.expire(1e9) == [] and len(table) == 1
    assert table.match(p.Status("info", "ok", c)) == "C"


def test_encode_refuses_unsendable_values():
    """Encoding an object dtype or an arbitrary object is an API misuse (UsageError), not a crash."""
    with pytest.raises(p.UsageError, match="cannot send an array of dtype object"):
        p.encode({"a": np.array([object()])})
    with pytest.raises(p.UsageError, match="cannot send a value of type"):
        p.encode({"a": object()})


msgpack_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=16),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4),
    max_leaves=12,
)
frames = st.fixed_dictionaries(
    {"op": st.sampled_from([*p.CLIENT_OPS, "status", "x"]) | msgpack_values},
    optional={
        "id": msgpack_values,
        "topic": msgpack_values,
        "service": msgpack_values,
        "msg": msgpack_values,
        "args": msgpack_values,
        "token": msgpack_values,
        "throttle_rate": msgpack_values,
        "queue_length": msgpack_values,
    },
)


@settings(max_examples=200, deadline=None)
@given(frames)
def test_parse_request_raises_only_protocol_errors(frame):
    """Any map of msgpack values either parses or raises ProtocolError; nothing else escapes."""
    try:
        data = msgpack.packb(frame)
    except (OverflowError, ValueError):
        return
    with contextlib.suppress(p.ProtocolError):
        p.parse_request(p.decode(data))


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=64))
def test_decode_of_random_bytes_raises_only_protocol_errors(data):
    """Random bytes decode to a map or raise ProtocolError; nothing else escapes."""
    with contextlib.suppress(p.ProtocolError):
        p.decode(data)
