"""The bridge server over real loopback sockets, spoken to on the wire: every op, bad input, auth, limits."""

from __future__ import annotations

import asyncio
import math
import random

import msgpack
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed

from bridge import protocol as p
from bridge.server import BridgeServer, ServiceError
from tests.bridge_helpers import UNIT, assert_alive, raw_connect, recv, rpc, send

pytestmark = pytest.mark.timeout(60)


def make_server(**kwargs) -> tuple[BridgeServer, list]:
    """A server with a readable topic, a writable one with a schema, and a few services."""
    server = BridgeServer("127.0.0.1", 0, info={"robot_id": 7}, **kwargs)
    received: list = []
    server.add_topic("belief", "steinswarm/Belief")
    server.add_topic(
        "cmd", "twist", writable=True, handler=received.append, schema=p.Schema({"vx": float, "wz": float})
    )

    async def slow_echo(args):
        await asyncio.sleep(args.get("delay", 0))
        return {"echo": args}

    def fail(args):
        raise ServiceError("no goal reachable")

    def crash(args):
        raise RuntimeError("bug")

    server.add_service("echo", slow_echo)
    server.add_service("fail", fail)
    server.add_service("crash", crash)
    server.add_service("goal", lambda a: {"accepted": a}, commanding=True, args=p.Schema({"x": float, "y": float}))
    server.add_service("bad_return", lambda a: {"x": object()})
    return server, received


@pytest.fixture
async def served():
    server, received = make_server()
    await server.start()
    yield server, received
    await server.stop()


async def test_builtin_services_list_info_time(served):
    """list names topics and services with types; info reports ids and versions; time the clock."""
    server, _ = served
    async with await raw_connect(server.url) as ws:
        listing = await rpc(ws, {"op": "call_service", "service": "list", "id": 1})
        assert listing["id"] == 1 and listing["result"] is True
        topics = {t["name"]: t for t in listing["values"]["topics"]}
        assert topics["belief"]["type"] == "steinswarm/Belief" and not topics["belief"]["writable"]
        assert topics["cmd"]["writable"] and topics["cmd"]["schema"] == {"vx": "float", "wz": "float"}
        services = {s["name"]: s for s in listing["values"]["services"]}
        assert {"list", "info", "time", "goal"} <= services.keys() and services["goal"]["commanding"]
        info = (await rpc(ws, {"op": "call_service", "service": "info", "id": "i"}))["values"]
        assert info["robot_id"] == 7 and info["protocol_version"] == 1 and info["hostname"]
        import time

        before = time.time_ns() // 1000
        t = (await rpc(ws, {"op": "call_service", "service": "time"}))["values"]["utime"]
        assert before - 1_000_000 < t < time.time_ns() // 1000 + 1_000_000


async def test_subscribe_publish_unsubscribe(served):
    """A subscriber gets published messages with arrays intact until it unsubscribes; acks echo ids."""
    server, _ = served
    async with await raw_connect(server.url) as ws:
        ack = await rpc(ws, {"op": "subscribe", "topic": "belief", "id": "s1"})
        assert ack == {"op": "status", "level": "info", "msg": "ok", "id": "s1"}
        particles = np.arange(50 * 11 * 2, dtype=np.float32).reshape(50, 11, 2)
        assert server.publish("belief", {"seq": 1, "particles": particles}) == 1
        msg = await recv(ws)
        assert msg["op"] == "publish" and msg["topic"] == "belief" and msg["msg"]["seq"] == 1
        np.testing.assert_array_equal(msg["msg"]["particles"], particles)
        assert (await rpc(ws, {"op": "unsubscribe", "topic": "belief", "id": 2}))["msg"] == "ok"
        assert server.publish("belief", {"seq": 2}) == 0
        warn = await rpc(ws, {"op": "unsubscribe", "topic": "belief", "id": 3})
        assert warn["level"] == "warning" and "not subscribed to 'belief'" in warn["msg"]


async def test_client_publish_reaches_handler_after_schema(served):
    """A client publish to a writable topic reaches the handler with the checked message."""
    server, received = served
    async with await raw_connect(server.url) as ws:
        ack = await rpc(ws, {"op": "publish", "topic": "cmd", "msg": {"vx": 1, "wz": 0.5}, "id": 9})
        assert ack["level"] == "info" and ack["id"] == 9
        await send(ws, {"op": "publish", "topic": "cmd", "msg": {"vx": 0.0, "wz": 0.0}})  # no id: no ack
        await assert_alive(ws)
    assert received == [{"vx": 1.0, "wz": 0.5}, {"vx": 0.0, "wz": 0.0}]


