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
    [comm]        radius = 3.0, max_neighbours = 6, far_period = 1.0, plan_period = 2.0, max_summary_age = 1.0, ...
    [tracker]     rate_hz = 12.0, gain = 2.0, goal_tolerance = 0.1, max_accel = 1.0, guard_clearance = 0.25, ...
    [robot]       kinematics = "omni", pose_source = "slam", pose_extrapolation = 0.3
    [[obstacles]] shape = "rectangle", center = [0, 0], size = [0.4, 0.4]   (or shape = "circle", radius = r)

One source: each dataclass field carries its check (`field(metadata=checked(check))`), run by `__post_init__`, so a
config built in Python (the loopback launcher, tests) passes the same checks as one read from TOML; the TOML
loader and `config_to_toml` walk the same fields. Error messages name the TOML key (`planner.particles`,
`bridge.port`) and what was expected.

Pure: parsing and validation only, no I/O besides reading the file.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Callable
from dataclasses import Field, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, ClassVar

from agent.errors import ConfigError

DEFAULT_LCM_URL = "udpm://239.255.76.67:7667?ttl=0"
STALE_POLICIES = ("hold", "absent", "predict")
PLANNER_BACKENDS = ("numba", "torch")  # = runtime.mpc.BACKENDS (not imported: the config loads without numba)
PUBLISH_MODES = ("iteration", "step")
OBSTACLE_SHAPES = ("rectangle", "circle")

Check = Callable[[Any, str], Any]  # (value, key) -> the checked value, or raises ConfigError naming the key

# ------------------------------------------------------------------------------------------------- checks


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


def _bool(v: Any, key: str) -> bool:
    if not isinstance(v, bool):
        raise ConfigError(f"{key} must be true or false, got {v!r}")
    return v


def _point(v: Any, key: str) -> tuple[float, float]:
    if not isinstance(v, list | tuple) or len(v) != 2:
        raise ConfigError(f"{key} must be a list of two numbers [x, y], got {v!r}")
    return (_float(v[0], f"{key}[0]"), _float(v[1], f"{key}[1]"))


def _bounds(v: Any, key: str) -> tuple[float, float, float, float]:
    if not isinstance(v, list | tuple) or len(v) != 4:
        raise ConfigError(f"{key} must be a list of four numbers [x_min, x_max, y_min, y_max], got {v!r}")
    b = tuple(_float(x, f"{key}[{i}]") for i, x in enumerate(v))
    if not (b[0] < b[1] and b[2] < b[3]):
        raise ConfigError(f"{key} must have x_min < x_max and y_min < y_max, got {list(b)}")
    return b  # type: ignore[return-value]


def _optional(check: Check) -> Check:
    return lambda v, k: None if v is None else check(v, k)


def _items(cls: type) -> Check:
    def check(v: Any, key: str) -> tuple:
        if not isinstance(v, list | tuple) or not all(isinstance(x, cls) for x in v):
            raise ConfigError(f"{key} must be a sequence of {cls.__name__}, got {v!r}")
        return tuple(v)

    return check


def _instance(cls: type) -> Check:
    def check(v: Any, key: str) -> Any:
        if not isinstance(v, cls):
            raise ConfigError(f"{key} must be a {cls.__name__}, got {_kind(v)}")
        return v

    return check


def _int_in(lo: int | None = None, hi: int | None = None) -> Check:
    return lambda v, k: _int(v, k, lo, hi)


def _positive(hi: float | None = None) -> Check:
    return lambda v, k: _float(v, k, positive=True, hi=hi)


def _float_in(lo: float, hi: float) -> Check:
    def check(v: Any, key: str) -> float:
        if not lo <= _float(v, key) <= hi:
            raise ConfigError(f"{key} must be in [{lo:g}, {hi:g}], got {v}")
        return float(v)

    return check


def _nonneg(hi: float | None = None) -> Check:
    return lambda v, k: _float(v, k, nonneg=True, hi=hi)


def _finite(hi: float | None = None) -> Check:
    return lambda v, k: _float(v, k, hi=hi)


def _one_of(choices: tuple[str, ...]) -> Check:
    return lambda v, k: _str(v, k, choices)


def checked(check: Check, key: str | None = None) -> dict[str, Any]:
    """Field metadata: the check of a config field, and its TOML key when that is not the field name
    (`"bridge.port"`)."""
    return {"check": check, "key": key}


def _key(f: Field) -> str:
    return f.metadata.get("key") or f.name


