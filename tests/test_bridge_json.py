"""rosbridge v2 JSON on text frames, spoken with a raw websocket and the json module: every op, rosapi, auth,
bad input, limits, both encodings on one server at once, and 10,000 fuzzed JSON frames against a live agent."""

from __future__ import annotations

import asyncio
import base64
import json
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed

from agent.config import AgentConfig
from bridge import protocol as p
from bridge.client import BridgeClient
from tests.bridge_helpers import UNIT, assert_alive, raw_connect, recv, send
from tests.test_agent_live import _run_agent
from tests.test_bridge_server import make_server

pytestmark = pytest.mark.timeout(120)
HERE = Path(__file__).resolve().parent


async def jrecv(ws, timeout: float = 20 * UNIT) -> dict:
    """The next frame, which must be a text frame holding a JSON object."""
    data = await asyncio.wait_for(ws.recv(), timeout)
    assert isinstance(data, str), f"expected a text frame, got {data!r}"
    return json.loads(data)


async def jrpc(ws, frame: dict | str, want_id=None) -> dict:
    """Send a JSON frame; return the next reply that is not a publish (with `want_id`: the one with that id)."""
    await ws.send(frame if isinstance(frame, str) else json.dumps(frame))
    while True:
        reply = await jrecv(ws)
        if reply["op"] != "publish" and (want_id is None or reply.get("id") == want_id):
            return reply


async def jalive(ws) -> None:
    """The connection still answers a valid JSON request (skipping whatever came before)."""
    reply = await jrpc(ws, {"op": "call_service", "service": "/time", "id": "alive"}, want_id="alive")
    assert reply["op"] == "service_response" and reply["result"] is True


@pytest.fixture
async def served():
    server, received = make_server(token="s3cret", public_read=True)
    await server.start()
    yield server, received
    await server.stop()


async def test_rosapi_services_list_names_with_slash_and_our_types(served):
    """/rosapi/topics, services, topic_type, service_type, get_time and nodes answer as rosapi does."""
    server, _ = served
    async with await raw_connect(server.url) as ws:
        topics = await jrpc(ws, {"op": "call_service", "service": "/rosapi/topics", "args": {}, "id": "t"})
        assert topics["id"] == "t" and topics["result"] is True and topics["service"] == "/rosapi/topics"
        assert topics["values"] == {"topics": ["/belief", "/cmd"], "types": ["steinswarm/Belief", "twist"]}
        services = (await jrpc(ws, {"op": "call_service", "service": "/rosapi/services", "id": 1}))["values"]
        assert {"/goal", "/echo", "/list", "/info", "/time", "/rosapi/topic_type"} <= set(services["services"])
        kind = await jrpc(ws, {"op": "call_service", "service": "/rosapi/topic_type", "args": {"topic": "/cmd"}})
        assert kind["values"] == {"type": "twist"}
        kind = await jrpc(ws, {"op": "call_service", "service": "rosapi/service_type", "args": {"service": "/goal"}})
        assert kind["values"] == {"type": "steinswarm/Goal"}
        missing = await jrpc(ws, {"op": "call_service", "service": "/rosapi/topic_type", "args": {"topic": "/x"}})
        assert missing["result"] is False and missing["values"] == {"error": "unknown topic '/x'"}
        before = time.time()
        stamp = (await jrpc(ws, {"op": "call_service", "service": "/rosapi/get_time"}))["values"]["time"]
        assert before - 1 < stamp["secs"] + stamp["nsecs"] / 1e9 < time.time() + 1
        nodes = await jrpc(ws, {"op": "call_service", "service": "/rosapi/nodes"})
        assert nodes["values"] == {"nodes": ["/steinswarm_robot_7"]}
        listing = (await jrpc(ws, {"op": "call_service", "service": "list"}))["values"]
        assert {s["name"]: s["type"] for s in listing["services"]}["rosapi/topics"] == "rosapi/Topics"


