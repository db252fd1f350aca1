"""The agent's event loop (`agent.eventloop`): woken by its timers only, reading what arrived then."""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import pytest

from agent.eventloop import TickSelector, new_event_loop
from bridge.client import BridgeClient
from bridge.server import BridgeServer


def _arrival_and_timer(loop_factory, timer_s: float = 0.08, send_at_s: float = 0.01):
    """Data written to a socket `send_at_s` after the start of a `timer_s` timer: when each callback ran, in
    the order they ran (s since the start)."""
    a, b = socket.socketpair()
    ran: list[tuple[str, float]] = []

    async def main() -> None:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        done = asyncio.Event()

        def readable() -> None:
            b.recv(100)
            ran.append(("read", loop.time() - t0))

        def timer() -> None:
            ran.append(("timer", loop.time() - t0))
            done.set()

        loop.add_reader(b.fileno(), readable)
        loop.call_later(timer_s, timer)
        threading.Timer(send_at_s, a.send, (b"x",)).start()  # from outside the loop, as a neighbour's bytes come
        await done.wait()
        await asyncio.sleep(0)
        loop.remove_reader(b.fileno())

    try:
        with asyncio.Runner(loop_factory=loop_factory) as runner:
            runner.run(main())
    finally:
        a.close()
        b.close()
    return ran


def test_data_waits_for_the_next_timer_and_is_read_before_it():
    ran = _arrival_and_timer(lambda: new_event_loop(max_wait=1.0))
    assert [name for name, _ in ran] == ["read", "timer"]  # I/O first, in the timer's wake-up
    (_, read_at), (_, timer_at) = ran
    assert read_at >= 0.08 - 0.005  # not at 0.01 s, when it arrived
    assert timer_at - read_at < 0.005


def test_asyncios_own_loop_reads_at_once():
    """The contrast: the same arrival wakes the default loop straight away."""
    ran = _arrival_and_timer(None)
    assert [name for name, _ in ran] == ["read", "timer"]
    assert ran[0][1] < 0.06


def test_without_timers_data_is_read_within_max_wait():
    ran = _arrival_and_timer(lambda: new_event_loop(max_wait=0.03), timer_s=0.5, send_at_s=0.1)
    read_at = ran[0][1]
    assert ran[0][0] == "read" and 0.1 <= read_at <= 0.1 + 0.03 + 0.02


def test_the_wakeups_are_the_timers():
    """A 20 Hz timer and a flood of arrivals in between: the loop sleeps about 20 times a second, not per
    message (asyncio's own loop would wake about 100 times here)."""
    selector = TickSelector(max_wait=0.05)
    a, b = socket.socketpair()
    got = bytearray()
    stop = threading.Event()

    def flood() -> None:
        while not stop.is_set():
            a.send(b"y")
            time.sleep(0.005)

    async def main() -> None:
        loop = asyncio.get_running_loop()
        loop.add_reader(b.fileno(), lambda: got.extend(b.recv(4096)))
        nxt = loop.time()
        for _ in range(10):
            nxt += 0.05
            await asyncio.sleep(max(0.0, nxt - loop.time()))
        loop.remove_reader(b.fileno())

    sender = threading.Thread(target=flood)
    sender.start()
    try:
        with asyncio.Runner(loop_factory=lambda: asyncio.SelectorEventLoop(selector)) as runner:
            runner.run(main())
    finally:
        stop.set()
        sender.join()
        a.close()
        b.close()
    assert len(got) >= 30  # ~100 arrivals in 0.5 s (fewer on a loaded machine), all read
    assert selector.wakeups <= 20  # 10 timer ticks, the runner's own start and end, a margin


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_max_wait_must_be_positive_and_finite(bad):
    with pytest.raises(ValueError, match="max_wait must be a positive number of seconds"):
        TickSelector(bad)


@pytest.mark.parametrize("bad", [-0.05, float("nan"), float("inf")])
def test_the_grid_must_be_zero_or_positive_and_finite(bad):
    with pytest.raises(ValueError, match=r"grid must be 0 \(off\) or a positive number of seconds"):
        TickSelector(0.05, grid=bad)


def _timers_on_a_grid(offsets: list[float], grid: float) -> tuple[list[tuple[float, float]], int]:
    """Timers due at `offsets` s after the grid point 2 grid periods on from the selector's origin: for each, when
    it was due and when it ran (s after that grid point), and the selector's sleeps meanwhile."""
    selector = TickSelector(max_wait=grid, grid=grid)
    ran: list[tuple[float, float]] = []

    async def main() -> int:
        loop = asyncio.get_running_loop()
        base = selector.origin + 2 * grid
        done = asyncio.Event()
        await asyncio.sleep(max(0.0, base - 0.5 * grid - loop.time()))
        before = selector.wakeups
        for off in offsets:
            loop.call_at(base + off, lambda off=off: ran.append((off, loop.time() - base)))
        loop.call_at(base + max(offsets), done.set)
        await done.wait()
        return selector.wakeups - before

    with asyncio.Runner(loop_factory=lambda: asyncio.SelectorEventLoop(selector)) as runner:
        sleeps = runner.run(main())
    return ran, sleeps


