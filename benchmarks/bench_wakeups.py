"""What wake-ups cost a process shaped like an agent, with asyncio's own loop and with `agent.eventloop`'s.

The receiving process runs two timer loops that do nothing (a 20 Hz tracker, a 25 Hz simulator) and reads
`--connections` loopback TCP connections, over which a second process sends 0.2 KB messages at random moments,
`--rate` a second in all (an agent in the 32-robot circle receives about 65). Its CPU time
(`time.process_time`) over `--seconds` is reported per second, with how often it slept and woke, for each loop:
`asyncio` (woken by every arrival), `ticks` (`TickSelector`: woken by its timers only, reading what arrived
then) and `grid` (the same, woken only on a 50 ms grid: the 25 Hz timer runs at the next 20 Hz tick, the
agent's default `comm.coalesce_timers`). All runs see the same messages at the same moments (the same seed).

    PYTHONPATH=. python benchmarks/bench_wakeups.py [--rate 65] [--connections 31] [--seconds 10]
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import platform
import random
import socket
import time

from agent.eventloop import new_event_loop

MESSAGE = b"x" * 200


class Counter(asyncio.Protocol):
    received = 0

    def data_received(self, data: bytes) -> None:
        Counter.received += len(data)


async def receive(seconds: float, ports: mp.Queue, ready: mp.Event) -> dict[str, float]:
    loop = asyncio.get_running_loop()
    server = await loop.create_server(Counter, "127.0.0.1", 0)
    ports.put(server.sockets[0].getsockname()[1])

    async def tick(hz: float) -> None:
        nxt = loop.time()
        while True:
            nxt += 1.0 / hz
            await asyncio.sleep(max(0.0, nxt - loop.time()))

    tasks = [asyncio.create_task(tick(20.0)), asyncio.create_task(tick(25.0))]
    await asyncio.to_thread(ready.wait)
    await asyncio.sleep(1.0)  # settle
    sleeps0, cpu0, got0 = _sleeps(), time.process_time(), Counter.received
    await asyncio.sleep(seconds)
    cpu, got, sleeps = time.process_time() - cpu0, Counter.received - got0, _sleeps() - sleeps0
    for t in tasks:
        t.cancel()
    server.close()
    return {
        "cpu_ms_per_s": 1000 * cpu / seconds,
        "messages_per_s": got / len(MESSAGE) / seconds,
        "sleeps_per_s": sleeps / seconds,
    }


def _sleeps() -> int:
    """Voluntary context switches of this process so far: how often it slept."""
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("voluntary_ctxt_switches"))


def run_receiver(mode: str, seconds: float, ports: mp.Queue, ready: mp.Event, out: mp.Queue) -> None:
    factory = {
        "asyncio": None,
        "ticks": lambda: new_event_loop(max_wait=0.05),
        "grid": lambda: new_event_loop(max_wait=0.05, grid=0.05),
    }[mode]
    with asyncio.Runner(loop_factory=factory) as runner:
        out.put(runner.run(receive(seconds, ports, ready)))


def run_sender(port: int, connections: int, rate: float, seconds: float, seed: int, ready: mp.Event) -> None:
    socks = [socket.create_connection(("127.0.0.1", port)) for _ in range(connections)]
    rng = random.Random(seed)
    ready.set()
    end = time.monotonic() + seconds + 2.0
    try:
        while time.monotonic() < end:
            time.sleep(rng.expovariate(rate))
            rng.choice(socks).sendall(MESSAGE)
    except OSError:  # the receiver is done and closed its side
        pass
    for s in socks:
        s.close()


def measure(mode: str, args: argparse.Namespace) -> dict[str, float]:
    ports, out, ready = mp.Queue(), mp.Queue(), mp.Event()
    receiver = mp.Process(target=run_receiver, args=(mode, args.seconds, ports, ready, out))
    receiver.start()
    sender = mp.Process(
        target=run_sender, args=(ports.get(timeout=10), args.connections, args.rate, args.seconds, args.seed, ready)
    )
    sender.start()
    try:
        return out.get(timeout=args.seconds + 30)
    finally:  # also when the receiver failed: no process is left behind
        for proc in (receiver, sender):
            proc.join(timeout=args.seconds + 5)
            if proc.is_alive():
                proc.kill()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=65.0, help="messages a second in all (default 65)")
    ap.add_argument("--connections", type=int, default=31, help="connections they come over (default 31)")
    ap.add_argument("--seconds", type=float, default=10.0, help="measured seconds per loop (default 10)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.rate <= 0 or args.connections < 1 or args.seconds <= 0:
        ap.error("--rate and --seconds must be positive and --connections at least 1")
    print(
        f"{platform.machine()}, Python {platform.python_version()}: timers at 20 and 25 Hz, {args.rate:g} messages "
        f"a second over {args.connections} connections, {args.seconds:g} s"
    )
    print("| loop | CPU [ms per s] | messages read per s | sleeps per s |")
    print("|---|---|---|---|")
    for mode in ("asyncio", "ticks", "grid"):
        r = measure(mode, args)
        print(f"| {mode} | {r['cpu_ms_per_s']:.2f} | {r['messages_per_s']:.1f} | {r['sleeps_per_s']:.1f} |")


if __name__ == "__main__":
    main()
