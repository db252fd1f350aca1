"""The fleet file: one TOML shared by every robot of a lab, listing each robot's id and bridge URL.

    [arena]                            # optional: the room, [x_min, x_max, y_min, y_max] in m
    bounds = [-1.5, 1.5, -1.5, 1.5]

    [[robot]]
    id = 1
    url = "ws://192.168.1.11:9090"
    start = [0.0, -1.1, 1.5708]        # optional: start pose [x, y] or [x, y, theta]

    [[robot]]
    id = 2
    url = "ws://192.168.1.12:9090"

`steinswarm agent --config robot.toml --fleet fleet.toml` takes every other robot of the fleet as a neighbour
(`apply_fleet`; the config's own `[[neighbours]]` override the fleet's entry of the same id). `load_fleet(path)`
is the reader for any tool (the swarm launcher, a dashboard): it returns the entries, and `read_fleet` the arena
too. Errors (`FleetError`) name the file and the entry: a duplicate id or URL, an unknown key, a bad URL.
Pure apart from reading the file.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, replace
from typing import Any
from urllib.parse import urlsplit

from agent.config import AgentConfig, ConfigError, Neighbour, read_toml

ROBOT_KEYS = ("id", "url", "start")
TOP_KEYS = ("robot", "arena")
ARENA_KEYS = ("bounds",)


class FleetError(ConfigError):
    """A fleet file that cannot be used; the message names the file and the entry."""


@dataclass(frozen=True)
class FleetEntry:
    id: int
    url: str  # ws://HOST:PORT of the robot's bridge
    start: tuple[float, float, float] | None = None  # x, y (m), theta (rad); None: not given


@dataclass(frozen=True)
class Fleet:
    robots: tuple[FleetEntry, ...]
    arena: tuple[float, float, float, float] | None = None  # x_min, x_max, y_min, y_max (m)

    def by_id(self) -> dict[int, FleetEntry]:
        return {r.id: r for r in self.robots}


def check_url(url: Any, where: str) -> str:
    """A robot's bridge URL: ws:// or wss://, a host, an optional port in 1..65535, no path, query or fragment."""
    if not isinstance(url, str) or not url:
        raise FleetError(f"{where}: url must be a string like ws://HOST:PORT, got {url!r}")
    try:
        parts = urlsplit(url)
        port = parts.port
    except ValueError as exc:
        raise FleetError(f"{where}: url {url!r} is not a valid URL ({exc})") from None
    if parts.scheme not in ("ws", "wss"):
        raise FleetError(f"{where}: url {url!r} must start with ws:// or wss://")
    if not parts.hostname:
        raise FleetError(f"{where}: url {url!r} names no host")
    if port == 0 or parts.path not in ("", "/") or parts.query or parts.fragment:
        raise FleetError(f"{where}: url {url!r} must be ws://HOST[:PORT] with a port in 1..65535 and nothing after it")
    return url