def _check_fields(obj: Any) -> None:
    """Run every field's check (in field order) and store the checked value (e.g. an int as a float)."""
    for f in fields(obj):
        check = f.metadata.get("check")
        if check is not None:
            object.__setattr__(obj, f.name, check(getattr(obj, f.name), _key(f)))


# ------------------------------------------------------------------------------------------------- the config


@dataclass(frozen=True)
class Neighbour:
    id: int = field(metadata=checked(_int_in(0)))
    url: str = field(metadata=checked(_str))

    def __post_init__(self) -> None:
        _check_fields(self)


@dataclass(frozen=True)
class PlannerSettings:
    TABLE: ClassVar[str] = "planner"
    particles: int = field(default=50, metadata=checked(_int_in(2, 10_000)))
    horizon: int = field(default=10, metadata=checked(_int_in(1, 200)))
    dt: float = field(default=0.25, metadata=checked(_positive()))
    init_iterations: int = field(default=15, metadata=checked(_int_in(0, 10_000)))
    iterations: int = field(default=3, metadata=checked(_int_in(1, 1000)))  # SVBP iterations per control step
    # a control step that took longer than this share of dt on the wall clock (its process waited for the CPU)
    # makes the next one run a single SVBP iteration, until a step is quick again: on an overloaded machine every
    # robot keeps sending fresh summaries instead of late ones (`AgentCore.step_iterations`); 0: never
    shed_after: float = field(default=0.5, metadata=checked(_nonneg(hi=1.0)))
    lr: float = field(default=0.05, metadata=checked(_positive()))
    init_std: float = field(default=0.3, metadata=checked(_positive()))
    seed: int = field(default=0, metadata=checked(_int_in(0)))
    backend: str = field(default="numba", metadata=checked(_one_of(PLANNER_BACKENDS)))  # or "torch" (readable)
    # the tracked plan: "mode_mean" (weighted mean of the particles near the best one: smooth, straight paths) or
    # "best" (the highest-weight particle, as in the paper); estimate_bandwidth scales the median distance
    estimate: str = field(default="mode_mean", metadata=checked(_one_of(("mode_mean", "best"))))
    estimate_bandwidth: float = field(default=0.5, metadata=checked(_positive()))
    collision_radius: float = field(
        default=0.5, metadata=checked(_positive())
    )  # r of the collision factor (paper: 0.5 m)
    goal_running: float = field(default=1.5, metadata=checked(_nonneg()))
    goal_terminal: float = field(default=6.0, metadata=checked(_nonneg()))
    control: float = field(default=0.4, metadata=checked(_nonneg()))  # weight of ||u||^2 (u = velocity here)
    # weight of ||u_k - u_{k-1}||^2 (the change of velocity between plan steps): smooth commands on a real robot
    control_rate: float = field(default=0.0, metadata=checked(_nonneg()))
    obstacle_margin: float = field(default=0.25, metadata=checked(_nonneg()))
    # w_k of the obstacle cost w_k max(0, margin - sd)^p at the first plan step, falling linearly to 5/6 of it at
    # the last (the paper's planning scenes: 15000 -> 12500 with p = 1.3)
    obstacle_weight: float = field(default=100000.0, metadata=checked(_positive()))
    # p: 4 is gentle where the cost begins and steep near contact, so a goal just outside the cost stays
    # reachable (the paper's 1.3 pushes the whole particle cloud off it; docs/architecture.md, "Standing robots")
    obstacle_power: float = field(default=4.0, metadata=checked(_float_in(1.0, 6.0)))
    # rad: the robot-robot repulsion turned counter-clockwise, so that robots meeting head-on both veer to their
    # right instead of dodging the same way on each other's step-old plans (`CostWeights.collision_swirl`)
    swirl: float = field(default=0.5, metadata=checked(_nonneg(hi=1.5)))
    # rad: the obstacle cost's push turned the same way, so a robot whose goal lies behind a standing robot (or an
    # obstacle) goes round it on its right instead of stopping in front of it (`CostWeights.obstacle_swirl`)
    obstacle_swirl: float = field(default=0.0, metadata=checked(_nonneg(hi=1.5)))
    # particles of a stalled robot (`runtime.mpc.StallWatch`: far from its goal, standing for a second) replaced
    # each control step by fresh ones driving at a random heading and speed (the lowest-weight ones;
    # `runtime.mpc.Planner.seed_controls`): ways out of a local minimum, e.g. behind a stopped robot, once a robot
    # beside it has made way (`make_way`); 0: never (the paper's planner)
    reseed: int = field(default=3, metadata=checked(_int_in(0, 10_000)))
    # the Stein kernel's width: the median heuristic's bandwidth times bandwidth_scale, times
    # stall_bandwidth_scale while the robot is stalled (`runtime.mpc.MPCConfig`; the planning scenes' defaults
    # are 0.7 and 2.5, docs/planning.md; the swarm's 1 and 1 are what its measurements ran with)
    bandwidth_scale: float = field(default=1.0, metadata=checked(_positive()))
    stall_bandwidth_scale: float = field(default=1.0, metadata=checked(_positive()))
    # a cap on the norm of each particle's unary score while the robot has not stalled for score_clip_hold s
    # (`runtime.mpc.MPCConfig`; the planning scenes' default is 200, docs/planning.md; 0: none, what the swarm's
    # measurements ran with)
    score_clip: float = field(default=0.0, metadata=checked(_nonneg()))
    score_clip_hold: float = field(default=3.0, metadata=checked(_nonneg()))
    # plan towards a waypoint on a grid route round the obstacles (the config's and standing robots) while the
    # goal lies behind one, instead of straight at the goal (`agent.route`; not in the paper). Off by default: in
    # the measured scenes it helped nowhere and slowed the crossing round the box (docs/architecture.md)
    route: bool = field(default=False, metadata=checked(_bool))
    # a robot at its goal steps `MAKE_WAY_STEP` aside, away from a neighbour that says it is stalled near it, and
    # returns when that one has not been stalled for a while (`AgentCore.update_make_way`; not in the paper): a
    # robot parked beside a gap no longer closes it to one that must pass
    make_way: bool = field(default=True, metadata=checked(_bool))

    def __post_init__(self) -> None:
        _check_fields(self)
        if self.reseed >= self.particles:
            raise ConfigError(f"reseed must be below particles ({self.particles}), got {self.reseed}")