async def test_service_results_and_failures(served):
    """Services return values; ServiceError gives result false; a crash is an internal error; ids echo."""
    server, _ = served
    async with await raw_connect(server.url) as ws:
        ok = await rpc(ws, {"op": "call_service", "service": "echo", "args": {"a": [1, 2]}, "id": 5})
        assert ok == {
            "op": "service_response",
            "service": "echo",
            "result": True,
            "values": {"echo": {"a": [1, 2]}},
            "id": 5,
        }
        failed = await rpc(ws, {"op": "call_service", "service": "fail", "id": 6})
        assert failed["result"] is False and failed["values"] == {"error": "no goal reachable"}
        crashed = await rpc(ws, {"op": "call_service", "service": "crash", "id": 7})
        assert crashed["result"] is False and "internal error: RuntimeError: bug" in crashed["values"]["error"]
        bad = await rpc(ws, {"op": "call_service", "service": "bad_return", "id": 8})
        assert bad["result"] is False and "cannot send a value of type object" in bad["values"]["error"]
        await assert_alive(ws)


async def test_slow_service_does_not_block_other_requests(served):
    """A slow async service runs concurrently: a later fast request is answered first."""
    server, _ = served
    async with await raw_connect(server.url) as ws:
        await send(ws, {"op": "call_service", "service": "echo", "args": {"delay": 4 * UNIT}, "id": "slow"})
        await send(ws, {"op": "call_service", "service": "time", "id": "fast"})
        first, second = await recv(ws), await recv(ws)
        assert (first["id"], second["id"]) == ("fast", "slow")


BAD_INPUTS = [
    (b"\xc1\xff\x00", None, "undecodable frame"),
    (msgpack.packb([1, 2, 3]), None, "frame must be a msgpack map, got list"),
    ("not binary", None, "expected a binary frame"),
    ({"op": "teleport", "id": 1}, 1, "unknown op 'teleport'"),
    ({"op": "subscribe", "id": 2}, 2, "subscribe: missing field 'topic'"),
    ({"op": "subscribe", "topic": 3, "id": 3}, 3, "field 'topic' must be a string, got int"),
    ({"op": "subscribe", "topic": "nope", "id": 4}, 4, "unknown topic 'nope', known topics: belief, cmd"),
    ({"op": "publish", "topic": "nope", "msg": {}, "id": 5}, 5, "unknown topic 'nope'"),
    ({"op": "publish", "topic": "belief", "msg": {}, "id": 6}, 6, "topic 'belief' is read-only"),
    ({"op": "call_service", "service": "nope", "id": 7}, 7, "unknown service 'nope', known services: list"),
    (
        {"op": "call_service", "service": "goal", "args": {"x": 1.0}, "id": 8},
        8,
        "args for goal: missing field 'y'",
    ),
    (
        {"op": "call_service", "service": "goal", "args": {"x": math.nan, "y": 0}, "id": 9},
        9,
        "args for goal.x is nan, expected a finite number",
    ),
    ({"op": "publish", "topic": "cmd", "msg": {"vx": math.inf, "wz": 0}, "id": 10}, 10, "cmd.vx is inf"),
    ({"op": "publish", "topic": "cmd", "msg": {"vx": "1", "wz": 0}, "id": 11}, 11, "cmd.vx must be a number"),
    ({"op": "publish", "topic": "cmd", "msg": [1], "id": 12}, 12, "msg for cmd must be a map, got list"),
    (
        msgpack.packb(
            {
                "op": "publish",
                "topic": "cmd",
                "id": 13,
                "msg": {"a": {"dtype": "<f4", "shape": [2], "data": b"abc"}},
            }
        ),
        13,
        "3 bytes do not match dtype <f4 and shape [2]",
    ),
]


