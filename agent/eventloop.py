"""The agent's event loop: it wakes for its timers only, and reads every socket that has data when it does.

An agent's work runs on timers: the tracker (20 Hz), the control step (4 Hz), the simulated MBot's world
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

    with asyncio.Runner(loop_factory=lambda: new_event_loop(max_wait=0.05)) as runner:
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
    every file object that is ready (see the module docstring). `wakeups` counts the sleeps."""

    def __init__(self, max_wait: float) -> None:
        if not (math.isfinite(max_wait) and max_wait > 0):
            raise ValueError(f"max_wait must be a positive number of seconds, got {max_wait!r}")
        super().__init__()
        self.max_wait = max_wait
        self.wakeups = 0

    def select(self, timeout: float | None = None) -> list[tuple[selectors.SelectorKey, int]]:
        wait = self.max_wait if timeout is None else min(timeout, self.max_wait)
        if wait > 0:
            time.sleep(wait)  # a signal ends it early only if its handler raises; asyncio's handler sets a flag
            self.wakeups += 1
        return super().select(0)


def new_event_loop(max_wait: float) -> asyncio.AbstractEventLoop:
    """An asyncio event loop around a `TickSelector(max_wait)`."""
    return asyncio.SelectorEventLoop(TickSelector(max_wait))