@dataclass(frozen=True)
class CommSettings:
    TABLE: ClassVar[str] = "comm"
    radius: float = field(default=3.0, metadata=checked(_positive()))  # m: farther robots are not neighbours
    hysteresis: float = field(default=0.5, metadata=checked(_nonneg()))  # m: a neighbour leaves beyond radius + this
    max_neighbours: int = field(
        default=6, metadata=checked(_int_in(0))
    )  # keep the k nearest (0: all within the radius); bounds the work per robot whatever the swarm's size
    rank_margin: float = field(default=0.1, metadata=checked(_nonneg()))  # m: a member ranks this much nearer
    # a robot that chose this one as its neighbour is taken in too, outside the k (by the radius alone): no robot
    # plans with a neighbour that hears from it only once per far_period; false: the k nearest alone
    mutual: bool = field(default=True, metadata=checked(_bool))
    # s between two belief summaries from a robot outside the neighbourhood (its bridge throttles them; enough
    # to see it come near: with 2 s, 32 robots crossing collided in 4 of 12 runs of the ideal swarm, with 1 s in
    # none, `agent.ideal`); 0: every robot's summaries at full rate
    far_period: float = field(default=1.0, metadata=checked(_nonneg(hi=60.0)))
    # s between two tracked plans (`plan` topic) from every robot: where a far one is when it dies (a
    # neighbourhood robot's summaries say that every control step, a far one's every far_period, so the plans
    # come less often: each message costs its two robots a wake-up); 0: every control step from all
    plan_period: float = field(default=2.0, metadata=checked(_nonneg(hi=60.0)))
    # publish the belief summary once per control step (after its last iteration), or after every SVBP iteration
    # (3x the messages; the neighbours plan on their own clocks, so most intermediate summaries were never used)
    publish: str = field(default="step", metadata=checked(_one_of(PUBLISH_MODES)))
    max_summary_age: float = field(default=1.0, metadata=checked(_positive()))  # s: older summaries are stale
    # a neighbourhood robot gone silent (summary stale, or its connection closed): "hold" (avoided as a robot
    # standing where its last summary began: a dead agent's robot is stopped by its watchdog), "absent" (no
    # longer planned with) or "predict" (its last plan extrapolated for a while)
    stale_policy: str = field(default="hold", metadata=checked(_one_of(STALE_POLICIES)))
    # a robot stands still until it has heard once from every neighbour its config or fleet file lists (a
    # discovered robot is not expected); one lost later follows stale_policy
    require_neighbours: bool = field(default=True, metadata=checked(_bool))
    clock_sync_period: float = field(default=5.0, metadata=checked(_positive()))  # s between `time` calls
    # the process wakes for its timers only (tracker, control step, simulator) and reads every socket and LCM
    # message that arrived then, a tick later at most (`agent.eventloop`): a wake-up costs more CPU than most
    # messages do; false: woken by every arrival (asyncio's own loop)
    batch_reads: bool = field(default=True, metadata=checked(_bool))
    # with batch_reads: the process wakes only on the tracker's ticks, and every other timer (the simulated MBot,
    # the deadman, the heartbeat, the control step) runs at the first tick at or after its time, up to a tracker
    # period late (`agent.eventloop`, the grid); false: at its own time
    coalesce_timers: bool = field(default=True, metadata=checked(_bool))
    # announce this robot over mDNS (_steinswarm._tcp) and take every robot found so as a neighbour
    discover: bool = field(default=False, metadata=checked(_bool))
    # Fault injection on received beliefs (loopback experiments only): extra delay (s) and drop probability.
    inject_latency: float = field(default=0.0, metadata=checked(_nonneg()))
    inject_drop: float = field(default=0.0, metadata=checked(_nonneg(hi=1.0)))
    # s added to this agent's clock (the summaries' stamps, the `time` service): a robot whose clock is off
    inject_clock_offset: float = field(default=0.0, metadata=checked(_finite()))
    # accept the commanding `fault` service (partition this robot for a while): loopback fault campaigns only
    allow_faults: bool = field(default=False, metadata=checked(_bool))

    def __post_init__(self) -> None:
        _check_fields(self)


