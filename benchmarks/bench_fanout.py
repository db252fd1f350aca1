"""CPU per message on both ends of the bridge, in two processes, as a swarm's agents pay it.

One process runs a `BridgeServer` that publishes a message (a `plan`, 0.2 KB, or a `belief` summary, 5.8 KB) at
`--rate` Hz; another holds `--subscribers` `BridgeClient` connections subscribed to it, at full rate or with a
throttle (`--throttle-ms`, as an agent subscribes to a far robot). Each side's CPU time (`time.process_time`)
over `--seconds` is divided by the messages it sent or received. A throttled subscriber costs its server only
the queueing per publish: the writer is woken when a frame is due, not per publish.

    PYTHONPATH=. python benchmarks/bench_fanout.py [--subscribers 20] [--rate 20] [--seconds 8]
        [--message plan|belief] [--throttle-ms 0]
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import platform
import time

import numpy as np

from agent import summary as sm
from benchmarks.bench_messages import make_summary
from bridge.client import BridgeClient
from bridge.server import BridgeServer

SUMMARY = make_summary(particles=50, horizon=10, k=6)  # built once: the loop pays what an agent's publish does


def message(kind: str) -> dict:
    if kind == "plan":
        return {"t0": time.time(), "dt": 0.25, "positions": np.zeros((11, 2), np.float32), "seq": 1, "held": []}
    return sm.encode(SUMMARY)  # as an agent publishes it: one encode per publish


async def serve(args: argparse.Namespace, ports: mp.Queue, results: mp.Queue) -> None:
    server = BridgeServer(host="127.0.0.1", port=0)
    server.add_topic("topic", "bench/Message")
    await server.start()
    ports.put(server.port)
    while server.clients < args.subscribers:
        await asyncio.sleep(0.05)
    await asyncio.sleep(0.5)
    loop = asyncio.get_running_loop()
    cpu, sent, start = time.process_time(), 0, loop.time()
    while loop.time() - start < args.seconds:
        server.publish("topic", message(args.message))
        sent += 1
        await asyncio.sleep(max(0.0, start + sent / args.rate - loop.time()))
    results.put((time.process_time() - cpu, sent))
    await asyncio.sleep(0.5)
    await server.stop()


def server_process(args: argparse.Namespace, ports: mp.Queue, results: mp.Queue) -> None:
    asyncio.run(serve(args, ports, results))


async def subscribe(args: argparse.Namespace, port: int) -> tuple[float, int]:
    got = [0]

    def count(_msg: object) -> None:
        got[0] += 1

    clients = []
    for _ in range(args.subscribers):
        c = BridgeClient(f"ws://127.0.0.1:{port}")
        await c.connect()
        await c.subscribe("topic", args.throttle_ms, queue_length=1, callback=count)
        clients.append(c)
    await asyncio.sleep(0.5)
    n0, cpu = got[0], time.process_time()
    await asyncio.sleep(args.seconds)
    out = time.process_time() - cpu, got[0] - n0
    for c in clients:
        await c.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subscribers", type=int, default=20, help="client connections subscribed (default 20)")
    ap.add_argument("--rate", type=float, default=20.0, help="publishes per second (default 20)")
    ap.add_argument("--seconds", type=float, default=8.0, help="measured time (default 8)")
    ap.add_argument("--message", choices=("plan", "belief"), default="plan")
    ap.add_argument("--throttle-ms", type=float, default=0.0, help="each subscription's throttle_rate (default 0)")
    args = ap.parse_args()
    if args.subscribers < 1 or args.rate <= 0 or args.seconds <= 0 or args.throttle_ms < 0:
        ap.error("--subscribers must be >= 1, --rate and --seconds > 0, --throttle-ms >= 0")
    ports, results = mp.Queue(), mp.Queue()
    proc = mp.Process(target=server_process, args=(args, ports, results))
    proc.start()
    try:
        client_cpu, received = asyncio.run(subscribe(args, ports.get(timeout=30)))
        server_cpu, published = results.get(timeout=30 + args.seconds)
    finally:
        proc.join(timeout=10)
        if proc.is_alive():
            proc.kill()
    print(
        f"# {platform.processor() or platform.machine()}, python {platform.python_version()}: {args.message} "
        f"at {args.rate:g} Hz to {args.subscribers} subscribers, throttle {args.throttle_ms:g} ms, "
        f"{args.seconds:g} s"
    )
    print(
        f"server: {published} publishes, {server_cpu / (published * args.subscribers) * 1e6:.0f} us CPU per "
        f"publish and subscriber ({server_cpu / args.seconds:.3f} of a core)"
    )
    print(
        f"clients: {received} received, {client_cpu / max(received, 1) * 1e6:.0f} us CPU per message received "
        f"({client_cpu / args.seconds:.3f} of a core)"
    )


if __name__ == "__main__":
    main()