async def test_json_and_msgpack_subscribers_on_one_server_at_once(served):
    """One publish reaches a JSON subscriber as nested lists and base64 (text frame, its spelling of the topic)
    and a msgpack subscriber as arrays (binary frame), and one connection can hold both encodings."""
    server, _ = served
    async with await raw_connect(server.url) as j, await raw_connect(server.url) as m:
        assert (await jrpc(j, {"op": "set_level", "level": "info", "id": 0}))["msg"] == "ok"
        ack = await jrpc(j, {"op": "subscribe", "topic": "/belief", "type": "steinswarm/Belief", "id": "s"})
        assert ack == {"op": "status", "level": "info", "msg": "ok", "id": "s"}
        await send(m, {"op": "subscribe", "topic": "belief", "id": 1})
        assert (await recv(m))["msg"] == "ok"
        positions = np.arange(12, dtype=np.float32).reshape(3, 2, 2)
        image = np.array([0, 7, 255, 128], np.uint8)
        assert server.publish("belief", {"seq": 1, "positions": positions, "image": image, "t": 0.5}) == 2
        got = await jrecv(j)
        assert got == {
            "op": "publish",
            "topic": "/belief",
            "msg": {"seq": 1, "positions": positions.tolist(), "image": base64.b64encode(image).decode(), "t": 0.5},
        }
        binary = await m.recv()
        assert isinstance(binary, bytes)
        np.testing.assert_array_equal(p.decode(binary)["msg"]["positions"], positions)
        # The msgpack connection asks a question in JSON: the answer comes back as text, the feed stays binary.
        reply = await jrpc(m, {"op": "call_service", "service": "echo", "args": {"a": [1, 2]}, "id": "mixed"})
        assert reply["values"] == {"echo": {"a": [1, 2]}}
        server.publish("belief", {"seq": 2})
        assert p.decode(await m.recv())["msg"] == {"seq": 2}
        assert (await jrecv(j))["msg"] == {"seq": 2}


async def test_json_publish_with_token_reaches_handler_and_is_refused_without(served):
    """A JSON publish to a writable topic needs auth (token op in JSON); with it the handler gets the message."""
    server, received = served
    async with await raw_connect(server.url) as ws:
        refused = await jrpc(ws, {"op": "publish", "topic": "/cmd", "msg": {"vx": 0.2, "wz": 0}, "id": "p1"})
        assert refused["msg"] == "not authenticated: send auth with the token before publish '/cmd'"
        await ws.send(json.dumps({"op": "auth", "token": "s3cret"}))
        await ws.send(json.dumps({"op": "advertise", "topic": "/cmd", "type": "twist"}))
        await ws.send(json.dumps({"op": "publish", "topic": "/cmd", "msg": {"vx": 0.2, "wz": 0}}))
        goal = await jrpc(ws, {"op": "call_service", "service": "/goal", "args": {"x": 1, "y": 2}, "id": "g"})
        assert goal["result"] is True and goal["service"] == "/goal" and goal["id"] == "g"
        assert goal["values"] == {"accepted": {"x": 1.0, "y": 2.0}}
    assert received == [{"vx": 0.2, "wz": 0.0}]


async def test_json_goal_without_token_gets_status_and_failed_response(served):
    """A commanding call without auth: a status error and a service_response result false, same text."""
    server, _ = served
    async with await raw_connect(server.url) as ws:
        await ws.send(json.dumps({"op": "call_service", "service": "/goal", "args": {"x": 1, "y": 2}, "id": "g"}))
        status, response = await jrecv(ws), await jrecv(ws)
        text = "not authenticated: send auth with the token before call_service '/goal'"
        assert status == {"op": "status", "level": "error", "msg": text, "id": "g"}
        assert response["result"] is False and response["values"] == {"error": text} and response["id"] == "g"


