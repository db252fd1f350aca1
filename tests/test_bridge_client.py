"""The asyncio bridge client against a real server on loopback: calls, subscriptions, timeouts, reconnect."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from bridge import protocol as p
from bridge.client import (
    BridgeClient,
    ConnectionLost,
    RequestRefused,
    RequestTimeout,
    ServiceFailed,
    normalize_url,
)
from bridge.server import BridgeServer, ServiceError
from tests.bridge_helpers import UNIT

pytestmark = pytest.mark.timeout(60)


def make_server(port: int = 0, **kwargs) -> tuple[BridgeServer, list]:
    server = BridgeServer("127.0.0.1", port, **kwargs)
    commands: list = []
    server.add_topic("belief", "steinswarm/Belief")
    server.add_topic("cmd", "twist", writable=True, handler=commands.append, schema=p.Schema({"vx": float}))

    async def sleepy(args):
        await asyncio.sleep(args["s"])
        return "done"

    def refuse(args):
        raise ServiceError("busy")

    server.add_service("sleepy", sleepy)
    server.add_service("refuse", refuse)
    server.add_service("stop", lambda a: {"stopped": True}, commanding=True)
    return server, commands


def test_normalize_url_defaults():
    """Bare hosts and host:port become ws:// URLs with port 9090 by default."""
    assert normalize_url("robot2.local") == "ws://robot2.local:9090"
    assert normalize_url("10.0.0.5:9000") == "ws://10.0.0.5:9000"
    assert normalize_url("ws://[::1]") == "ws://[::1]:9090"
    assert normalize_url("ws://h:1/x") == "ws://h:1/x"


async def test_call_subscribe_publish_round_trip():
    """call returns values, subscribe iterates messages with arrays, publish is acknowledged."""
    server, commands = make_server()
    async with server, BridgeClient(server.url) as client:
        assert (await client.call("info"))["protocol_version"] == 1
        sub = await client.subscribe("belief")
        server.publish("belief", {"x": np.ones((2, 2), np.float32)})
        msg = await sub.get(timeout=20 * UNIT)
        np.testing.assert_array_equal(msg["x"], np.ones((2, 2)))
        await client.publish("cmd", {"vx": 0.5})
        await client.publish("cmd", {"vx": 0.25}, wait=False)
        await client.call("time")  # ordered after the unacknowledged publish
        assert commands == [{"vx": 0.5}, {"vx": 0.25}]
        await sub.close()
        assert server.publish("belief", 1) == 0


async def test_callback_subscription():
    """A subscription with a callback calls it (sync or async) for each message."""
    server, _ = make_server()
    seen: list = []
    got = asyncio.Event()

    async def on_msg(msg):
        seen.append(msg)
        if len(seen) == 3:
            got.set()

    async with server, BridgeClient(server.url) as client:
        await client.subscribe("belief", queue_length=5, callback=on_msg)
        for i in range(3):
            server.publish("belief", i)
        await asyncio.wait_for(got.wait(), 20 * UNIT)
    assert seen == [0, 1, 2]


async def test_errors_map_to_exceptions():
    """Bad requests raise RequestRefused, result false ServiceFailed, slow replies RequestTimeout."""
    server, _ = make_server()
    async with server, BridgeClient(server.url) as client:
        with pytest.raises(RequestRefused, match="unknown service 'nope'"):
            await client.call("nope")
        with pytest.raises(RequestRefused, match="unknown topic 'nope'"):
            await client.subscribe("nope")
        with pytest.raises(RequestRefused, match=r"cmd\.vx is nan"):
            await client.publish("cmd", {"vx": float("nan")})
        with pytest.raises(ServiceFailed, match="service 'refuse' failed: busy") as info:
            await client.call("refuse")
        assert info.value.values == {"error": "busy"}
        with pytest.raises(RequestTimeout, match="no reply to call_service within"):
            await client.call("sleepy", {"s": 10 * UNIT}, timeout=UNIT)
        assert await client.call("sleepy", {"s": 0}) == "done"  # the late reply matched nothing
        with pytest.raises(p.UsageError, match="already subscribed"):
            await client.subscribe("belief")
            await client.subscribe("belief")