@dataclass(frozen=True)
class TrackerSettings:
    TABLE: ClassVar[str] = "tracker"
    # Hz: the tracker's commands, and with comm.coalesce_timers the grid every timer of the process runs on (a
    # rate that puts a whole number of ticks in planner.dt keeps the control steps evenly spaced: 3 in 0.25 s)
    rate_hz: float = field(default=12.0, metadata=checked(_positive(hi=1000.0)))
    gain: float = field(default=2.0, metadata=checked(_nonneg()))  # 1/s, position feedback
    goal_tolerance: float = field(default=0.1, metadata=checked(_positive()))  # m: arrived within this
    # m/s^2: the command changes at most this fast (a stop and the guard's braking are not limited); 0: off
    max_accel: float = field(default=1.0, metadata=checked(_nonneg()))
    # the guard below the planner (`agent.controller.guard`): never close on another robot faster than
    # (d - guard_clearance) / guard_tau; guard_clearance 0 turns it off
    guard_clearance: float = field(default=0.25, metadata=checked(_nonneg()))  # m, centre distance
    guard_tau: float = field(default=0.5, metadata=checked(_positive()))  # s

    def __post_init__(self) -> None:
        _check_fields(self)


@dataclass(frozen=True)
class ObstacleSpec:
    """A rectangle (center, size = (width, height)) or a circle (center, radius); `runtime.costs.Obstacles.
    from_specs` turns a list of them into the planner's obstacles."""

    shape: str = field(metadata=checked(_one_of(OBSTACLE_SHAPES)))
    center: tuple[float, float] = field(metadata=checked(_point))
    size: tuple[float, float] = field(default=(0.0, 0.0), metadata=checked(_point))
    radius: float = field(default=0.0, metadata=checked(_nonneg()))

    def __post_init__(self) -> None:
        _check_fields(self)
        if self.shape == "rectangle" and min(self.size) <= 0:
            raise ConfigError(f"size must be positive, got {list(self.size)}")
        if self.shape == "circle" and not self.radius > 0:
            raise ConfigError(f"radius must be > 0, got {self.radius}")

    @staticmethod
    def keys_of(shape: str) -> tuple[str, ...]:
        """The TOML keys of a shape."""
        return ("shape", "center", "size") if shape == "rectangle" else ("shape", "center", "radius")