async def test_json_wrong_token_closes_4001_and_rosauth_mac_is_refused(served):
    """A rosauth MAC is refused with a status naming token auth (connection open); a wrong token closes 4001."""
    server, _ = served
    async with await raw_connect(server.url) as ws:
        mac = {"op": "auth", "mac": "0f" * 32, "client": "1.2.3.4", "dest": "5.6.7.8", "rand": "r", "t": 0}
        reply = await jrpc(ws, {**mac, "level": "admin", "end": 0, "id": "m"})
        assert reply["level"] == "error" and reply["id"] == "m"
        assert "only token auth is supported" in reply["msg"] and '{"op": "auth", "token": ...}' in reply["msg"]
        await jalive(ws)
        reply = await jrpc(ws, {"op": "auth", "token": "guess", "id": "a"})
        assert reply == {"op": "status", "level": "error", "msg": "auth failed: wrong token", "id": "a"}
        with pytest.raises(ConnectionClosed):
            await jrecv(ws)
        assert ws.close_code == p.CLOSE_AUTH_FAILED


async def test_text_frame_over_max_size_closes_1009():
    """The frame size limit counts text frames: one over max_size closes that client with 1009 only."""
    server, _ = make_server(max_size=4096)
    async with server, await raw_connect(server.url) as bystander, await raw_connect(server.url) as ws:
        await ws.send(json.dumps({"op": "call_service", "service": "echo", "args": {"blob": "x" * 5000}}))
        with pytest.raises(ConnectionClosed):
            await ws.recv()
        assert ws.close_code == 1009
        await jalive(bystander)


DEEP = '{"op": "publish", "topic": "cmd", "id": 3, "msg": ' + "[" * 40 + "]" * 40 + "}"
BAD_JSON = [
    ("not json", None, "got invalid JSON (Expecting value"),
    ('{"op": "subscribe", "topic": ', None, "got invalid JSON"),
    ("[1, 2]", None, "frame must be a JSON object, got array"),
    ('"op"', None, "frame must be a JSON object, got string"),
    ("null", None, "frame must be a JSON object, got null"),
    ('{"op": "subscribe", "topic": "belief", "throttle_rate": NaN, "id": 1}', None, "NaN is not a JSON number"),
    (
        '{"op": "call_service", "service": "goal", "args": {"x": Infinity, "y": 0}, "id": 2}',
        None,
        "Infinity is not a JSON number: NaN and infinity are refused, expected finite numbers",
    ),
    ('{"op": "publish", "topic": "cmd", "msg": {"vx": 1e999, "wz": 0}}', None, "number 1e999 is out of range"),
    ('{"op": "publish", "topic": "cmd", "msg": {"vx": -1e400, "wz": 0}}', None, "number -1e400 is out of range"),
    ('{"op": "publish", "topic": "cmd", "msg": {"vx": 1' + "0" * 30 + ', "wz": 0}}', None, "is out of range"),
    ('{"op": "publish", "topic": "cmd", "msg": ' + "[" * 100_000 + "]" * 100_000 + "}", None, "nested deeper"),
    (DEEP, None, "frame: nested deeper than 32 levels"),  # refused before parsing: no id to echo
    ({"op": "teleport", "id": 4}, 4, "unknown op 'teleport' from a client, expected one of auth, subscribe"),
    ({"op": 5, "id": 4}, 4, "field 'op' must be a string, got int"),
    ({"topic": "belief", "id": 4}, 4, "missing field 'op'"),
    ({"op": "subscribe", "topic": 3, "id": 5}, 5, "subscribe: field 'topic' must be a string, got int"),
    ({"op": "subscribe", "topic": "/nope", "id": 6}, 6, "unknown topic '/nope', known topics: belief, cmd"),
    ({"op": "subscribe", "topic": "/belief", "fragment_size": 100, "id": 7}, 7, "fragment_size is not supported"),
    (
        {"op": "subscribe", "topic": "/belief", "compression": "png", "id": 8},
        8,
        "subscribe: compression 'png' is not supported, expected 'none'",
    ),
    (
        {"op": "subscribe", "topic": "/belief", "type": "std_msgs/String", "id": 9},
        9,
        "subscribe: topic '/belief' has type steinswarm/Belief, got type 'std_msgs/String'",
    ),
    ({"op": "subscribe", "topic": "belief", "queue_length": 1000, "id": 10}, 10, "queue_length must be 1 to 100"),
    ({"op": "subscribe", "topic": "belief", "throttle_rate": "x", "id": 11}, 11, "throttle_rate' must be an int or"),
    (
        {"op": "publish", "topic": "/belief", "msg": {}, "id": 12},
        12,
        "not authenticated: send auth with the token before publish '/belief'",
    ),
    ({"op": "publish", "topic": "/cmd", "id": 13}, 13, "publish: missing field 'msg'"),
    ({"op": "advertise", "topic": "/cmd", "id": 14}, 14, "advertise: missing field 'type'"),
    ({"op": "call_service", "service": "/nope", "id": 15}, 15, "unknown service '/nope', known services: list"),
    ({"op": "call_service", "service": "echo", "args": [1], "id": 16}, 16, "field 'args' must be a map, got list"),
    ({"op": "set_level", "level": "debug", "id": 17}, 17, "level must be one of info, warning, error, none"),
    ({"op": "auth", "token": "s3cret", "id": True}, None, "field 'id' must be an int or a string, got bool"),
]


