"""The cost of one belief summary on the wire: encode once per publish, decode and validate per receiver.

Sender side, per publish: `summary.encode` + the bridge's msgpack publish frame (`protocol.encode`), done once and
shared by every subscriber (`BridgeServer.publish` caches the frame per codec). Receiver side, per message: the
client's frame parsing (`ClientSession.receive`: msgpack, array maps back to numpy, reply checks) + `summary.decode`
(every key, shape, dtype, NaN check) - what a neighbour subscription's callback does before the core keeps it.
Then what one robot sends per second: fully connected with a summary after every one of 3 iterations at 4 Hz (the
old exchange), and with the defaults (the k = `comm.max_neighbours` nearest at full rate, one summary per control
step; the others one per `comm.far_period`), and what encoding and decoding them costs.

    PYTHONPATH=. python benchmarks/bench_messages.py [--particles 50] [--horizon 10] [--k 6] [--repeat 5000]
"""

from __future__ import annotations

import argparse
import math
import platform
import time

import numpy as np

from agent import summary as sm
from bridge import protocol as bp
from bridge.session import ClientSession


def make_summary(particles: int, horizon: int, k: int, seed: int = 0) -> sm.BeliefSummary:
    rng = np.random.default_rng(seed)
    return sm.BeliefSummary(
        3,
        17,
        1_700_000_000.0,
        0.25,
        rng.normal(size=(particles, horizon + 1, 2)).astype(np.float32),
        rng.normal(size=particles).astype(np.float32),
        rng.normal(size=(k, particles)).astype(np.float32),
        np.arange(k, dtype=np.int64),
    )


def per_call_us(fn, repeat: int) -> tuple[float, float]:
    """Median and p90 of `fn()` in microseconds over `repeat` calls (in blocks of 50 to keep the timer out)."""
    block = 50
    times = []
    for _ in range(max(1, repeat // block)):
        t = time.perf_counter()
        for _ in range(block):
            fn()
        times.append((time.perf_counter() - t) / block * 1e6)
    return float(np.median(times)), float(np.percentile(times, 90))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=50)
    ap.add_argument("--horizon", type=int, default=10)
    ap.add_argument("--k", type=int, default=6, help="neighbourhood size (and rows of the summary's log_in)")
    ap.add_argument("--repeat", type=int, default=5000)
    ap.add_argument("--far-period", type=float, default=2.0, help="s between two summaries to a far robot")
    args = ap.parse_args()
    s = make_summary(args.particles, args.horizon, args.k)

    def send() -> bytes:
        return bp.encode(bp.to_frame(bp.Publish("belief", sm.encode(s))))

    frame = send()
    session = ClientSession()

    def receive() -> sm.BeliefSummary:
        _, reply, _ = session.receive(frame)
        return sm.decode(reply.msg, expect_particles=args.particles)

    assert np.array_equal(receive().positions, s.positions)
    enc = per_call_us(send, args.repeat)
    dec = per_call_us(receive, args.repeat)
    print(
        f"# {platform.processor() or platform.machine()}, python {platform.python_version()}, "
        f"{args.particles} particles, horizon {args.horizon}, {args.k} neighbours in log_in"
    )
    print(f"frame: {len(frame)} bytes")
    print(f"encode (once per publish, all subscribers): median {enc[0]:.1f} us, p90 {enc[1]:.1f} us")
    print(f"receive + decode + validate (per subscriber): median {dec[0]:.1f} us, p90 {dec[1]:.1f} us")
    print()
    print("| robots | exchange | summaries sent per robot [/s] | KB/s per robot | encode + decode [% core] |")
    print("|---|---|---|---|---|")
    for n in (4, 8, 16, 32):
        for name, rate, k, far_period in (
            ("all, every iteration", 12.0, n - 1, math.inf),
            (
                f"{min(args.k, n - 1)} nearest, once per step, others every {args.far_period:g} s",
                4.0,
                args.k,
                args.far_period,
            ),
        ):
            k = min(k, n - 1)
            msgs = rate * k + (n - 1 - k) / far_period
            cpu = (rate * enc[0] + msgs * dec[0]) / 1e6 * 100  # one encode per publish, one decode per message
            print(f"| {n} | {name} | {msgs:.0f} | {msgs * len(frame) / 1000:.0f} | {cpu:.2f} |")


if __name__ == "__main__":
    main()
