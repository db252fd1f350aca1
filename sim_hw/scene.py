"""Scenes: the world a simulated multi-robot run takes place in, as a TOML file.

    name = "example"
    bounds = [0.0, 10.0, 0.0, 10.0]     # xmin, xmax, ymin, ymax
    robot_radius = 0.2                  # optional (defaults below)
    [[obstacles]]
    shape = "rectangle"                 # or "circle" with `radius = r`
    center = [5.0, 5.0]
    size = [1.0, 2.0]                   # width (x), height (y)
    [[robots]]
    start = [1.0, 1.0]
    goal = [9.0, 9.0]

Both simulated runs read this format: `steinswarm plan` (experiments/planning) and the loopback swarm
`steinswarm swarm --scene` (agent/). It lives here, next to the simulated world, so that neither of those imports
the other. The paper's planning scenes ship as package data in `sim_hw/scenes/`: `load_scene("swap_rooms")` finds
one by name, `load_scene("my.toml")` reads a file. Errors (`SceneError`) name the file, the key and what was
expected; no torch.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from sim_hw.errors import SceneError

__all__ = [
    "OPTIONAL",
    "PAPER_SCENES",
    "Obstacle",
    "Scene",
    "SceneError",
    "load_scene",
    "parse_scene",
    "read_scene",
    "resolve",
    "scene_names",
]

PAPER_SCENES = ("swap_rooms", "squares_swap", "squares_3x3_cross", "obstacles_mix_circle", "end_of_lessons")

OPTIONAL = {"robot_radius": 0.2, "dt": 0.1, "horizon": 20, "time_limit": 60.0, "goal_tolerance": 0.3}


@dataclass(frozen=True)
class Obstacle:
    shape: str  # "rectangle" or "circle"
    center: tuple[float, float]
    size: tuple[float, float] = (0.0, 0.0)  # rectangles
    radius: float = 0.0  # circles


@dataclass(frozen=True)
class Scene:
    name: str
    bounds: tuple[float, float, float, float]
    starts: list[tuple[float, float]]
    goals: list[tuple[float, float]]
    obstacles: list[Obstacle] = field(default_factory=list)
    robot_radius: float = 0.2
    dt: float = 0.1
    horizon: int = 20
    time_limit: float = 60.0
    goal_tolerance: float = 0.3
    source: str = ""

    @property
    def num_robots(self) -> int:
        return len(self.starts)


def scene_names() -> list[str]:
    """Names of the scenes shipped with the package."""
    root = resources.files("sim_hw") / "scenes"
    return sorted(p.name[: -len(".toml")] for p in root.iterdir() if p.name.endswith(".toml"))


def resolve(name_or_path: str) -> list[str]:
    """`all` -> the paper's five evaluation scenes; a shipped name -> itself; otherwise a path."""
    if name_or_path == "all":
        return list(PAPER_SCENES)
    return [name_or_path]


def load_scene(name_or_path: str | Path) -> Scene:
    """Load a scene from a file path or by the name of a shipped scene."""
    path = Path(name_or_path)
    if path.suffix != ".toml" and not path.exists():
        shipped = resources.files("sim_hw") / "scenes" / f"{name_or_path}.toml"
        if not shipped.is_file():
            raise SceneError(
                f"no scene file {name_or_path!r} and no shipped scene of that name (have: {scene_names()})"
            )
        return parse_scene(shipped.read_text(), str(name_or_path))
    return read_scene(path)