@pytest.mark.parametrize(("frame", "request_id", "message"), BAD_INPUTS)
async def test_bad_input_gets_status_error_and_connection_stays_open(served, frame, request_id, message):
    """Each kind of bad input gets a status error naming it (with the request id); nobody is disconnected."""
    server, received = served
    async with await raw_connect(server.url) as bystander, await raw_connect(server.url) as ws:
        reply = await rpc(ws, frame)
        assert reply["op"] == "status" and reply["level"] == "error"
        assert message in reply["msg"], reply["msg"]
        assert reply.get("id") == request_id
        await assert_alive(ws)
        await assert_alive(bystander)
    assert received == []


async def test_oversized_frame_closes_with_1009_only_that_client():
    """A frame over max_size closes that connection with 1009; other clients keep working."""
    server, _ = make_server(max_size=4096)
    async with server, await raw_connect(server.url) as bystander, await raw_connect(server.url) as ws:
        await send(ws, {"op": "call_service", "service": "echo", "args": {"blob": b"x" * 5000}})
        with pytest.raises(ConnectionClosed):
            await recv(ws)
        assert ws.close_code == 1009
        await assert_alive(bystander)
        just_fits = await rpc(bystander, {"op": "call_service", "service": "echo", "args": {"b": b"x" * 3000}})
        assert just_fits["result"] is True


async def test_auth_refused_closes_with_4001():
    """A wrong token gets a status error and a 4001 close; the right token then works on a new connection."""
    server, received = make_server(token="s3cret")
    async with server:
        async with await raw_connect(server.url) as ws:
            reply = await rpc(ws, {"op": "auth", "token": "guess", "id": "a"})
            assert reply["level"] == "error" and reply["msg"] == "auth failed: wrong token" and reply["id"] == "a"
            with pytest.raises(ConnectionClosed):
                await recv(ws)
            assert ws.close_code == p.CLOSE_AUTH_FAILED
        async with await raw_connect(server.url) as ws:
            assert (await rpc(ws, {"op": "auth", "token": "s3cret", "id": 1}))["msg"] == "ok"
            assert (await rpc(ws, {"op": "publish", "topic": "cmd", "msg": {"vx": 0, "wz": 0}, "id": 2}))["msg"] == "ok"
            goal = await rpc(ws, {"op": "call_service", "service": "goal", "args": {"x": 1, "y": 2}, "id": 3})
            assert goal["result"] is True
    assert received == [{"vx": 0.0, "wz": 0.0}]


async def test_token_required_before_anything_without_public_read():
    """With a token and no public_read, every op before auth gets a status error; connection open."""
    server, received = make_server(token="s3cret")
    async with server, await raw_connect(server.url) as ws:
        for frame in [
            {"op": "publish", "topic": "cmd", "msg": {"vx": 1, "wz": 0}, "id": 1},
            {"op": "subscribe", "topic": "belief", "id": 2},
            {"op": "call_service", "service": "info", "id": 3},
            {"op": "call_service", "service": "goal", "args": {"x": 1, "y": 2}, "id": 4},
        ]:
            reply = await rpc(ws, frame)
            assert reply["level"] == "error" and reply["msg"].startswith("not authenticated"), reply
            assert reply["id"] == frame["id"]
        assert (await rpc(ws, {"op": "auth", "token": "s3cret", "id": 5}))["msg"] == "ok"
        await assert_alive(ws)
    assert received == []


async def test_public_read_allows_reads_but_not_commands():
    """With public_read, reads work unauthenticated; publish and commanding services don't."""
    server, received = make_server(token="s3cret", public_read=True)
    async with server, await raw_connect(server.url) as ws:
        assert (await rpc(ws, {"op": "subscribe", "topic": "belief", "id": 1}))["msg"] == "ok"
        await assert_alive(ws)
        refused = await rpc(ws, {"op": "publish", "topic": "cmd", "msg": {"vx": 1, "wz": 0}, "id": 2})
        assert "not authenticated" in refused["msg"]
        refused = await rpc(ws, {"op": "call_service", "service": "goal", "args": {"x": 1, "y": 2}, "id": 3})
        assert "not authenticated" in refused["msg"]
    assert received == []


