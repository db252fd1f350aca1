"""The cost of one belief summary on the wire: encode once per publish, decode and validate per receiver.

Sender side, per publish: `summary.encode` + the bridge's msgpack publish frame (`protocol.encode`), done once and
shared by every subscriber (`BridgeServer.publish` caches the frame per codec). Receiver side, per message: the
client's frame parsing (`ClientSession.receive`: msgpack, array maps back to numpy, reply checks) + `summary.decode`
(every key, shape, dtype, NaN check) - what a neighbour subscription's callback does before the core keeps it.
Then the bytes per second one robot sends at 4 Hz x 3 iterations, fully connected vs. with a neighbourhood of k
robots at full rate and the rest throttled (`comm.max_neighbours`, `comm.far_period`).

    PYTHONPATH=. python benchmarks/bench_messages.py [--particles 50] [--horizon 10] [--k 4] [--repeat 5000]
"""

from __future__ import annotations

import argparse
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
    ap.add_argument("--k", type=int, default=4, help="neighbours in the summary's log_in (its neighbourhood)")
    ap.add_argument("--repeat", type=int, default=5000)
    ap.add_argument("--rate", type=float, default=12.0, help="summaries published per second (4 Hz x 3)")
    ap.add_argument("--far-period", type=float, default=0.5, help="s between two summaries to a far robot")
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
    print("| robots | full-rate peers | sent per robot [msg/s] | sent per robot [KB/s] | encode+decode CPU [% core] |")
    print("|---|---|---|---|---|")
    for n in (4, 8, 16, 32):
        for k in sorted({n - 1, min(args.k, n - 1)}, reverse=True):
            far = (n - 1 - k) / args.far_period
            msgs = args.rate * k + far
            cpu = (args.rate * enc[0] + msgs * dec[0]) / 1e6 * 100  # one encode per publish, one decode per message
            print(f"| {n} | {k} | {msgs:.0f} | {msgs * len(frame) / 1000:.0f} | {cpu:.1f} |")


if __name__ == "__main__":
    main()
