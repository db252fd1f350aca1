"""Scenes of the loopback swarm: where the robots start, where they go, and the obstacles they know of.

Pure: no processes, no sockets. The default is the paper's real-robot experiment, robots crossing paths on a
circle; any scene of `sim_hw.scene` (a file, or one of the paper's planning scenes by name) works too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from agent.config import ObstacleSpec
from agent.errors import AgentError
from sim_hw.scene import load_scene


@dataclass(frozen=True)
class SwarmScene:
    name: str
    starts: list[tuple[float, float]]
    goals: list[tuple[float, float]]
    obstacles: list[ObstacleSpec] = field(default_factory=list)
    bounds: tuple[float, float, float, float] = (-1.5, 1.5, -1.5, 1.5)


def circle_scene(n: int = 3, radius: float | None = None, name: str = "crossing") -> SwarmScene:
    """n robots on a circle (3 in a 3 m x 3 m room by default) whose goals are the opposite points."""
    if n < 1:
        raise AgentError(f"--robots must be >= 1, got {n}")
    r = radius if radius is not None else max(1.1, 0.8 * n / (2 * math.pi))
    ang = math.pi / 2 + 2 * math.pi * np.arange(n) / n  # n
    starts = [(round(r * math.cos(a), 4), round(r * math.sin(a), 4)) for a in ang]
    goals = [(-x, -y) for x, y in starts]
    half = max(1.5, r + 0.4)
    return SwarmScene(name, starts, goals, bounds=(-half, half, -half, half))


def load_swarm_scene(spec: str, robots: int | None = None, obstacle: bool = False) -> SwarmScene:
    """'crossing' / 'circle' (n robots on a circle), or a scene of `sim_hw.scene` by file or shipped name (its
    first `robots` robots); `obstacle` adds a 0.4 m box in the middle."""
    if spec in ("crossing", "circle"):
        scene = circle_scene(robots or 3, name=spec)
    else:
        sc = load_scene(spec)
        obs = [ObstacleSpec(o.shape, tuple(o.center), tuple(o.size), o.radius) for o in sc.obstacles]
        n = robots or sc.num_robots
        scene = SwarmScene(sc.name, list(sc.starts)[:n], list(sc.goals)[:n], obs, tuple(sc.bounds))
    if obstacle:
        scene = replace(scene, name=scene.name + "+obstacle", obstacles=[*scene.obstacles, _box()])
    return scene


def _box() -> ObstacleSpec:
    return ObstacleSpec("rectangle", (0.0, 0.0), size=(0.4, 0.4))