async def test_token_auth_from_client():
    """The client authenticates with its token; a wrong token fails connect with RequestRefused."""
    server, _ = make_server(token="k")
    async with server:
        async with BridgeClient(server.url, token="k") as client:
            assert await client.call("stop") == {"stopped": True}
        async with BridgeClient(server.url) as anonymous:
            with pytest.raises(RequestRefused, match="not authenticated"):
                await anonymous.call("stop")
        bad = BridgeClient(server.url, token="wrong")
        with pytest.raises(RequestRefused, match="auth failed"):
            await bad.connect()
        assert bad.close_code == p.CLOSE_AUTH_FAILED


async def test_connect_failure_raises_connection_lost():
    """Connecting to a port nobody listens on raises ConnectionLost naming the URL."""
    server, _ = make_server()
    await server.start()
    url = server.url
    await server.stop()
    with pytest.raises(ConnectionLost, match=r"cannot connect to ws://127\.0\.0\.1"):
        await BridgeClient(url).connect()


async def test_reconnect_after_server_restart_resubscribes():
    """After the server restarts, the client reconnects with backoff, re-subscribes and calls on_reconnect."""
    server, _ = make_server()
    await server.start()
    port = server.port
    reconnected = asyncio.Event()
    client = BridgeClient(server.url, backoff_initial=2 * UNIT, backoff_max=8 * UNIT, on_reconnect=reconnected.set)
    await client.connect()
    try:
        sub = await client.subscribe("belief", queue_length=3)
        pending = asyncio.create_task(client.call("sleepy", {"s": 100 * UNIT}, timeout=200 * UNIT))
        await asyncio.sleep(UNIT)
        assert client.dropped_at is None
        stopped = asyncio.get_running_loop().time()
        await server.stop()
        with pytest.raises(ConnectionLost):
            await pending  # in-flight requests fail at once, they do not wait for their timeout
        assert not client.connected
        assert stopped <= client.dropped_at <= asyncio.get_running_loop().time()  # when it found the drop
        with pytest.raises(ConnectionLost, match="not connected"):
            await client.call("time")
        await asyncio.sleep(10 * UNIT)  # down for a while: the client must back off, not spin
        server2, _ = make_server(port=port)
        await server2.start()
        try:
            await asyncio.wait_for(reconnected.wait(), 60 * UNIT)
            assert client.connected and client.reconnects == 1 and client.dropped_at is None
            # Four 10-unit windows need at most a handful of attempts with doubling backoff from 2 units.
            assert client.attempts <= 6, client.attempts
            assert server2.publish("belief", {"after": "restart"}) == 1  # re-subscribed
            assert await sub.get(timeout=20 * UNIT) == {"after": "restart"}
            assert (await client.call("time"))["utime"] > 0
        finally:
            await server2.stop()
    finally:
        await client.close()


async def test_no_reconnect_when_disabled():
    """With reconnect=False the client stays down after the server goes away."""
    server, _ = make_server()
    await server.start()
    client = BridgeClient(server.url, reconnect=False)
    await client.connect()
    await server.stop()
    await asyncio.sleep(2 * UNIT)
    assert not client.connected and client.attempts == 0
    await client.close()


async def test_many_clients_subscribe_and_call():
    """Twenty BridgeClients at once each get every publish and their own call replies."""
    server, _ = make_server()
    async with server:
        clients = [BridgeClient(server.url) for _ in range(20)]
        await asyncio.gather(*(c.connect() for c in clients))
        try:
            subs = await asyncio.gather(*(c.subscribe("belief", queue_length=10) for c in clients))
            for i in range(5):
                server.publish("belief", i)
            for sub in subs:
                assert [await sub.get(timeout=20 * UNIT) for _ in range(5)] == [0, 1, 2, 3, 4]
            results = await asyncio.gather(*(c.call("sleepy", {"s": UNIT}) for c in clients))
            assert results == ["done"] * 20
        finally:
            await asyncio.gather(*(c.close() for c in clients))


async def test_timeout_applies_while_a_send_is_blocked():
    """A request stuck in send (peer stops reading, buffers full) still fails with RequestTimeout in time."""
    from websockets.asyncio.server import serve

    stop = asyncio.Event()

    async def never_reads(ws):
        await stop.wait()
        ws.transport.abort()  # a clean close would wait for its frame behind the unread megabytes

    # max_queue=1: the peer stops reading the socket after one frame; max_size=None: big frames do not close it.
    async with serve(never_reads, "127.0.0.1", 0, max_size=None, max_queue=1, compression=None) as peer:
        url = f"ws://127.0.0.1:{peer.sockets[0].getsockname()[1]}"
        async with BridgeClient(url, reconnect=False) as client:
            loop = asyncio.get_running_loop()
            blob = bytes(4 << 20)
            blocked = False
            for _ in range(32):  # 128 MiB at most; loopback socket buffers fill long before
                start = loop.time()
                with pytest.raises(RequestTimeout, match="no reply to call_service within"):
                    await client.call("x", {"blob": blob}, timeout=2 * UNIT)
                assert loop.time() - start < 10 * UNIT
                if client._ws.transport.get_write_buffer_size() > 1 << 20:  # the last send was stuck in drain
                    blocked = True
                    break
            assert blocked
            stop.set()


