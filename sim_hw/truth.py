"""The simulator's ground truth for a bridge topic: one robot's true pose at every world tick, sent in batches.

`TruthFeed` is a world controller (like `SimMBot`): after each tick it keeps the body's true pose, stamped with
the tick's wall-clock time (the world's utime, which `World.run` keeps on the wall clock), and every `every`
ticks hands the batch to `publish` as one message

    {"t": [t_1, ..., t_n], "x": [...], "y": [...], "theta": [...]}     (n = every; t in Unix seconds)

so that a 25 Hz world costs 5 messages a second rather than 25. The loopback swarm serves it as the
`true_pose` topic, which its monitor records (`agent.monitor.Monitor`); a real robot has no such topic.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from sim_hw.errors import SimConfigError
from sim_hw.world import World

TRUTH_TOPIC = "true_pose"
TRUTH_TYPE = "steinswarm/TruePoses"
TRUTH_KEYS = ("t", "x", "y", "theta")


class TruthFeed:
    """Batches one body's true pose per tick and publishes every `every` ticks (see the module docstring)."""

    def __init__(self, world: World, robot_id: int, publish: Callable[[dict[str, Any]], None], every: int = 5):
        if robot_id not in world.bodies:
            raise SimConfigError(f"robot {robot_id} is not in the world")
        if not (isinstance(every, int) and every >= 1):
            raise SimConfigError(f"every must be an int >= 1 (ticks per message), got {every!r}")
        self.robot_id, self.publish, self.every = robot_id, publish, every
        self._rows: list[tuple[float, float, float, float]] = []
        world.attach(self)

    def before_step(self, world: World, dt: float) -> None:
        pass

    def after_step(self, world: World, dt: float) -> None:
        b = world.bodies[self.robot_id]
        self._rows.append((world.utime() / 1e6, b.x, b.y, b.theta))
        if len(self._rows) >= self.every:
            self.flush()

    def start_realtime(self) -> None:
        pass

    def flush(self) -> None:
        """Publish the samples kept so far (nothing when there are none)."""
        if self._rows:
            cols = zip(*self._rows, strict=True)
            self._rows = []
            self.publish(dict(zip(TRUTH_KEYS, map(list, cols), strict=True)))


def truth_samples(msg: Any) -> list[tuple[float, float, float]] | None:
    """The (t, x, y) samples of a `true_pose` message, or None when it is not one (wrong keys, lengths or types)."""
    if not isinstance(msg, dict):
        return None
    cols = [msg.get(k) for k in TRUTH_KEYS]
    if not all(isinstance(c, list) for c in cols) or len({len(c) for c in cols}) != 1:
        return None
    if not all(isinstance(v, float | int) and not isinstance(v, bool) for c in cols for v in c):
        return None
    return [(float(t), float(x), float(y)) for t, x, y in zip(cols[0], cols[1], cols[2], strict=True)]
