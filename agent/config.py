"""Agent configuration: one TOML file per robot, checked key by key with errors that name the key.

    robot_id = 1
    lcm_url = "udpm://239.255.76.67:7667?ttl=0"   # the default; "memq://..." in-process
    goal = [1.0, 0.5]                             # optional: without it the robot waits for the `goal` service
    token = "s3cret"                              # optional; or token_env = "STEINSWARM_TOKEN"
    autostart = true                              # false: wait for the `resume` service before moving

    [bridge]
    host = "0.0.0.0"
    port = 9090
    public_read = true                            # neighbours read beliefs without the token

    [[neighbours]]
    id = 2
    url = "ws://192.168.1.12:9090"

    [limits]      max_speed = 0.5                 # m/s, planner bound and tracker clamp
    [planner]     particles = 50, horizon = 10, dt = 0.25, init_iterations = 15, iterations = 3, lr = 0.05, ...
    [comm]        radius = 3.0, max_neighbours = 0, max_summary_age = 1.0, stale_policy = "absent"
    [tracker]     rate_hz = 20.0, gain = 2.0, goal_tolerance = 0.1
    [robot]       kinematics = "omni", pose_source = "slam"
    [[obstacles]] shape = "rectangle", center = [0, 0], size = [0.4, 0.4]   (or shape = "circle", radius = r)

Pure: parsing and validation only, no I/O besides reading the file.
"""

from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from agent.errors import ConfigError

DEFAULT_LCM_URL = "udpm://239.255.76.67:7667?ttl=0"
STALE_POLICIES = ("absent", "predict")


@dataclass(frozen=True)
class Neighbour:
    id: int
    url: str


@dataclass(frozen=True)
class PlannerSettings:
    particles: int = 50
    horizon: int = 10
    dt: float = 0.25
    init_iterations: int = 15
    iterations: int = 3  # SVBP iterations per control step
    lr: float = 0.05
    init_std: float = 0.3
    seed: int = 0
    collision_radius: float = 0.5  # r of the collision factor (paper: 0.5 m on the real robots)
    goal_running: float = 0.5
    goal_terminal: float = 6.0
    control: float = 0.4  # weight of ||u||^2 (velocity = control in velocity space)
    obstacle_margin: float = 0.25


@dataclass(frozen=True)
class CommSettings:
    radius: float = 3.0  # m: robots farther than this are not neighbours
    max_neighbours: int = 0  # keep at most k nearest (0: all within the radius)
    max_summary_age: float = 1.0  # s: older summaries are stale
    stale_policy: str = "absent"  # "absent" or "predict" (constant-velocity prediction of the last plan)
    clock_sync_period: float = 5.0  # s between `time` calls to each neighbour
    # Fault injection on received beliefs (loopback experiments only): extra delay (s) and drop probability.
    inject_latency: float = 0.0
    inject_drop: float = 0.0


@dataclass(frozen=True)
class TrackerSettings:
    rate_hz: float = 20.0
    gain: float = 2.0  # 1/s, position feedback
    goal_tolerance: float = 0.1  # m: within this the robot counts as arrived


@dataclass(frozen=True)
class ObstacleSpec:
    shape: str
    center: tuple[float, float]
    size: tuple[float, float] = (0.0, 0.0)
    radius: float = 0.0


@dataclass(frozen=True)
class AgentConfig:
    robot_id: int
    lcm_url: str = DEFAULT_LCM_URL
    goal: tuple[float, float] | None = None
    token: str | None = None
    autostart: bool = True
    bridge_host: str = "127.0.0.1"
    bridge_port: int = 9090
    public_read: bool = True
    neighbours: tuple[Neighbour, ...] = ()
    max_speed: float = 0.5
    kinematics: str = "omni"
    pose_source: str = "slam"
    planner: PlannerSettings = field(default_factory=PlannerSettings)
    comm: CommSettings = field(default_factory=CommSettings)
    tracker: TrackerSettings = field(default_factory=TrackerSettings)
    obstacles: tuple[ObstacleSpec, ...] = ()


# ------------------------------------------------------------------------------------------------- checking


def _kind(v: Any) -> str:
    return type(v).__name__


