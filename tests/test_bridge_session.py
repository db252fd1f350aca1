"""The server's per-connection protocol without sockets: auth, subscriptions, queues, throttle, handler work.

`Session` is pure (frames in with `receive(data, now)`, frames out with `frames_to_send(now)`), so its policy is
tested here with a made-up clock; the socket tests (test_bridge_server.py, test_bridge_json.py) keep the wire."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest

from bridge import protocol as p
from bridge.errors import ProtocolError, ServiceError
from bridge.session import CONTROL_LIMIT, MAX_IN_FLIGHT, Close, Endpoint, Service, Session, Topic


def endpoint(token: str | None = None, public_read: bool = False) -> Endpoint:
    ep = Endpoint(token, public_read)
    ep.add_topic(Topic("belief", "steinswarm/BeliefSummary", False, None, None, ""))
    ep.commands = []
    ep.add_topic(Topic("cmd", "twist", True, ep.commands.append, p.Schema({"vx": float}), ""))
    ep.add_service(Service("echo", lambda a: {"echo": a}, False, None, "", "steinswarm/Echo"))
    ep.add_service(Service("goal", lambda a: {"ok": a["x"]}, True, p.Schema({"x": float}), "", "steinswarm/Goal"))

    async def slow(args):
        return {"slow": True}

    ep.add_service(Service("slow", slow, False, None, "", "steinswarm/Slow"))
    return ep


def decoded(frames: list) -> list:
    return [f if isinstance(f, Close) else p.codec_of(f).decode(f) for f in frames]


def send(session: Session, frame: dict, now: float = 0.0, codec: p.Codec = p.MSGPACK) -> list:
    """Feed one frame, return the decoded replies due at `now`."""
    assert session.receive(codec.encode(frame), now) == []
    return decoded(session.frames_to_send(now))


def test_call_answers_in_the_codec_of_the_request():
    """A msgpack call gets a binary reply, a JSON call a text reply, on one session."""
    s = Session(endpoint())
    s.receive(p.encode({"op": "call_service", "service": "echo", "args": {"a": 1}, "id": 1}), 0.0)
    s.receive(json.dumps({"op": "call_service", "service": "/echo", "args": {"a": 2}, "id": "j"}), 0.0)
    binary, text = s.frames_to_send(0.0)
    assert isinstance(binary, bytes) and p.decode(binary)["values"] == {"echo": {"a": 1}}
    assert json.loads(text) == {
        "op": "service_response",
        "service": "/echo",
        "result": True,
        "values": {"echo": {"a": 2}},
        "id": "j",
    }


def test_wrong_token_queues_error_then_close_and_ignores_the_rest():
    """A wrong token: a status error, then Close(4001); later frames are not read."""
    s = Session(endpoint(token="k"))
    s.receive(p.encode({"op": "auth", "token": "nope", "id": 1}), 0.0)
    s.receive(p.encode({"op": "call_service", "service": "echo", "id": 2}), 0.0)
    status, close = decoded(s.frames_to_send(0.0))
    assert status["msg"] == "auth failed: wrong token" and status["id"] == 1
    assert close == Close(p.CLOSE_AUTH_FAILED, "auth failed") and s.closing


def test_commands_need_auth_reads_need_it_without_public_read():
    """Commanding ops are refused before auth and work after it; reads depend on public_read."""
    s = Session(endpoint(token="k"))
    (refused,) = send(s, {"op": "call_service", "service": "echo", "id": 1})
    assert refused["msg"] == "not authenticated: send auth with the token before call_service 'echo'"
    s = Session(endpoint(token="k", public_read=True))
    assert send(s, {"op": "call_service", "service": "echo", "id": 1})[0]["result"] is True
    (refused,) = send(s, {"op": "call_service", "service": "goal", "args": {"x": 1}, "id": 2})
    assert refused["level"] == "error" and "before call_service 'goal'" in refused["msg"]
    assert send(s, {"op": "auth", "token": "k", "id": 3})[0]["msg"] == "ok"
    assert send(s, {"op": "call_service", "service": "goal", "args": {"x": 1}, "id": 4})[0]["values"] == {"ok": 1.0}


def test_keep_newest_queue_throttle_and_next_wakeup():
    """A subscription keeps the newest queue_length frames and spaces them by throttle_rate."""
    ep = endpoint()
    s = Session(ep)
    send(s, {"op": "subscribe", "topic": "belief", "queue_length": 2, "throttle_rate": 100, "id": 1})
    cache: dict = {}
    for i in range(5):
        assert s.offer("belief", i, cache) == 0.0  # never sent: due at once
        cache.clear()
    assert s.subs["belief"].dropped == 3
    assert [f["msg"] for f in decoded(s.frames_to_send(10.0))] == [3]
    assert s.frames_to_send(10.05) == [] and s.next_wakeup() == pytest.approx(10.1)
    sent = s.frames_to_send(10.1)
    assert [f["msg"] for f in decoded(sent)] == [4]
    assert s.next_wakeup() is None
    assert s.offer("belief", 5, {}) == pytest.approx(10.2)  # due when the throttle allows
    topic = ep.topics["belief"]  # the endpoint counts what all its sessions sent of each topic
    assert topic.sent_frames == 2 and topic.sent_bytes == 2 * len(sent[0])


def test_subscribing_again_replaces_the_parameters():
    """A second subscribe to the same topic (with or without the leading slash) replaces the first."""
    s = Session(endpoint())
    send(s, {"op": "subscribe", "topic": "belief", "queue_length": 5})
    send(s, {"op": "subscribe", "topic": "/belief", "queue_length": 1, "throttle_rate": 50})
    assert list(s.subs) == ["belief"]
    sub = s.subs["belief"]
    assert (sub.name, sub.queue.maxlen, sub.throttle_s) == ("/belief", 1, 0.05)


def test_json_and_msgpack_subscriptions_share_one_encoding_each():
    """One publish is encoded once per codec and spelling, shared by every session subscribed that way."""
    ep = endpoint()
    sessions = [Session(ep) for _ in range(3)]
    send(sessions[0], {"op": "subscribe", "topic": "belief"})
    send(sessions[1], {"op": "subscribe", "topic": "/belief"}, codec=p.JSON)
    send(sessions[2], {"op": "subscribe", "topic": "/belief"}, codec=p.JSON)
    cache: dict = {}
    msg = {"positions": np.arange(6, dtype=np.float32).reshape(3, 2), "img": np.array([1, 2, 255], np.uint8)}
    assert all(s.offer("belief", msg, cache) is not None for s in sessions)
    assert Session(ep).offer("belief", msg, cache) is None  # not subscribed
    assert len(cache) == 2
    (binary,), (text1,), (text2,) = (s.frames_to_send(0.0) for s in sessions)
    assert text1 is text2
    np.testing.assert_array_equal(p.decode(binary)["msg"]["positions"], msg["positions"])
    assert json.loads(text1) == {
        "op": "publish",
        "topic": "/belief",
        "msg": {"positions": [[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]], "img": "AQL/"},
    }


def test_replies_pause_reading_and_async_handlers_are_pending_work():
    """CONTROL_LIMIT unsent replies or MAX_IN_FLIGHT running handlers pause the session; finish queues replies."""
    s = Session(endpoint())
    for i in range(CONTROL_LIMIT):
        assert not s.paused
        s.receive(p.encode({"op": "call_service", "service": "echo", "id": i}), 0.0)
    assert s.paused
    s.frames_to_send(0.0)
    pending = []
    for i in range(MAX_IN_FLIGHT):
        assert not s.paused
        pending += s.receive(p.encode({"op": "call_service", "service": "slow", "id": i}), 0.0)
    assert s.paused and len(pending) == MAX_IN_FLIGHT and s.frames_to_send(0.0) == []
    for work in pending:
        work.awaitable.close()  # not run here: the pump would await it
    s.finish(pending[0], {"slow": True})
    s.finish(pending[1], None, ServiceError("busy"))
    s.finish(pending[2], None, ProtocolError("args for slow: bad"))
    s.finish(pending[3], None, RuntimeError("bug"))
    assert not s.paused
    ok, failed, refused, crashed = decoded(s.frames_to_send(0.0))
    assert ok["values"] == {"slow": True} and ok["id"] == 0
    assert failed["result"] is False and failed["values"] == {"error": "busy"}
    assert refused["op"] == "status" and refused["msg"] == "args for slow: bad" and refused["id"] == 2
    assert crashed["values"] == {"error": "internal error: RuntimeError: bug"}


def test_set_level_filters_statuses_and_json_defaults_to_errors():
    """JSON sessions get only error statuses until set_level asks for more (like rosbridge); msgpack gets all."""
    s = Session(endpoint())
    assert send(s, {"op": "subscribe", "topic": "belief", "id": 1}, codec=p.JSON) == []
    assert send(s, {"op": "unsubscribe", "topic": "nope", "id": 2}, codec=p.JSON) == []
    assert send(s, {"op": "subscribe", "topic": "bleief", "id": 3}, codec=p.JSON)[0]["level"] == "error"
    assert send(s, {"op": "set_level", "level": "info", "id": 4}, codec=p.JSON)[0]["msg"] == "ok"
    (warning,) = send(s, {"op": "unsubscribe", "topic": "nope", "id": 5}, codec=p.JSON)
    assert warning == {"op": "status", "level": "warning", "msg": "not subscribed to 'nope'", "id": 5}
    send(s, {"op": "set_level", "level": "none"})
    assert send(s, {"op": "subscribe", "topic": "bleief", "id": 6}) == []


def test_json_call_refusal_also_answers_with_a_failed_service_response():
    """A refused JSON call_service gets the status error and a service_response result false (what roslibpy
    waits for); the msgpack one gets only the status, as before."""
    s = Session(endpoint(token="k"))
    status, response = send(s, {"op": "call_service", "service": "/goal", "args": {"x": 1}, "id": "c1"}, codec=p.JSON)
    text = "not authenticated: send auth with the token before call_service '/goal'"
    assert status == {"op": "status", "level": "error", "msg": text, "id": "c1"}
    assert response == {
        "op": "service_response",
        "service": "/goal",
        "result": False,
        "values": {"error": text},
        "id": "c1",
    }
    assert [f["op"] for f in send(s, {"op": "call_service", "service": "goal", "id": 2})] == ["status"]


def test_json_publish_goes_through_the_schema_and_advertise_checks_the_type():
    """advertise is accepted for a writable topic of the same type; a JSON publish is schema-checked."""
    ep = endpoint()
    s = Session(ep)
    send(s, {"op": "set_level", "level": "info"}, codec=p.JSON)
    assert send(s, {"op": "advertise", "topic": "/cmd", "type": "twist", "id": 1}, codec=p.JSON)[0]["msg"] == "ok"
    (wrong,) = send(s, {"op": "advertise", "topic": "/cmd", "type": "std_msgs/String", "id": 2}, codec=p.JSON)
    assert wrong["msg"] == "advertise: topic '/cmd' has type twist, got type 'std_msgs/String'"
    (ro,) = send(s, {"op": "advertise", "topic": "belief", "type": "steinswarm/BeliefSummary", "id": 3}, codec=p.JSON)
    assert ro["msg"] == "topic 'belief' is read-only"
    assert send(s, {"op": "publish", "topic": "/cmd", "msg": {"vx": 2}, "id": 4}, codec=p.JSON)[0]["msg"] == "ok"
    (bad,) = send(s, {"op": "publish", "topic": "/cmd", "msg": {"vx": "fast"}, "id": 5}, codec=p.JSON)
    assert bad["msg"] == "msg for cmd.vx must be a number, got str"
    assert ep.commands == [{"vx": 2.0}]
    assert send(s, {"op": "unadvertise", "topic": "/cmd", "id": 6}, codec=p.JSON)[0]["msg"] == "ok"
    assert send(s, {"op": "unadvertise", "topic": "/cmd", "id": 7}, codec=p.JSON)[0]["level"] == "warning"


def test_every_wire_op_has_a_handler():
    """The op table and the session agree: each op of protocol.OPS is handled by Session.op_<name>."""
    assert set(p.OPS) == {"auth", "subscribe", "unsubscribe", "advertise", "unadvertise", "publish"} | {
        "call_service",
        "set_level",
    }
    for name in p.OPS:
        assert callable(getattr(Session, f"op_{name}"))


def test_session_and_errors_import_no_asyncio_websockets_or_torch():
    """The per-connection protocol and the error module are pure: no asyncio, websockets or torch."""
    import subprocess
    import sys
    from pathlib import Path

    code = (
        "import sys, bridge.session, bridge.errors, bridge.services; "
        "print(sorted(m for m in ('torch', 'asyncio', 'websockets') if m in sys.modules))"
    )
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_every_bridge_error_derives_from_one_root():
    """All bridge errors live in bridge.errors under BridgeError (a SteinswarmError); the old names re-export."""
    from bridge import client, errors, server
    from steinswarm.errors import SteinswarmError

    names = ["ProtocolError", "UsageError", "ServiceError", "ConnectionLost", "RequestTimeout", "RequestRefused"]
    for name in [*names, "ServiceFailed"]:
        cls = getattr(errors, name)
        assert issubclass(cls, errors.BridgeError) and issubclass(cls, SteinswarmError)
    assert p.BridgeError is errors.BridgeError and p.ProtocolError is errors.ProtocolError
    assert server.ServiceError is errors.ServiceError and client.ConnectionLost is errors.ConnectionLost


def test_client_session_numbers_requests_and_classifies_frames():
    """The client end: fresh ids, replies matched to their waiter once, publishes and strays told apart,
    deadlines expiring, and every waiter handed back when the connection is lost."""
    from bridge.session import ClientSession

    c = ClientSession()
    rid, data = c.request({"op": "call_service", "service": "time", "args": {}}, "w1", deadline=5.0)
    assert p.decode(data) == {"op": "call_service", "service": "time", "args": {}, "id": rid}
    rid2, _ = c.request({"op": "subscribe", "topic": "belief"}, "w2", deadline=3.0)
    assert rid2 != rid and c.outstanding == 2 and c.next_deadline() == 3.0
    reply = p.encode({"op": "service_response", "service": "time", "result": True, "values": 1, "id": rid})
    assert c.receive(reply)[0::2] == ("reply", "w1")
    assert c.receive(reply)[0] == "unsolicited"  # a second answer to the same id matches nothing
    assert c.receive(p.encode({"op": "publish", "topic": "belief", "msg": 2}))[0] == "publish"
    assert c.receive(json.dumps({"op": "status", "level": "error", "msg": "x"}))[0] == "unsolicited"
    with pytest.raises(ProtocolError, match="unknown op 'auth' from a server"):
        c.receive(p.encode({"op": "auth", "token": "k"}))
    assert c.expire(2.9) == [] and c.expire(3.0) == [(rid2, "subscribe", "w2")]
    c.request({"op": "call_service", "service": "x"}, "w3", deadline=9.0)
    assert c.lost() == ["w3"] and c.outstanding == 0
    with pytest.raises(p.UsageError):
        c.request({"op": "publish", "topic": "t", "msg": object()}, "w4", deadline=1.0)
    assert c.outstanding == 0  # a frame that cannot be encoded leaves no request behind


def test_json_lists_and_base64_fill_array_fields_of_a_schema():
    """In JSON, an Array field takes nested lists (and base64 for uint8) and the handler gets numpy arrays;
    ragged lists, wrong shapes and NaN-free checks give the usual errors; msgpack still needs real arrays."""
    ep = Endpoint()
    got: list = []
    schema = p.Schema({"path": p.Array("<f4", (None, 2)), "mask": p.Array("|u1", (None,))})
    ep.add_topic(Topic("path", "steinswarm/Path", True, got.append, schema, ""))
    s = Session(ep)
    send(s, {"op": "set_level", "level": "info"}, codec=p.JSON)
    msg = {"path": [[0, 1], [2.5, 3]], "mask": base64.b64encode(bytes([1, 0, 255])).decode()}
    assert send(s, {"op": "publish", "topic": "/path", "msg": msg, "id": 1}, codec=p.JSON)[0]["msg"] == "ok"
    np.testing.assert_array_equal(got[0]["path"], np.array([[0, 1], [2.5, 3]], np.float32))
    assert got[0]["path"].dtype == np.float32 and got[0]["mask"].tolist() == [1, 0, 255]
    cases = [
        ({**msg, "path": [[0, 1], [2]]}, "msg for path.path: expected nested lists of numbers of equal lengths"),
        ({**msg, "path": [0, 1, 2]}, "msg for path.path has shape (3,), expected (*, 2)"),
        ({**msg, "path": [["a", "b"]]}, "msg for path.path: expected nested lists of numbers"),
        ({**msg, "mask": "not base64!"}, "msg for path.mask: not valid base64 for a uint8 array"),
    ]
    for value, message in cases:
        (reply,) = send(s, {"op": "publish", "topic": "path", "msg": value, "id": 2}, codec=p.JSON)
        assert reply["level"] == "error" and message in reply["msg"], reply
    (reply,) = send(s, {"op": "publish", "topic": "path", "msg": msg, "id": 3})  # msgpack: lists are not arrays
    assert reply["msg"] == "msg for path.path must be an array, got list"
    assert len(got) == 1