def _number(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise FleetError(f"{where} must be a finite number, got {v!r}")
    return float(v)


def _unknown(raw: dict[str, Any], known: tuple[str, ...], where: str) -> None:
    unknown = sorted(set(raw) - set(known))
    if unknown:
        raise FleetError(f"{where}: unknown key {unknown[0]!r}; known keys: {', '.join(known)}")


def _entry(raw: Any, where: str) -> FleetEntry:
    if not isinstance(raw, dict):
        raise FleetError(f"{where} must be a table [[robot]], got {type(raw).__name__}")
    rid = raw.get("id")
    if isinstance(rid, int) and not isinstance(rid, bool):
        where = f"{where} (id {rid})"
    _unknown(raw, ROBOT_KEYS, where)
    for key in ("id", "url"):
        if key not in raw:
            raise FleetError(f"{where}: {key} is missing")
    if isinstance(rid, bool) or not isinstance(rid, int) or rid < 0:
        raise FleetError(f"{where}: id must be a non-negative integer, got {rid!r}")
    start = raw.get("start")
    if start is not None:
        if not isinstance(start, list) or len(start) not in (2, 3):
            raise FleetError(f"{where}: start must be [x, y] or [x, y, theta], got {start!r}")
        xs = [_number(v, f"{where}: start[{i}]") for i, v in enumerate(start)]
        start = (xs[0], xs[1], xs[2] if len(xs) == 3 else 0.0)
    return FleetEntry(rid, check_url(raw["url"], where), start)


def fleet_from_dict(d: Any) -> Fleet:
    """Check parsed TOML and build the fleet; `FleetError` names the entry."""
    if not isinstance(d, dict):
        raise FleetError(f"a fleet must be a table, got {type(d).__name__}")
    _unknown(d, TOP_KEYS, "fleet")
    items = d.get("robot")
    if not isinstance(items, list) or not items:
        raise FleetError("fleet: no [[robot]] entries (each needs id and url)")
    robots: list[FleetEntry] = []
    ids: dict[int, int] = {}
    urls: dict[str, int] = {}
    for i, raw in enumerate(items):
        e = _entry(raw, f"robot[{i}]")
        if e.id in ids:
            raise FleetError(f"robot[{i}] (id {e.id}): id {e.id} is already robot[{ids[e.id]}]'s")
        key = e.url.rstrip("/").lower()
        if key in urls:
            raise FleetError(f"robot[{i}] (id {e.id}): url {e.url} is already robot[{urls[key]}]'s")
        ids[e.id], urls[key] = i, i
        robots.append(e)
    arena = None
    if "arena" in d:
        raw = d["arena"]
        if not isinstance(raw, dict):
            raise FleetError(f"arena must be a table [arena], got {type(raw).__name__}")
        _unknown(raw, ARENA_KEYS, "arena")
        b = raw.get("bounds")
        if not isinstance(b, list) or len(b) != 4:
            raise FleetError(f"arena: bounds must be [x_min, x_max, y_min, y_max], got {b!r}")
        xs = tuple(_number(v, f"arena: bounds[{i}]") for i, v in enumerate(b))
        if not (xs[0] < xs[1] and xs[2] < xs[3]):
            raise FleetError(f"arena: bounds must have x_min < x_max and y_min < y_max, got {list(xs)}")
        arena = xs
    return Fleet(tuple(robots), arena)  # type: ignore[arg-type]


def read_fleet(path: str | os.PathLike[str]) -> Fleet:
    """Read and check a fleet file (robots and arena); errors name the file and the entry."""
    return read_toml(path, FleetError, "fleet file", fleet_from_dict)


def load_fleet(path: str | os.PathLike[str]) -> list[FleetEntry]:
    """The robots of a fleet file, in file order: [FleetEntry(id, url, start)]."""
    return list(read_fleet(path).robots)


def fleet_to_toml(fleet: Fleet) -> str:
    """A fleet as TOML that `read_fleet` reads back to an equal fleet."""
    lines: list[str] = []
    if fleet.arena is not None:
        lines += ["[arena]", f"bounds = [{', '.join(repr(float(v)) for v in fleet.arena)}]", ""]
    for r in fleet.robots:
        lines += ["[[robot]]", f"id = {r.id}", f'url = "{r.url}"']
        if r.start is not None:
            lines.append(f"start = [{', '.join(repr(float(v)) for v in r.start)}]")
        lines.append("")
    return "\n".join(lines)


def apply_fleet(config: AgentConfig, fleet: Fleet) -> AgentConfig:
    """The config with every other robot of the fleet as a neighbour and the fleet's arena; the config's own
    `[[neighbours]]` override the fleet's entry of the same id (and add robots the fleet lacks), its own `arena`
    the fleet's."""
    own = {nb.id: nb for nb in config.neighbours}
    nbs = [own.pop(r.id, None) or Neighbour(r.id, r.url) for r in fleet.robots if r.id != config.robot_id]
    arena = config.arena if config.arena is not None else fleet.arena  # the config's own arena overrides
    return replace(config, neighbours=(*nbs, *own.values()), arena=arena)


__all__ = [
    "Fleet",
    "FleetEntry",
    "FleetError",
    "apply_fleet",
    "check_url",
    "fleet_from_dict",
    "fleet_to_toml",
    "load_fleet",
    "read_fleet",
]