@pytest.mark.parametrize(("frame", "request_id", "message"), BAD_JSON)
async def test_bad_json_gets_status_error_and_connection_stays_open(served, frame, request_id, message):
    """Each kind of bad JSON input gets a JSON status error naming it (with the id); nobody is disconnected."""
    server, received = served
    async with await raw_connect(server.url) as bystander, await raw_connect(server.url) as ws:
        reply = await jrpc(ws, frame)
        assert reply["op"] == "status" and reply["level"] == "error", reply
        assert message in reply["msg"], reply["msg"]
        assert reply.get("id") == request_id
        await jalive(ws)
        await assert_alive(bystander)
    assert received == []


async def test_json_args_are_checked_like_msgpack_ones(served):
    """Wrong JSON argument types get the same error text as in msgpack."""
    server, _ = served
    frame = {"op": "call_service", "service": "goal", "args": {"x": "1", "y": 0}, "id": 1}
    async with await raw_connect(server.url) as ws:
        await send(ws, {"op": "auth", "token": "s3cret"})
        await send(ws, frame)
        msgpack_reply = await recv(ws)
        json_reply = await jrpc(ws, frame)
    assert msgpack_reply["msg"] == json_reply["msg"] == "args for goal.x must be a number, got str"


async def test_reply_without_request_id_leaves_the_id_out(served):
    """A failed reply to a request without id has no `id` key (not `"id": None`), so clients can parse it."""
    server, _ = served
    async with await raw_connect(server.url) as ws:
        await send(ws, {"op": "call_service", "service": "bad_return"})
        frame = await recv(ws)
        assert "id" not in frame
        reply = p.parse_reply(frame)
        assert reply.result is False and "cannot send a value of type object" in reply.values["error"]
        await ws.send(json.dumps({"op": "call_service", "service": "bad_return"}))
        assert "id" not in await jrecv(ws)


