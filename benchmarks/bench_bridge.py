"""Bridge benchmark on loopback: call_service RTT of a belief-sized payload vs raw websockets, topic fan-out.

    PYTHONPATH=. python benchmarks/bench_bridge.py [--calls 2000] [--duration 5]

1. RTT of `call_service` whose response carries a belief summary (50 x 11 x 2 float32 particles plus 200
   float32), through BridgeServer/BridgeClient, against two raw websockets baselines in the same run and
   process: (a) echo of the response's bytes, (b) a small request answered with those bytes.
   Goal: <= 1.5x raw.
2. rosbridge JSON on text frames: `call_service` of `time` (small reply) as JSON against the same call as
   msgpack, both from a raw websockets client that encodes its request and decodes the reply (goal: JSON
   within 2x of msgpack), and the belief summary's JSON size and encode time (a viewer's path, not a robot's).
3. A 100 Hz topic carrying the same belief to 10 BridgeClient subscribers: delivered rate and latency.
Results are written into docs/bridge.md by hand; the script prints a table.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import time

import numpy as np
from websockets.asyncio.client import connect
from websockets.asyncio.server import serve

from bridge import protocol as p
from bridge.client import BridgeClient
from bridge.server import BridgeServer


def belief() -> dict:
    rng = np.random.default_rng(0)
    return {
        "particles": rng.standard_normal((50, 11, 2)).astype(np.float32),  # M T+1 2
        "log_w": rng.standard_normal(200).astype(np.float32),
        "seq": 1,
        "robot_id": 3,
    }


def summary(samples: list[float]) -> str:
    s = sorted(samples)
    q = lambda f: s[min(len(s) - 1, int(f * len(s)))] * 1e6  # noqa: E731
    mean = statistics.fmean(s) * 1e6
    return f"median {q(0.5):7.1f} us  p90 {q(0.9):7.1f} us  p99 {q(0.99):7.1f} us  mean {mean:7.1f} us"


async def bench_rtt(calls: int) -> dict[str, float]:
    payload = belief()
    server = BridgeServer("127.0.0.1", 0)
    server.add_service("belief", lambda args: payload)
    response = p.encode({"op": "service_response", "service": "belief", "result": True, "values": payload, "id": 1})
    request = p.encode({"op": "call_service", "service": "belief", "args": {}, "id": 1})

    async def echo(ws):
        async for msg in ws:
            await ws.send(msg)

    async def answer(ws):
        async for _ in ws:
            await ws.send(response)

    results = {}
    async with (
        server,
        serve(echo, "127.0.0.1", 0, compression=None) as echo_srv,
        serve(answer, "127.0.0.1", 0, compression=None) as answer_srv,
    ):
        echo_url = f"ws://127.0.0.1:{echo_srv.sockets[0].getsockname()[1]}"
        answer_url = f"ws://127.0.0.1:{answer_srv.sockets[0].getsockname()[1]}"
        async with (
            BridgeClient(server.url) as client,
            connect(echo_url, compression=None) as e,
            connect(answer_url, compression=None) as a,
        ):
            # Interleave the three in rounds so drift (CPU frequency, other load) hits all alike.
            samples: dict[str, list[float]] = {"bridge": [], "raw_echo": [], "raw_answer": []}
            for i in range(calls + 200):
                t0 = time.perf_counter()
                values = await client.call("belief")
                t1 = time.perf_counter()
                await e.send(response)
                await e.recv()
                t2 = time.perf_counter()
                await a.send(request)
                await a.recv()
                t3 = time.perf_counter()
                if i >= 200:  # warm-up
                    samples["bridge"].append(t1 - t0)
                    samples["raw_echo"].append(t2 - t1)
                    samples["raw_answer"].append(t3 - t2)
            assert values["particles"].shape == (50, 11, 2)
    print(f"payload: response frame {len(response)} bytes, request frame {len(request)} bytes, {calls} calls")
    for name, s in samples.items():
        print(f"  {name:11s} {summary(s)}")
        results[name] = statistics.median(s)
    print(f"  ratio bridge / raw echo   (median): {results['bridge'] / results['raw_echo']:.2f}x")
    print(f"  ratio bridge / raw answer (median): {results['bridge'] / results['raw_answer']:.2f}x")
    return results


def summary_msg() -> dict:
    """A belief summary as the agent publishes it (agent/summary.py encode): 50 particles, T = 10, 2 neighbours."""
    rng = np.random.default_rng(1)
    return {
        "robot_id": 3,
        "seq": 1234,
        "t0": 1765870000.125,
        "dt": 0.1,
        "positions": rng.standard_normal((50, 11, 2)).astype(np.float32),  # M T+1 2
        "log_unary": rng.standard_normal(50).astype(np.float32),  # M
        "log_in": rng.standard_normal((2, 50)).astype(np.float32),  # neighbours M
        "neighbour_ids": np.array([1, 4], np.int64),
    }


async def bench_json(calls: int) -> dict[str, float]:
    server = BridgeServer("127.0.0.1", 0)
    json_request = json.dumps({"op": "call_service", "service": "time", "args": {}, "id": 1})
    msgpack_request = p.encode({"op": "call_service", "service": "time", "args": {}, "id": 1})
    samples: dict[str, list[float]] = {"json": [], "msgpack": []}
    async with server, connect(server.url, compression=None) as ws:
        for i in range(calls + 200):
            t0 = time.perf_counter()
            await ws.send(json_request)
            reply = json.loads(await ws.recv())
            t1 = time.perf_counter()
            await ws.send(msgpack_request)
            reply2 = p.decode(await ws.recv())
            t2 = time.perf_counter()
            if i >= 200:
                samples["json"].append(t1 - t0)
                samples["msgpack"].append(t2 - t1)
        assert reply["result"] is True and reply2["result"] is True
    print(f"call_service 'time' (small reply) from a raw websockets client, {calls} calls each, interleaved:")
    results = {}
    for name, s in samples.items():
        print(f"  {name:11s} {summary(s)}")
        results[name] = statistics.median(s)
    print(f"  ratio JSON / msgpack (median): {results['json'] / results['msgpack']:.2f}x")

    msg = summary_msg()
    frame = {"op": "publish", "topic": "belief", "msg": msg}
    text, packed = p.encode_json(frame), p.encode(frame)
    times = {"json": [], "msgpack": []}
    for _ in range(2000):
        t0 = time.perf_counter()
        p.encode_json(frame)
        t1 = time.perf_counter()
        p.encode(frame)
        t2 = time.perf_counter()
        times["json"].append(t1 - t0)
        times["msgpack"].append(t2 - t1)
    print("belief summary publish frame (50 x 11 x 2 positions, 50 log_unary, 2 x 50 log_in, 2 ids):")
    print(f"  JSON    {len(text.encode()):6d} bytes, encode {summary(times['json'])}")
    print(f"  msgpack {len(packed):6d} bytes, encode {summary(times['msgpack'])}")
    return results


async def bench_fanout(duration: float, subscribers: int = 10, rate: float = 100.0) -> None:
    server = BridgeServer("127.0.0.1", 0)
    server.add_topic("belief", "steinswarm/Belief")
    payload = belief()
    latencies: list[list[float]] = [[] for _ in range(subscribers)]
    async with server:
        clients = [BridgeClient(server.url) for _ in range(subscribers)]
        await asyncio.gather(*(c.connect() for c in clients))

        def on_msg(i):
            return lambda msg: latencies[i].append(time.perf_counter() - msg["t"])

        for i, c in enumerate(clients):
            await c.subscribe("belief", queue_length=1, callback=on_msg(i))
        loop = asyncio.get_running_loop()
        start = loop.time()
        sent = 0
        while loop.time() - start < duration:
            server.publish("belief", {**payload, "t": time.perf_counter(), "seq": sent})
            sent += 1
            await asyncio.sleep(max(0.0, start + sent / rate - loop.time()))
        elapsed = loop.time() - start
        await asyncio.sleep(0.2)  # let the last messages arrive
        await asyncio.gather(*(c.close() for c in clients))
    got = [len(x) for x in latencies]
    flat = [x for xs in latencies for x in xs]
    print(f"fan-out: {sent} messages at {sent / elapsed:.1f} Hz to {subscribers} subscribers, {elapsed:.1f} s")
    lo, hi = min(got), max(got)
    print(f"  delivered per subscriber: min {lo} max {hi} ({lo / sent:.1%} .. {hi / sent:.1%})")
    print(f"  total delivered {sum(got) / elapsed:.0f} msg/s; latency {summary(flat)}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=2000, help="service calls per variant (default 2000)")
    parser.add_argument("--duration", type=float, default=5.0, help="seconds of 100 Hz fan-out (default 5; 0 skips it)")
    args = parser.parse_args()
    asyncio.run(bench_rtt(args.calls))
    asyncio.run(bench_json(args.calls))
    if args.duration > 0:
        asyncio.run(bench_fanout(args.duration))


if __name__ == "__main__":
    main()