def test_timers_between_grid_points_run_together_at_the_next_one():
    """Timers 20, 50 and 80 ms into a 100 ms grid period all run at its end, in one wake-up; a timer on a grid
    point runs on it (a hair's rounding before it does not cost a period)."""
    ran, sleeps = _timers_on_a_grid([0.12, 0.15, 0.18, 0.2 - 1e-9], grid=0.1)
    assert [due for due, _ in ran] == [0.12, 0.15, 0.18, 0.2 - 1e-9]
    for due, at in ran:
        assert at >= due  # never early
        assert 0.2 <= at < 0.2 + 0.04, (due, at)  # at the grid point (a loaded machine oversleeps a little)
    assert sleeps <= 2  # the sleep to the grid point (and the half period before the timers were set)


def test_without_a_grid_each_timer_wakes_the_loop_at_its_own_time():
    """The contrast, on the same selector without a grid."""
    selector = TickSelector(max_wait=0.1)
    ran: list[tuple[float, float]] = []

    async def main() -> None:
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        for off in (0.02, 0.05, 0.08):
            loop.call_at(t0 + off, lambda off=off: ran.append((off, loop.time() - t0)))
        await asyncio.sleep(0.09)

    with asyncio.Runner(loop_factory=lambda: asyncio.SelectorEventLoop(selector)) as runner:
        runner.run(main())
    for due, at in ran:
        assert due <= at < due + 0.015, (due, at)


def test_a_loop_of_the_grid_period_keeps_its_rate_on_the_grid():
    """A 20 Hz loop on absolute deadlines (as the tracker) and a 25 Hz one (as the simulated MBot) on a 50 ms
    grid: both run every tick they are due (the 25 Hz one two at some grid points), and the loop sleeps only at
    grid points, about 20 times a second."""
    grid = 0.05
    selector = TickSelector(max_wait=grid, grid=grid)
    ticks = {20.0: [], 25.0: []}

    async def every(hz: float) -> None:  # for one second
        loop = asyncio.get_running_loop()
        nxt = loop.time()
        for _ in range(round(hz)):
            nxt += 1.0 / hz
            await asyncio.sleep(max(0.0, nxt - loop.time()))
            ticks[hz].append(loop.time())

    async def main() -> int:
        before = selector.wakeups
        await asyncio.gather(every(20.0), every(25.0))
        return selector.wakeups - before

    with asyncio.Runner(loop_factory=lambda: asyncio.SelectorEventLoop(selector)) as runner:
        sleeps = runner.run(main())
    assert len(ticks[20.0]) == 20 and len(ticks[25.0]) == 25
    phases = [((at - selector.origin) / grid) % 1.0 for at in ticks[20.0] + ticks[25.0]]
    on_grid = sum(p < 0.3 for p in phases)  # just after a grid point (15 ms: oversleeping on a loaded machine)
    assert on_grid >= 0.8 * len(phases), sorted(phases)  # without the grid the 25 Hz ones spread over the period
    assert sleeps <= 22  # 20 grid points in the second, and a margin (asyncio alone: 40 here)


def test_a_bridge_works_on_the_tick_loop():
    """A server and a client on one tick loop (real loopback sockets): a call is answered, a subscription
    delivers, each within a few ticks."""

    async def main() -> tuple[float, list]:
        server = BridgeServer("127.0.0.1", 0)
        server.add_topic("t", "test/T")
        server.add_service("echo", lambda args: {"v": args.get("v")})
        await server.start()
        got: list = []
        client = BridgeClient(server.url)
        try:
            await client.connect()
            t = time.monotonic()
            reply = await client.call("echo", {"v": 3}, timeout=2.0)
            took = time.monotonic() - t
            assert reply == {"v": 3}
            await client.subscribe("t", callback=got.append)
            for i in range(3):
                server.publish("t", {"i": i})
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.1)
        finally:
            await client.close()
            await server.stop()
        return took, got

    with asyncio.Runner(loop_factory=lambda: new_event_loop(max_wait=0.02)) as runner:
        took, got = runner.run(main())
    assert took < 0.2
    assert got == [{"i": 0}, {"i": 1}, {"i": 2}]