def _int(v: Any, key: str, lo: int | None = None, hi: int | None = None) -> int:
    if isinstance(v, bool) or not isinstance(v, int):
        raise ConfigError(f"{key} must be an integer, got {_kind(v)} {v!r}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise ConfigError(f"{key} must be {rng}, got {v}")
    return v


def _float(v: Any, key: str, positive: bool = False, nonneg: bool = False, hi: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ConfigError(f"{key} must be a finite number, got {_kind(v)} {v!r}")
    if positive and not v > 0:
        raise ConfigError(f"{key} must be > 0, got {v}")
    if nonneg and v < 0:
        raise ConfigError(f"{key} must be >= 0, got {v}")
    if hi is not None and v > hi:
        raise ConfigError(f"{key} must be <= {hi}, got {v}")
    return float(v)


def _str(v: Any, key: str, choices: tuple[str, ...] | None = None) -> str:
    if not isinstance(v, str) or not v:
        raise ConfigError(f"{key} must be a non-empty string, got {_kind(v)} {v!r}")
    if choices is not None and v not in choices:
        raise ConfigError(f"{key} must be one of {', '.join(choices)}, got {v!r}")
    return v


def _point(v: Any, key: str) -> tuple[float, float]:
    if not isinstance(v, list | tuple) or len(v) != 2:
        raise ConfigError(f"{key} must be a list of two numbers [x, y], got {v!r}")
    return (_float(v[0], f"{key}[0]"), _float(v[1], f"{key}[1]"))


def _table(d: dict[str, Any], key: str) -> dict[str, Any]:
    v = d.get(key, {})
    if not isinstance(v, dict):
        raise ConfigError(f"{key} must be a table, got {_kind(v)}")
    return v


def _section(cls: type, raw: dict[str, Any], prefix: str, checks: dict[str, Any]):
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(raw) - known)
    if unknown:
        raise ConfigError(f"unknown key {prefix}.{unknown[0]}; known keys: {', '.join(sorted(known))}")
    values = {name: checks[name](raw[name], f"{prefix}.{name}") for name in raw}
    return cls(**values)


_PLANNER_CHECKS = {
    "particles": lambda v, k: _int(v, k, 2, 10_000),
    "horizon": lambda v, k: _int(v, k, 1, 200),
    "dt": lambda v, k: _float(v, k, positive=True),
    "init_iterations": lambda v, k: _int(v, k, 0, 10_000),
    "iterations": lambda v, k: _int(v, k, 1, 1000),
    "lr": lambda v, k: _float(v, k, positive=True),
    "init_std": lambda v, k: _float(v, k, positive=True),
    "seed": lambda v, k: _int(v, k, 0),
    "collision_radius": lambda v, k: _float(v, k, positive=True),
    "goal_running": lambda v, k: _float(v, k, nonneg=True),
    "goal_terminal": lambda v, k: _float(v, k, nonneg=True),
    "control": lambda v, k: _float(v, k, nonneg=True),
    "obstacle_margin": lambda v, k: _float(v, k, nonneg=True),
}
_COMM_CHECKS = {
    "radius": lambda v, k: _float(v, k, positive=True),
    "max_neighbours": lambda v, k: _int(v, k, 0),
    "max_summary_age": lambda v, k: _float(v, k, positive=True),
    "stale_policy": lambda v, k: _str(v, k, STALE_POLICIES),
    "clock_sync_period": lambda v, k: _float(v, k, positive=True),
    "inject_latency": lambda v, k: _float(v, k, nonneg=True),
    "inject_drop": lambda v, k: _float(v, k, nonneg=True, hi=1.0),
}
_TRACKER_CHECKS = {
    "rate_hz": lambda v, k: _float(v, k, positive=True, hi=1000.0),
    "gain": lambda v, k: _float(v, k, nonneg=True),
    "goal_tolerance": lambda v, k: _float(v, k, positive=True),
}

TOP_KEYS = {
    "robot_id",
    "lcm_url",
    "goal",
    "token",
    "token_env",
    "autostart",
    "bridge",
    "neighbours",
    "limits",
    "planner",
    "comm",
    "tracker",
    "robot",
    "obstacles",
}


def config_from_dict(d: dict[str, Any], env: dict[str, str] | None = None) -> AgentConfig:
    """Build and check an `AgentConfig` from parsed TOML (a dict); `ConfigError` names the offending key."""
    if not isinstance(d, dict):
        raise ConfigError(f"config must be a table, got {_kind(d)}")
    env = os.environ if env is None else env
    unknown = sorted(set(d) - TOP_KEYS)
    if unknown:
        raise ConfigError(f"unknown key {unknown[0]}; known keys: {', '.join(sorted(TOP_KEYS))}")
    if "robot_id" not in d:
        raise ConfigError("robot_id is missing (an integer identifying this robot)")
    out: dict[str, Any] = {"robot_id": _int(d["robot_id"], "robot_id", 0)}
    if "lcm_url" in d:
        out["lcm_url"] = _str(d["lcm_url"], "lcm_url")
    if "goal" in d:
        out["goal"] = _point(d["goal"], "goal")
    if "token" in d and "token_env" in d:
        raise ConfigError("token and token_env are both set; give one")
    if "token" in d:
        out["token"] = _str(d["token"], "token")
    elif "token_env" in d:
        name = _str(d["token_env"], "token_env")
        if not env.get(name):
            raise ConfigError(f"token_env names ${name}, which is not set or empty")
        out["token"] = env[name]
    if "autostart" in d:
        if not isinstance(d["autostart"], bool):
            raise ConfigError(f"autostart must be true or false, got {d['autostart']!r}")
        out["autostart"] = d["autostart"]

    bridge = _table(d, "bridge")
    for key in sorted(set(bridge) - {"host", "port", "public_read"}):
        raise ConfigError(f"unknown key bridge.{key}; known keys: host, port, public_read")
    if "host" in bridge:
        out["bridge_host"] = _str(bridge["host"], "bridge.host")
    if "port" in bridge:
        out["bridge_port"] = _int(bridge["port"], "bridge.port", 0, 65535)
    if "public_read" in bridge:
        if not isinstance(bridge["public_read"], bool):
            raise ConfigError(f"bridge.public_read must be true or false, got {bridge['public_read']!r}")
        out["public_read"] = bridge["public_read"]

    nbs = d.get("neighbours", [])
    if not isinstance(nbs, list):
        raise ConfigError(f"neighbours must be an array of tables [[neighbours]], got {_kind(nbs)}")
    neighbours = []
    for i, nb in enumerate(nbs):
        key = f"neighbours[{i}]"
        if not isinstance(nb, dict):
            raise ConfigError(f"{key} must be a table with id and url, got {_kind(nb)}")
        for k in sorted(set(nb) - {"id", "url"}):
            raise ConfigError(f"unknown key {key}.{k}; known keys: id, url")
        for k in ("id", "url"):
            if k not in nb:
                raise ConfigError(f"{key}.{k} is missing")
        nid = _int(nb["id"], f"{key}.id", 0)
        if nid == out["robot_id"]:
            raise ConfigError(f"{key}.id is {nid}, this robot's own id")
        if any(n.id == nid for n in neighbours):
            raise ConfigError(f"{key}.id {nid} is listed twice")
        neighbours.append(Neighbour(nid, _str(nb["url"], f"{key}.url")))
    out["neighbours"] = tuple(neighbours)

    limits = _table(d, "limits")
    for key in sorted(set(limits) - {"max_speed"}):
        raise ConfigError(f"unknown key limits.{key}; known keys: max_speed")
    if "max_speed" in limits:
        out["max_speed"] = _float(limits["max_speed"], "limits.max_speed", positive=True, hi=1.5)

    robot = _table(d, "robot")
    for key in sorted(set(robot) - {"kinematics", "pose_source"}):
        raise ConfigError(f"unknown key robot.{key}; known keys: kinematics, pose_source")
    if "kinematics" in robot:
        out["kinematics"] = _str(robot["kinematics"], "robot.kinematics", ("omni", "differential"))
    if "pose_source" in robot:
        out["pose_source"] = _str(robot["pose_source"], "robot.pose_source", ("slam", "odometry"))

    out["planner"] = _section(PlannerSettings, _table(d, "planner"), "planner", _PLANNER_CHECKS)
    out["comm"] = _section(CommSettings, _table(d, "comm"), "comm", _COMM_CHECKS)
    out["tracker"] = _section(TrackerSettings, _table(d, "tracker"), "tracker", _TRACKER_CHECKS)
    out["obstacles"] = tuple(_obstacle(ob, f"obstacles[{i}]") for i, ob in enumerate(_list(d, "obstacles")))
    return AgentConfig(**out)


def _list(d: dict[str, Any], key: str) -> list[Any]:
    v = d.get(key, [])
    if not isinstance(v, list):
        raise ConfigError(f"{key} must be an array of tables, got {_kind(v)}")
    return v


def _obstacle(ob: Any, key: str) -> ObstacleSpec:
    if not isinstance(ob, dict):
        raise ConfigError(f"{key} must be a table, got {_kind(ob)}")
    shape = _str(ob.get("shape"), f"{key}.shape", ("rectangle", "circle"))
    if "center" not in ob:
        raise ConfigError(f"{key}.center is missing")
    center = _point(ob["center"], f"{key}.center")
    if shape == "rectangle":
        for k in sorted(set(ob) - {"shape", "center", "size"}):
            raise ConfigError(f"unknown key {key}.{k} for a rectangle; known keys: shape, center, size")
        if "size" not in ob:
            raise ConfigError(f"{key}.size is missing")
        size = _point(ob["size"], f"{key}.size")
        if min(size) <= 0:
            raise ConfigError(f"{key}.size must be positive, got {list(size)}")
        return ObstacleSpec("rectangle", center, size=size)
    for k in sorted(set(ob) - {"shape", "center", "radius"}):
        raise ConfigError(f"unknown key {key}.{k} for a circle; known keys: shape, center, radius")
    if "radius" not in ob:
        raise ConfigError(f"{key}.radius is missing")
    return ObstacleSpec("circle", center, radius=_float(ob["radius"], f"{key}.radius", positive=True))


def load_config(path: str | os.PathLike[str], env: dict[str, str] | None = None) -> AgentConfig:
    """Read and check a TOML agent config; errors name the file and the key."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text())
    except OSError as exc:
        raise ConfigError(f"cannot read config {p}: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from exc
    try:
        return config_from_dict(raw, env)
    except ConfigError as exc:
        raise ConfigError(f"{p}: {exc}") from exc


def config_to_toml(cfg: AgentConfig) -> str:
    """Write a config back as TOML (what the loopback launcher hands each agent process)."""

    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, tuple | list):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    lines = [f"robot_id = {cfg.robot_id}", f"lcm_url = {val(cfg.lcm_url)}", f"autostart = {val(cfg.autostart)}"]
    if cfg.goal is not None:
        lines.append(f"goal = {val(list(cfg.goal))}")
    if cfg.token is not None:
        lines.append(f"token = {val(cfg.token)}")
    lines += ["", "[bridge]", f"host = {val(cfg.bridge_host)}", f"port = {cfg.bridge_port}"]
    lines += [f"public_read = {val(cfg.public_read)}", "", "[limits]", f"max_speed = {cfg.max_speed!r}"]
    lines += ["", "[robot]", f"kinematics = {val(cfg.kinematics)}", f"pose_source = {val(cfg.pose_source)}"]
    for name, section in (("planner", cfg.planner), ("comm", cfg.comm), ("tracker", cfg.tracker)):
        lines += ["", f"[{name}]"] + [f"{f.name} = {val(getattr(section, f.name))}" for f in fields(section)]
    for nb in cfg.neighbours:
        lines += ["", "[[neighbours]]", f"id = {nb.id}", f"url = {val(nb.url)}"]
    for ob in cfg.obstacles:
        lines += ["", "[[obstacles]]", f"shape = {val(ob.shape)}", f"center = {val(list(ob.center))}"]
        lines.append(f"size = {val(list(ob.size))}" if ob.shape == "rectangle" else f"radius = {ob.radius!r}")
    return "\n".join(lines) + "\n"


__all__ = ["AgentConfig", "ConfigError", "config_from_dict", "config_to_toml", "load_config", "replace"]