async def test_concurrent_calls_get_their_own_replies_out_of_order():
    """Many calls in flight on one client each get their own reply, whichever order the replies come in."""
    server, _ = make_server()
    async with server, BridgeClient(server.url) as client:
        delays = [(7 * i % 5) * UNIT / 2 for i in range(30)]
        calls = [client.call("sleepy", {"s": d}) for d in delays] + [client.call("time") for _ in range(10)]
        results = await asyncio.gather(*calls)
        assert results[:30] == ["done"] * 30
        assert all(r["utime"] > 0 for r in results[30:])
        assert len(client._table) == 0


async def test_reply_to_a_waiting_call_arrives_after_the_reading_call_timed_out():
    """A call whose reply comes after an earlier call (the one reading the socket) timed out still gets it."""
    server, _ = make_server()
    async with server, BridgeClient(server.url) as client:
        slow = asyncio.create_task(client.call("sleepy", {"s": 8 * UNIT}, timeout=2 * UNIT))
        await asyncio.sleep(0)  # slow sends first and reads the socket
        other = asyncio.create_task(client.call("sleepy", {"s": 4 * UNIT}, timeout=40 * UNIT))
        with pytest.raises(RequestTimeout):
            await slow
        assert not other.done()
        assert await asyncio.wait_for(other, 40 * UNIT) == "done"
        assert await client.call("time", timeout=20 * UNIT)  # the late reply to `slow` matched nothing


async def test_refused_publish_without_wait_reaches_on_status_on_an_idle_client():
    """A publish sent without waiting that the server refuses is reported to on_status, with no call pending."""
    server, _ = make_server()
    async with server, BridgeClient(server.url) as client:
        statuses: list[p.Status] = []
        got = asyncio.Event()
        client.on_status = lambda status: (statuses.append(status), got.set())
        await client.publish("nope", {"vx": 1.0}, wait=False)
        await asyncio.wait_for(got.wait(), 20 * UNIT)
        assert statuses[0].level == "error" and "unknown topic 'nope'" in statuses[0].msg


async def test_call_in_flight_fails_at_once_when_the_server_goes_away():
    """With no subscription (the caller reads its own reply), a server stop fails the call and marks the drop."""
    server, _ = make_server()
    await server.start()
    client = BridgeClient(server.url, reconnect=False)
    await client.connect()
    try:
        loop = asyncio.get_running_loop()
        pending = asyncio.create_task(client.call("sleepy", {"s": 100 * UNIT}, timeout=200 * UNIT))
        await asyncio.sleep(UNIT)
        start = loop.time()
        await server.stop()
        with pytest.raises(ConnectionLost):
            await pending
        assert loop.time() - start < 20 * UNIT
        for _ in range(20):
            if not client.connected:
                break
            await asyncio.sleep(UNIT)
        assert not client.connected
    finally:
        await client.close()


async def test_resubscribe_changes_the_throttle_in_place():
    """A full-rate subscription throttled to one message per 300 ms and back, keeping its callback; a topic not
    subscribed is refused."""
    server, _ = make_server()
    got: list = []
    async with server, BridgeClient(server.url) as client:
        await client.subscribe("belief", callback=got.append)

        async def publish_for(seconds: float) -> int:
            n0 = len(got)
            for i in range(int(seconds / 0.02)):
                server.publish("belief", {"i": i})
                await asyncio.sleep(0.02)
            await asyncio.sleep(0.05)
            return len(got) - n0

        assert await publish_for(0.6) > 15  # ~30 published, all delivered at full rate
        await client.resubscribe("belief", throttle_rate=300)
        assert 1 <= await publish_for(0.6) <= 4  # one per 300 ms
        await client.resubscribe("belief", throttle_rate=0)
        assert await publish_for(0.6) > 15
        with pytest.raises(p.UsageError, match="not subscribed to 'cmd'"):
            await client.resubscribe("cmd", throttle_rate=10)