@dataclass(frozen=True)
class AgentConfig:
    robot_id: int = field(metadata=checked(_int_in(0)))
    lcm_url: str = field(default=DEFAULT_LCM_URL, metadata=checked(_str))
    goal: tuple[float, float] | None = field(default=None, metadata=checked(_optional(_point)))
    # the room the robot may drive in, [x_min, x_max, y_min, y_max] (m): goals outside it are refused; None: no check
    arena: tuple[float, float, float, float] | None = field(default=None, metadata=checked(_optional(_bounds)))
    token: str | None = field(default=None, metadata=checked(_optional(_str)))
    autostart: bool = field(default=True, metadata=checked(_bool))
    bridge_host: str = field(default="127.0.0.1", metadata=checked(_str, key="bridge.host"))
    bridge_port: int = field(default=9090, metadata=checked(_int_in(0, 65535), key="bridge.port"))
    public_read: bool = field(default=True, metadata=checked(_bool, key="bridge.public_read"))
    neighbours: tuple[Neighbour, ...] = field(default=(), metadata=checked(_items(Neighbour)))
    max_speed: float = field(default=0.5, metadata=checked(_positive(hi=1.5), key="limits.max_speed"))
    kinematics: str = field(default="omni", metadata=checked(_one_of(("omni", "differential")), key="robot.kinematics"))
    pose_source: str = field(default="slam", metadata=checked(_one_of(("slam", "odometry")), key="robot.pose_source"))
    # s: the pose is carried forward by the measured velocity over the time since it arrived, at most this long
    # (`hw.robot.MBotInterface.pose_now`); 0: the pose as it came
    pose_extrapolation: float = field(default=0.3, metadata=checked(_nonneg(hi=1.0), key="robot.pose_extrapolation"))
    planner: PlannerSettings = field(default_factory=PlannerSettings, metadata=checked(_instance(PlannerSettings)))
    comm: CommSettings = field(default_factory=CommSettings, metadata=checked(_instance(CommSettings)))
    tracker: TrackerSettings = field(default_factory=TrackerSettings, metadata=checked(_instance(TrackerSettings)))
    obstacles: tuple[ObstacleSpec, ...] = field(default=(), metadata=checked(_items(ObstacleSpec)))

    def __post_init__(self) -> None:
        _check_fields(self)
        if self.comm.discover and (self.bridge_host in ("localhost", "::1") or self.bridge_host.startswith("127.")):
            raise ConfigError(
                f"comm.discover announces this robot, but bridge.host is {self.bridge_host!r} (loopback): other "
                'robots could not reach it; set bridge.host to "0.0.0.0" or this robot\'s address'
            )
        seen: set[int] = set()
        for i, nb in enumerate(self.neighbours):
            if nb.id == self.robot_id:
                raise ConfigError(f"neighbours[{i}].id is {nb.id}, this robot's own id")
            if nb.id in seen:
                raise ConfigError(f"neighbours[{i}].id {nb.id} is listed twice")
            seen.add(nb.id)


SECTIONS = ("planner", "comm", "tracker")  # fields that are whole TOML tables of their own settings class
ARRAYS = {"neighbours": Neighbour, "obstacles": ObstacleSpec}  # fields that are arrays of tables


def _layout() -> dict[str, list[tuple[str, Field]]]:
    """AgentConfig's plain fields grouped by TOML table ("" = top level): table -> [(key in table, field)]."""
    out: dict[str, list[tuple[str, Field]]] = {"": []}
    for f in fields(AgentConfig):
        if f.name in SECTIONS or f.name in ARRAYS:
            continue
        table, _, name = _key(f).rpartition(".")
        out.setdefault(table, []).append((name, f))
    return out


TOP_KEYS = sorted({*(t for t in _layout() if t), *(k for k, _ in _layout()[""]), *SECTIONS, *ARRAYS, "token_env"})

# ------------------------------------------------------------------------------------------------- TOML


def _table(v: Any, key: str) -> dict[str, Any]:
    if not isinstance(v, dict):
        raise ConfigError(f"{key} must be a table, got {_kind(v)}")
    return v


def _no_unknown(raw: dict[str, Any], known: list[str] | tuple[str, ...], prefix: str, what: str = "") -> None:
    unknown = sorted(set(raw) - set(known))
    if unknown:
        raise ConfigError(f"unknown key {prefix}{unknown[0]}{what}; known keys: {', '.join(sorted(known))}")


def _build(cls: type, raw: dict[str, Any], prefix: str) -> Any:
    """`cls(**raw)` with the field checks' errors prefixed by the TOML path of the table (`planner.`)."""
    try:
        return cls(**raw)
    except ConfigError as exc:
        raise ConfigError(f"{prefix}{exc}") from exc