async def test_raw_json_client_against_a_live_agent():
    """The roslibpy checks from a raw text websocket: rosapi listing, status readable, goal/stop/resume refused
    without the token and working with it, belief summaries arriving as nested lists."""
    cfg = AgentConfig(robot_id=4, bridge_port=0, token="s3cret", goal=None, lcm_url="memq://x")
    agent, _sim, close = await _run_agent(cfg)
    try:
        async with await raw_connect(agent.server.url) as ws:
            topics = (await jrpc(ws, {"op": "call_service", "service": "/rosapi/topics", "id": 1}))["values"]
            assert topics == {
                "topics": ["/belief", "/pose", "/plan"],
                "types": ["steinswarm/BeliefSummary", "steinswarm/Pose", "steinswarm/Plan"],
            }
            kind = await jrpc(ws, {"op": "call_service", "service": "/rosapi/topic_type", "args": {"topic": "/belief"}})
            assert kind["values"] == {"type": "steinswarm/BeliefSummary"}
            status = await jrpc(ws, {"op": "call_service", "service": "/status", "id": "s"})
            assert status["values"]["robot_id"] == 4 and status["values"]["mode"] == "no goal"
            for service, args in [("/goal", {"x": 0.5, "y": 0.0}), ("/stop", {}), ("/resume", {})]:
                frame = {"op": "call_service", "service": service, "args": args, "id": service}
                refused = await jrpc(ws, frame, want_id=service)
                assert refused["op"] == "status" and refused["msg"].startswith("not authenticated"), refused
                response = await jrecv(ws)
                assert response["op"] == "service_response" and response["result"] is False
            assert agent.goal is None
            await ws.send(json.dumps({"op": "auth", "token": "s3cret"}))
            goal = await jrpc(ws, {"op": "call_service", "service": "/goal", "args": {"x": 0.5, "y": 0.0}, "id": "g"})
            assert goal["values"] == {"goal": [0.5, 0.0]}
            await ws.send(json.dumps({"op": "subscribe", "topic": "/belief", "type": "steinswarm/BeliefSummary"}))
            for _ in range(2):
                belief = await jrecv(ws, timeout=200 * UNIT)
                while belief["op"] != "publish":
                    belief = await jrecv(ws, timeout=200 * UNIT)
                assert belief["topic"] == "/belief" and belief["msg"]["robot_id"] == 4
                positions = np.array(belief["msg"]["positions"])
                assert positions.shape == (50, 11, 2) and np.isfinite(positions).all()
            stop = await jrpc(ws, {"op": "call_service", "service": "/stop", "id": "stop"}, want_id="stop")
            assert stop["values"]["mode"] == "stopped"
            resume = await jrpc(ws, {"op": "call_service", "service": "/resume", "id": "r"}, want_id="r")
            assert resume["result"] is True
    finally:
        await close()


async def test_raw_json_client_against_lcm_topics():
    """The LCM channels as a raw JSON client sees them: types in rosapi, poses as JSON, MBOT_VEL_CMD refused
    without the token and reaching LCM with it (what `bridge serve --lcm` runs, over in-process memq://)."""
    import lcm

    from bridge.lcm_topics import LcmTopics
    from bridge.server import BridgeServer
    from hw.mbot_lcm_msgs import pose2D_t, twist2D_t

    lc = lcm.LCM("memq://")
    commands: list = []
    lc.subscribe("MBOT_VEL_CMD", lambda ch, data: commands.append(twist2D_t.decode(data)))
    server = BridgeServer("127.0.0.1", 0, token="k", public_read=True)
    topics = LcmTopics(server, lc, cmd_timeout=100 * UNIT)
    topics.attach()
    try:
        async with server, await raw_connect(server.url) as ws:
            listed = (await jrpc(ws, {"op": "call_service", "service": "/rosapi/topics"}))["values"]
            types = dict(zip(listed["topics"], listed["types"], strict=True))
            assert types["/MBOT_ODOMETRY"] == "mbot_lcm_msgs/pose2D_t"
            assert types["/MBOT_VEL_CMD"] == "mbot_lcm_msgs/twist2D_t"
            assert (await jrpc(ws, {"op": "set_level", "level": "info", "id": 0}))["msg"] == "ok"
            ack = await jrpc(ws, {"op": "subscribe", "topic": "/MBOT_ODOMETRY", "queue_length": 0, "id": 1})
            assert ack["msg"] == "ok"
            pose = pose2D_t()
            pose.utime, pose.x, pose.y, pose.theta = 42, 1.5, -0.5, 0.25
            lc.publish("MBOT_ODOMETRY", pose.encode())
            got = await jrecv(ws)
            assert got["op"] == "publish" and got["topic"] == "/MBOT_ODOMETRY"
            assert got["msg"] == {"utime": 42, "x": 1.5, "y": -0.5, "theta": 0.25}
            cmd = {"op": "publish", "topic": "/MBOT_VEL_CMD", "msg": {"vx": 0.2, "vy": 0.0, "wz": 0.0}, "id": "c"}
            refused = await jrpc(ws, cmd)
            assert refused["msg"] == "not authenticated: send auth with the token before publish '/MBOT_VEL_CMD'"
            assert (await jrpc(ws, {"op": "auth", "token": "k", "id": 2}))["msg"] == "ok"
            assert (await jrpc(ws, cmd))["msg"] == "ok"
            too_fast = await jrpc(ws, {**cmd, "msg": {"vx": 3.0, "vy": 0.0, "wz": 0.0}})
            assert too_fast["level"] == "warning"  # published at the limit, and said so (level info shows it)
            assert too_fast["msg"] == "msg for MBOT_VEL_CMD: vx 3 m/s clamped to 1 m/s (the limit)"
            await asyncio.sleep(UNIT)
        assert [(c.vx, c.vy, c.wz) for c in commands[:2]] == [(pytest.approx(0.2), 0.0, 0.0), (1.0, 0.0, 0.0)]
    finally:
        topics.close()