def read_scene(path: str | Path) -> Scene:
    """Read and check a scene file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as exc:
        raise SceneError(f"{path}: cannot read scene file ({exc.strerror})") from exc
    return parse_scene(text, str(path))


def _number(src: str, key: str, v: object) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise SceneError(f"{src}: {key} must be a finite number, got {v!r}")
    return float(v)


def _pair(src: str, key: str, v: object) -> tuple[float, float]:
    if not isinstance(v, list) or len(v) != 2:
        raise SceneError(f"{src}: {key} must be a list of 2 numbers [x, y], got {v!r}")
    return (_number(src, key, v[0]), _number(src, key, v[1]))


def _table(src: str, key: str, v: object) -> dict:
    if not isinstance(v, dict):
        raise SceneError(f"{src}: {key} must be a table, got {v!r}")
    return v


def parse_scene(text: str, src: str = "<scene>") -> Scene:
    """Parse and check scene TOML text; `src` names the file in errors."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"{src}: not valid TOML ({exc})") from exc
    known = {"name", "bounds", "obstacles", "robots", *OPTIONAL}
    unknown = sorted(set(data) - known)
    if unknown:
        raise SceneError(f"{src}: unknown top-level key {unknown[0]!r} (expected one of {sorted(known)})")
    name = data.get("name", Path(src).stem)
    if not isinstance(name, str) or not name:
        raise SceneError(f"{src}: name must be a non-empty string, got {name!r}")
    if "bounds" not in data:
        raise SceneError(f"{src}: missing key 'bounds' (expected [xmin, xmax, ymin, ymax])")
    b = data["bounds"]
    if not isinstance(b, list) or len(b) != 4:
        raise SceneError(f"{src}: bounds must be [xmin, xmax, ymin, ymax], got {b!r}")
    bounds = tuple(_number(src, "bounds", x) for x in b)
    if not (bounds[0] < bounds[1] and bounds[2] < bounds[3]):
        raise SceneError(f"{src}: bounds must have xmin < xmax and ymin < ymax, got {b!r}")
    obstacles = []
    raw_obs = data.get("obstacles", [])
    if not isinstance(raw_obs, list):
        raise SceneError(f"{src}: obstacles must be an array of tables ([[obstacles]]), got {raw_obs!r}")
    for i, o in enumerate(raw_obs):
        key = f"obstacles[{i}]"
        o = _table(src, key, o)
        shape = o.get("shape")
        if shape not in ("rectangle", "circle"):
            raise SceneError(f"{src}: {key}.shape must be 'rectangle' or 'circle', got {shape!r}")
        if "center" not in o:
            raise SceneError(f"{src}: {key} is missing 'center' (expected [x, y])")
        center = _pair(src, f"{key}.center", o["center"])
        if shape == "rectangle":
            if "size" not in o:
                raise SceneError(f"{src}: {key} is a rectangle and needs 'size' = [width, height]")
            size = _pair(src, f"{key}.size", o["size"])
            if min(size) <= 0:
                raise SceneError(f"{src}: {key}.size must be positive, got {list(size)}")
            obstacles.append(Obstacle("rectangle", center, size=size))
        else:
            if "radius" not in o:
                raise SceneError(f"{src}: {key} is a circle and needs 'radius' = r")
            r = _number(src, f"{key}.radius", o["radius"])
            if r <= 0:
                raise SceneError(f"{src}: {key}.radius must be > 0, got {r}")
            obstacles.append(Obstacle("circle", center, radius=r))
    robots = data.get("robots")
    if not isinstance(robots, list) or not robots:
        raise SceneError(f"{src}: robots must be a non-empty array of tables ([[robots]] with start and goal)")
    starts, goals = [], []
    for i, r in enumerate(robots):
        key = f"robots[{i}]"
        r = _table(src, key, r)
        for k in ("start", "goal"):
            if k not in r:
                raise SceneError(f"{src}: {key} is missing '{k}' (expected [x, y])")
        starts.append(_pair(src, f"{key}.start", r["start"]))
        goals.append(_pair(src, f"{key}.goal", r["goal"]))
    opts = {}
    for k, default in OPTIONAL.items():
        if k in data:
            v = data[k]
            if isinstance(default, int) and not isinstance(default, bool) and not isinstance(default, float):
                if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                    raise SceneError(f"{src}: {k} must be an integer >= 1, got {v!r}")
                opts[k] = v
            else:
                x = _number(src, k, v)
                if x <= 0:
                    raise SceneError(f"{src}: {k} must be > 0, got {v!r}")
                opts[k] = x
    return Scene(name, bounds, starts, goals, obstacles, source=src, **opts)