async def test_throttle_rate_and_queue_length_keep_the_newest():
    """With throttle_rate the subscriber gets at most one message per window, and always the newest ones."""
    server, _ = make_server()
    async with server, await raw_connect(server.url) as ws:
        await rpc(ws, {"op": "subscribe", "topic": "belief", "throttle_rate": 1000 * 6 * UNIT, "id": 1})
        server.publish("belief", 0)
        assert (await recv(ws))["msg"] == 0  # first one goes at once
        for i in range(1, 20):
            server.publish("belief", i)
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        assert (await recv(ws))["msg"] == 19  # queue_length 1: only the newest survived
        assert loop.time() - t0 > 3 * UNIT  # and it waited for the throttle window
        with pytest.raises(TimeoutError):
            await recv(ws, timeout=2 * UNIT)
        # A frame that can go out at once is written by publish itself; the queue holds what must wait (a throttle
        # window here, a client that does not keep up in a swarm), and a full one drops the oldest.
        sub = {"op": "subscribe", "topic": "belief", "queue_length": 3, "throttle_rate": 1000 * 2 * UNIT, "id": 2}
        await rpc(ws, sub)
        server.publish("belief", 100)
        assert (await recv(ws))["msg"] == 100
        for i in range(10):
            server.publish("belief", i)
        assert [(await recv(ws))["msg"] for _ in range(3)] == [7, 8, 9]
        stats = server.stats()["clients"]
        (client,) = stats.values()
        assert client["subscriptions"]["belief"]["dropped"] >= 7


async def test_slow_consumer_cannot_grow_server_memory():
    """A subscriber that never reads a 100 Hz topic of 64 KiB messages cannot grow server memory."""
    server, _ = make_server(write_limit=32 * 1024, close_timeout=2 * UNIT)
    payload = {"blob": np.zeros(16 * 1024, np.float32)}  # 64 KiB
    frame_size = len(p.encode({"op": "publish", "topic": "belief", "msg": payload}))
    async with server:
        # max_queue=1 keeps the client library from buffering much either; it never calls recv().
        lazy = await raw_connect(server.url, max_queue=1, close_timeout=2 * UNIT)
        async with await raw_connect(server.url) as reader:
            await rpc(lazy, {"op": "subscribe", "topic": "belief", "id": 1})
            await rpc(reader, {"op": "subscribe", "topic": "belief", "queue_length": 1, "id": 1})
            got = 0

            async def read():
                nonlocal got
                async for _ in reader:
                    got += 1

            task = asyncio.create_task(read())
            peak = 0
            duration = 60 * UNIT  # 3 s at the default unit: 300 messages, 19 MiB offered to the lazy client
            loop = asyncio.get_running_loop()
            end = loop.time() + duration
            while loop.time() < end:
                server.publish("belief", payload)
                await asyncio.sleep(0.01)
                lazy_stats = next(iter(server.stats()["clients"].values()))  # connected first
                peak = max(peak, lazy_stats["queued_bytes"] + lazy_stats["transport_bytes"])
            lazy_subs = lazy_stats["subscriptions"]["belief"]
            assert lazy_subs["dropped"] > 100  # the lazy client really was behind
            # newest-kept queue of 1 + websockets' write buffer (high water mark plus the frame being written)
            assert peak <= frame_size + 32 * 1024 + 2 * frame_size, peak
            assert got > duration * 100 * 0.5  # the reading client kept up meanwhile
            task.cancel()
        lazy.transport.abort()


async def test_many_clients_at_once():
    """Fifty clients subscribe, call and receive concurrently; each gets every answer and the message."""
    server, _ = make_server()
    async with server:
        clients = [await raw_connect(server.url) for _ in range(50)]
        try:
            acks = await asyncio.gather(
                *(rpc(ws, {"op": "subscribe", "topic": "belief", "id": i}) for i, ws in enumerate(clients))
            )
            assert [a["id"] for a in acks] == list(range(50))
            assert server.publish("belief", {"seq": 42}) == 50
            msgs = await asyncio.gather(*(recv(ws) for ws in clients))
            assert all(m["msg"] == {"seq": 42} for m in msgs)
            infos = await asyncio.gather(
                *(rpc(ws, {"op": "call_service", "service": "info", "id": f"c{i}"}) for i, ws in enumerate(clients))
            )
            assert [r["id"] for r in infos] == [f"c{i}" for i in range(50)]
        finally:
            await asyncio.gather(*(ws.close() for ws in clients))