# -- fuzzing -------------------------------------------------------------------------------------------------


async def fuzz_process(url: str, frames: int, seed: int) -> dict:
    """Run the fuzzing client as a process of its own, as a real one would be (a thread here would compete with
    the agent for the GIL and measure that instead of the bridge)."""
    proc = await asyncio.create_subprocess_exec(
        sys.executable, str(HERE / "bridge_json_fuzz.py"), url, str(frames), str(seed),
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    out, err = await asyncio.wait_for(proc.communicate(), 100)
    assert proc.returncode == 0, err.decode()[-3000:]
    return json.loads(out.decode().strip().splitlines()[-1])


@pytest.mark.slow
async def test_10000_fuzzed_json_frames_against_a_live_agent():
    """10,000 seeded random JSON frames at a driving agent: each bad one gets a status error, the connection
    stays open, every reply is valid JSON, and the control loop misses no deadline while it runs."""
    cfg = AgentConfig(robot_id=1, bridge_port=0, token="s3cret", goal=None, lcm_url="memq://x")
    agent, sim, close = await _run_agent(cfg)
    try:
        async with BridgeClient(agent.server.url, token="s3cret") as op:
            await op.call("goal", {"x": 5.0, "y": 0.0})
            loop = asyncio.get_running_loop()
            end = loop.time() + 30
            while agent.core.steps < 3 and loop.time() < end:
                await asyncio.sleep(0.05)
            assert agent.core.steps >= 3, "agent never started stepping"
            missed, steps = agent.core.missed_deadlines, agent.core.steps
            started = time.perf_counter()
            counts = await fuzz_process(agent.server.url, 10_000, 99)
            took = time.perf_counter() - started
            status = await op.call("status")
    finally:
        await close()
    assert counts["final"] is not None and counts["final"]["result"] is True, counts
    assert counts["non_json"] == 0
    assert counts["status_errors"] > 7000, counts  # nearly every fuzzed frame is invalid, and each was answered
    loop_stats = status["loop"]
    assert loop_stats["steps"] - steps >= int(took / loop_stats["dt"]) - 2, (loop_stats, steps, took)  # kept stepping
    assert loop_stats["missed_deadlines"] == missed, (loop_stats, missed, took)
    assert sim.true_pose[0] > 0.05  # and drove


def test_msgpack_text_of_a_json_frame_is_still_refused_cleanly():
    """A JSON object sent as a binary frame is not msgpack: an undecodable-frame error, not a crash."""
    with pytest.raises(p.ProtocolError, match=r"undecodable frame|frame must be a msgpack map"):
        p.decode(json.dumps({"op": "subscribe", "topic": "belief"}).encode())
    assert p.decode(msgpack.packb({"op": "x"})) == {"op": "x"}