def _array_item(cls: type, raw: Any, key: str) -> Any:
    """One [[neighbours]] or [[obstacles]] table: every key of its kind must be there, and no other."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{key} must be a table, got {_kind(raw)}")
    what = ""
    names: tuple[str, ...] = tuple(f.name for f in fields(cls))
    if cls is ObstacleSpec:
        if "shape" not in raw:
            raise ConfigError(f"{key}.shape is missing")
        shape = _str(raw["shape"], f"{key}.shape", OBSTACLE_SHAPES)
        names, what = ObstacleSpec.keys_of(shape), f" for a {shape}"
    _no_unknown(raw, names, f"{key}.", what)
    for name in names:
        if name not in raw:
            raise ConfigError(f"{key}.{name} is missing")
    return _build(cls, raw, f"{key}.")


def config_from_dict(d: dict[str, Any], env: dict[str, str] | None = None) -> AgentConfig:
    """Build and check an `AgentConfig` from parsed TOML (a dict); `ConfigError` names the offending key."""
    if not isinstance(d, dict):
        raise ConfigError(f"config must be a table, got {_kind(d)}")
    env = os.environ if env is None else env
    _no_unknown(d, TOP_KEYS, "")
    if "robot_id" not in d:
        raise ConfigError("robot_id is missing (an integer identifying this robot)")
    if "token" in d and "token_env" in d:
        raise ConfigError("token and token_env are both set; give one")
    out: dict[str, Any] = {}
    for table, entries in _layout().items():
        raw = d if not table else _table(d.get(table, {}), table)
        if table:
            _no_unknown(raw, [k for k, _ in entries], f"{table}.")
        for key, f in entries:
            if key in raw:
                out[f.name] = raw[key]
    if "token_env" in d:
        name = _str(d["token_env"], "token_env")
        if not env.get(name):
            raise ConfigError(f"token_env names ${name}, which is not set or empty")
        out["token"] = env[name]
    for name in SECTIONS:
        cls = next(f for f in fields(AgentConfig) if f.name == name).default_factory
        raw = _table(d.get(name, {}), name)
        _no_unknown(raw, [f.name for f in fields(cls)], f"{name}.")
        out[name] = _build(cls, raw, f"{name}.")
    for name, cls in ARRAYS.items():
        items = d.get(name, [])
        if not isinstance(items, list):
            raise ConfigError(f"{name} must be an array of tables [[{name}]], got {_kind(items)}")
        out[name] = tuple(_array_item(cls, item, f"{name}[{i}]") for i, item in enumerate(items))
    return AgentConfig(**out)


def read_toml(path: str | os.PathLike[str], error: type[Exception], what: str, parse: Callable[[dict], Any]) -> Any:
    """`parse` of a TOML file's table; an unreadable file, bad TOML or `parse`'s own `error` become `error`
    naming the file (`what`: "config", "fleet file")."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text())
    except OSError as exc:
        raise error(f"cannot read {what} {p}: {exc.strerror or exc}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{p}: not valid TOML: {exc}") from exc
    try:
        return parse(raw)
    except error as exc:
        raise error(f"{p}: {exc}") from exc


def load_config(path: str | os.PathLike[str], env: dict[str, str] | None = None) -> AgentConfig:
    """Read and check a TOML agent config; errors name the file and the key."""
    return read_toml(path, ConfigError, "config", lambda raw: config_from_dict(raw, env))


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, tuple | list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def config_to_toml(cfg: AgentConfig) -> str:
    """Write a config back as TOML (what the loopback launcher hands each agent process); `load_config` reads it
    back to an equal config. Walks the same fields as the loader; None values are left out."""
    lines: list[str] = []
    for table, entries in _layout().items():
        if table:
            lines += ["", f"[{table}]"]
        for key, f in entries:
            v = getattr(cfg, f.name)
            if v is not None:
                lines.append(f"{key} = {_toml_value(v)}")
    for name in SECTIONS:
        section = getattr(cfg, name)
        lines += ["", f"[{name}]"] + [f"{f.name} = {_toml_value(getattr(section, f.name))}" for f in fields(section)]
    for name in ARRAYS:
        for item in getattr(cfg, name):
            keys = (
                ObstacleSpec.keys_of(item.shape) if isinstance(item, ObstacleSpec) else [f.name for f in fields(item)]
            )
            lines += ["", f"[[{name}]]"] + [f"{k} = {_toml_value(getattr(item, k))}" for k in keys]
    return "\n".join(lines).lstrip("\n") + "\n"


__all__ = [
    "AgentConfig",
    "CommSettings",
    "ConfigError",
    "Neighbour",
    "ObstacleSpec",
    "PlannerSettings",
    "TrackerSettings",
    "config_from_dict",
    "config_to_toml",
    "load_config",
    "replace",
]
