"""The agent's event loop: it wakes for its timers only, and reads every socket that has data when it does.

An agent's work runs on timers: the tracker (12 Hz), the control step (4 Hz), the simulated MBot's world
(25 Hz), the motor deadman. Its input arrives in between: the neighbours' belief summaries and plans, the LCM
pose and velocity messages. With asyncio's own selector each arrival wakes the process on its own, and a
wake-up costs more than the few us of Python it starts (the sleep and the switch back, cold caches, the loop's
own step). An agent in the 16-robot circle slept and woke 80 times a second, 29 of them for a socket (strace).
`benchmarks/bench_wakeups.py` (timers at 20 and 25 Hz, 65 messages a second over 31 connections): 15.6 ms of CPU
a second and 106 sleeps on asyncio's loop, 13.2 ms and 40 sleeps on this one.

`TickSelector` is a selector whose `select(timeout)` sleeps for the whole `timeout` (the time to the loop's next
timer, at most `max_wait`) and then polls without waiting, so every socket that became readable meanwhile is
read in the wake-up of the next timer, before that timer's callback runs (asyncio handles I/O before timers in
one step). Nothing reaches the control step later than before: a summary is used at the next control step
either way, and the tracker's tick sees every pose message that arrived before it. What waits is the rest: a
request to this robot's bridge is answered up to one tick later (at most `max_wait`, the tracker's period), a
`time` call's round trip includes up to a tick of waiting on each end (the clock offset keeps the lowest round
trip of its samples, which bounds the error by half of it), and a signal is handled at the next tick.

With `grid` (the agent's default: the tracker's period, `comm.coalesce_timers`) the selector also wakes only
on a grid of that period: a timer due between two grid points runs at the later one, in one wake-up with every
other timer due by then, as the kernel's timer slack coalesces timers. An agent's timers run at rates that do not
share deadlines (the tracker 12 Hz, 20 Hz when this was measured, the simulated MBot 25 Hz, the deadman about
10 Hz, the heartbeat 10 Hz, the control step 4 Hz), and an agent with its simulated MBot and no goal woke 73
times a second (strace); on the grid it woke 20 times and took 0.013 of a core instead of 0.020-0.021
(`steinswarm agent --sim`, 15 s), and at 12 Hz it wakes 12 times and takes 0.007-0.008.
Each timer then runs up to a grid period late, but at the same phase every time: a loop on absolute deadlines
of the grid's period (the tracker) keeps its rate, and one of another period (the 25 Hz world) runs its due
ticks together (`World.run` catches up, nothing is dropped).

    with asyncio.Runner(loop_factory=lambda: new_event_loop(max_wait=0.05, grid=0.05)) as runner:
        runner.run(main())

The loop is a plain `asyncio.SelectorEventLoop`; only its selector differs.
"""

from __future__ import annotations

import asyncio
import math
import selectors
import time


class TickSelector(selectors.DefaultSelector):
    """A selector that sleeps until the loop's next timer (at most `max_wait` s) whatever arrives, then reports
    every file object that is ready (see the module docstring). With `grid` > 0 it wakes only at
    `origin + k * grid` (`origin`: when it was made; `time.monotonic`, the loop's clock). `wakeups` counts the
    sleeps."""

    def __init__(self, max_wait: float, grid: float = 0.0) -> None:
        if not (math.isfinite(max_wait) and max_wait > 0):
            raise ValueError(f"max_wait must be a positive number of seconds, got {max_wait!r}")
        if not (math.isfinite(grid) and grid >= 0):
            raise ValueError(f"grid must be 0 (off) or a positive number of seconds, got {grid!r}")
        super().__init__()
        self.max_wait = max_wait
        self.grid = grid
        self.origin = time.monotonic()
        self.wakeups = 0

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        wait = self.max_wait if timeout is None else min(timeout, self.max_wait)
        if wait > 0 and self.grid > 0:
            now = time.monotonic()
            k = (now + wait - self.origin) / self.grid
            if timeout is not None and timeout <= self.max_wait:
                # A timer's deadline: the grid point at or after it. One a hair before it counts (a loop of the
                # grid's period has its deadlines on grid points, up to float rounding), but never wake early.
                wait = max(wait, self.origin + math.ceil(k - 1e-6) * self.grid - now)
            else:  # nothing due within max_wait: the last grid point before then, if there is one
                point = self.origin + math.floor(k) * self.grid
                if point > now:
                    wait = point - now
        if wait > 0:
            time.sleep(wait)  # a signal ends it early only if its handler raises; asyncio's handler sets a flag
            self.wakeups += 1
        return super().select(0)


def new_event_loop(max_wait: float, grid: float = 0.0) -> asyncio.AbstractEventLoop:
    """An asyncio event loop around a `TickSelector(max_wait, grid)`."""
    return asyncio.SelectorEventLoop(TickSelector(max_wait, grid))