async def test_max_clients_refuses_extra_connections_with_4003():
    """Beyond max_clients a new connection is closed with 4003; the others keep working."""
    server, _ = make_server(max_clients=2)
    async with server, await raw_connect(server.url) as a, await raw_connect(server.url) as b:
        async with await raw_connect(server.url) as c:
            with pytest.raises(ConnectionClosed):
                await recv(c)
            assert c.close_code == p.CLOSE_SERVER_FULL
        await assert_alive(a)
        await assert_alive(b)


async def test_stop_closes_clients_with_going_away():
    """Stopping the server closes its connections with 1001."""
    server, _ = make_server()
    await server.start()
    ws = await raw_connect(server.url)
    await server.stop()
    with pytest.raises(ConnectionClosed):
        await recv(ws)
    assert ws.close_code == 1001


def _random_value(rng: random.Random, depth: int = 0):
    kind = rng.randrange(9 if depth < 3 else 6)
    if kind == 0:
        return None
    if kind == 1:
        return rng.choice([True, False])
    if kind == 2:
        return rng.choice([0, 1, -1, 2**31, -(2**63), 2**64 - 1, rng.randrange(-1000, 1000)])
    if kind == 3:
        return rng.choice([0.0, -1.5, math.nan, math.inf, -math.inf, rng.random()])
    if kind == 4:
        return rng.choice(["", "belief", "cmd", "time", "x" * rng.randrange(300), "é"])
    if kind == 5:
        return rng.randbytes(rng.randrange(20))
    if kind == 6:
        return [_random_value(rng, depth + 1) for _ in range(rng.randrange(4))]
    if kind == 7:
        shape = [rng.randrange(4) for _ in range(rng.randrange(3))]
        n = math.prod(shape) * 4 + rng.choice([0, 0, 1, -1])
        return {
            "dtype": rng.choice(["<f4", ">f4", "|O", "<f8", 3]),
            "shape": shape,
            "data": b"\0" * max(n, 0),
        }
    return {rng.choice(["vx", "wz", "x", "y", "a"]): _random_value(rng, depth + 1) for _ in range(rng.randrange(4))}


def random_frame(rng: random.Random) -> bytes | str:
    """One fuzz frame: random bytes, a random msgpack value, or a plausible op with random fields."""
    kind = rng.random()
    if kind < 0.15:
        return rng.randbytes(rng.randrange(1, 64))
    if kind < 0.2:
        return "text frame"
    if kind < 0.35:
        return msgpack.packb(_random_value(rng))
    frame = {"op": rng.choice(["subscribe", "unsubscribe", "publish", "call_service", "status", "nope", 5])}
    for key in ["id", "topic", "service", "msg", "args", "throttle_rate", "queue_length"]:
        if rng.random() < 0.5:
            frame[key] = _random_value(rng)
    if rng.random() < 0.5:
        frame[rng.choice(["topic", "service"])] = rng.choice(["belief", "cmd", "echo", "time", "goal", "list"])
    data = msgpack.packb(frame)
    if rng.random() < 0.2:  # corrupt a byte or truncate
        cut = rng.randrange(len(data))
        data = data[:cut] if rng.random() < 0.5 else data[:cut] + bytes([rng.randrange(256)]) + data[cut + 1 :]
    return data


async def test_fuzz_thousands_of_frames_server_still_answers():
    """3000 seeded random frames over one connection: the server answers a valid request afterwards."""
    server, _ = make_server()
    rng = random.Random(1234)
    async with server, await raw_connect(server.url) as ws, await raw_connect(server.url) as bystander:
        replies: list[dict] = []
        done = asyncio.Event()

        async def reader():
            async for data in ws:
                frame = p.codec_of(data).decode(data)  # text frames are answered in JSON
                replies.append(frame)
                if frame.get("id") == "final":
                    done.set()
                    return

        task = asyncio.create_task(reader())
        for _ in range(3000):
            await ws.send(random_frame(rng))
        await send(ws, {"op": "call_service", "service": "time", "id": "final"})
        await asyncio.wait_for(done.wait(), 100 * UNIT)
        await task
        assert replies[-1]["op"] == "service_response" and replies[-1]["result"] is True
        errors = [r for r in replies if r["op"] == "status" and r["level"] == "error"]
        assert len(errors) > 2000  # most random frames are invalid, and each was answered
        await assert_alive(bystander)
