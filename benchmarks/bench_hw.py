"""Benchmark of the hardware layer: LCM adapter latency on the event loop and simulated-world step cost.

    PYTHONPATH=. python benchmarks/bench_hw.py [--url memq://] [--messages 2000] [--robots 1 3 10 30]

Latency: one asyncio task publishes a pose2D_t, the adapter's reader delivers it to a typed callback,
which wakes the task; the round trip is one publish + one event-loop delivery + one decode. Use a udpm URL
only inside a private network namespace (see docs/hw.md). World step: wall time of one 25 Hz tick for R
robots, each with its own memq bus publishing odometry, velocity and (every 2.5 ticks) SLAM: the loopback
swarm's load.
"""

from __future__ import annotations

import argparse
import asyncio
import statistics
import time

from hw.lcm_adapter import LcmAdapter
from hw.mbot_lcm_msgs import pose2D_t
from sim_hw.mbot import SimMBot
from sim_hw.world import World


async def latency(url: str, n: int) -> list[float]:
    adapter = LcmAdapter(url)
    got = asyncio.Event()
    adapter.subscribe("BENCH_POSE", pose2D_t, lambda m, c: got.set())
    msg = pose2D_t()
    out = []
    for k in range(n):
        msg.utime = k
        got.clear()
        t0 = time.perf_counter()
        adapter.publish("BENCH_POSE", msg)
        await asyncio.wait_for(got.wait(), timeout=2.0)
        out.append(time.perf_counter() - t0)
    adapter.close()
    return out


def world_step(robots: int, ticks: int) -> float:
    world = World()
    adapters = [LcmAdapter(f"memq://bench-{k}") for k in range(robots)]
    for k, a in enumerate(adapters):
        SimMBot(a, robot_id=k, start=(k * 0.5, 0.0, 0.0), world=world)
    t0 = time.perf_counter()
    for _ in range(ticks):
        world.step()
        for a in adapters:
            a.drain()
    dt = (time.perf_counter() - t0) / ticks
    for a in adapters:
        a.close()
    return dt


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--url", default="memq://")
    p.add_argument("--messages", type=int, default=2000)
    p.add_argument("--robots", type=int, nargs="+", default=[1, 3, 10, 30])
    p.add_argument("--ticks", type=int, default=250)
    args = p.parse_args()
    lat = sorted(asyncio.run(latency(args.url, args.messages)))
    q = statistics.quantiles(lat, n=100)
    print(
        f"adapter round trip on {args.url}: median {statistics.median(lat) * 1e6:.0f} us, "
        f"p99 {q[98] * 1e6:.0f} us, max {lat[-1] * 1e6:.0f} us ({len(lat)} messages)"
    )
    for r in args.robots:
        dt = world_step(r, args.ticks)
        print(
            f"world step, {r:3d} robots: {dt * 1e3:.3f} ms per tick ({dt / 0.04 * 100:.1f} % of a 25 Hz tick)"
        )


if __name__ == "__main__":
    main()
