"""Faults for the loopback swarm: `steinswarm swarm --kill/--partition/--clock-skew/--slow-client`.

The plan (`Faults`, pure: parsed from the options and checked against the swarm's size):

- `--kill ID@T[+R]`: SIGKILL robot ID's agent T s after the start; with +R start it again R s later, from where its
  robot stood (the simulated MBot lives in its agent's process, so the robot stops where it was, as a real robot's
  watchdog stops it within 0.5 s of the last heartbeat), and resume it once it is initialized;
- `--partition ID@T+D`: from T s on, for D s, robot ID neither receives nor publishes belief summaries (the agent's
  `fault` service, enabled by `comm.allow_faults`); clock sync and commands still pass;
- `--clock-skew ID=S`: robot ID's agent runs its clock S s off (`comm.inject_clock_offset`);
- `--slow-client`: a subscriber that never reads (belief, pose and plan) is attached to every robot.

`FaultRunner` carries a plan out during a run (the launcher calls `tick` on every monitor tick) and records what
happened, with the time each killed or partitioned robot took to rejoin: until every other robot had a summary of
it made after its restart (or after the partition ended).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import signal
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

from agent.errors import AgentError


class FaultError(AgentError):
    """A fault option that cannot be carried out; the message names the option and what was expected."""


@dataclass(frozen=True)
class Kill:
    robot: int
    at: float  # s after the start
    restart_after: float | None = None  # s after the kill; None: it stays dead


@dataclass(frozen=True)
class Partition:
    robot: int
    at: float
    duration: float


@dataclass(frozen=True)
class Faults:
    kills: tuple[Kill, ...] = ()
    partitions: tuple[Partition, ...] = ()
    clock_skews: tuple[tuple[int, float], ...] = ()  # (robot, s)
    slow_client: bool = False

    def __bool__(self) -> bool:
        return bool(self.kills or self.partitions or self.clock_skews or self.slow_client)

    def check(self, n_robots: int) -> None:
        """Every robot id exists, no robot is killed twice or skewed twice."""
        for opt, ids in (
            ("--kill", [k.robot for k in self.kills]),
            ("--partition", [p.robot for p in self.partitions]),
            ("--clock-skew", [r for r, _ in self.clock_skews]),
        ):
            for r in ids:
                if not 0 <= r < n_robots:
                    raise FaultError(f"{opt}: no robot {r} in a swarm of {n_robots} (ids 0 to {n_robots - 1})")
            if opt != "--partition" and len(set(ids)) != len(ids):
                raise FaultError(f"{opt}: robot {sorted(r for r in ids if ids.count(r) > 1)[0]} given twice")

    @property
    def dead_for_good(self) -> set[int]:
        """Robots killed and not restarted: they are not expected to reach their goals."""
        return {k.robot for k in self.kills if k.restart_after is None}

    def skew(self, robot: int) -> float:
        return dict(self.clock_skews).get(robot, 0.0)

    def to_json(self) -> dict[str, Any]:
        return json.loads(json.dumps(asdict(self)))


def _number(text: str, what: str, opt: str, example: str, nonneg: bool = True) -> float:
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not math.isfinite(v) or (nonneg and v < 0):
        raise FaultError(
            f"{opt}: {what} must be a {'non-negative ' if nonneg else ''}number of seconds, got {text!r} "
            f"(expected e.g. {example})"
        )
    return v


def _robot(text: str, opt: str, example: str) -> int:
    if not text.strip().isdigit():
        raise FaultError(f"{opt}: the robot id must be a non-negative integer, got {text!r} (expected e.g. {example})")
    return int(text)


def parse_kill(text: str) -> Kill:
    """'ID@T' or 'ID@T+R'."""
    ex = "'1@3' or '1@3+2'"
    rid, at, rest = *text.partition("@")[::2], None
    if "+" in at:
        at, rest = at.split("+", 1)
    if not text.count("@") == 1:
        raise FaultError(f"--kill: expected ID@T[+R], got {text!r} (e.g. {ex})")
    restart = None if rest is None else _number(rest, "R (restart after)", "--kill", ex)
    return Kill(_robot(rid, "--kill", ex), _number(at, "T", "--kill", ex), restart)


def parse_partition(text: str) -> Partition:
    """'ID@T+D'."""
    ex = "'2@3+2'"
    rid, _, when = text.partition("@")
    at, plus, dur = when.partition("+")
    if text.count("@") != 1 or not plus:
        raise FaultError(f"--partition: expected ID@T+D, got {text!r} (e.g. {ex})")
    d = _number(dur, "D (duration)", "--partition", ex)
    if d <= 0:
        raise FaultError(f"--partition: D (duration) must be > 0, got {dur!r}")
    return Partition(_robot(rid, "--partition", ex), _number(at, "T", "--partition", ex), d)


def parse_clock_skew(text: str) -> tuple[int, float]:
    """'ID=S' (S may be negative)."""
    ex = "'1=0.5'"
    rid, eq, s = text.partition("=")
    if not eq:
        raise FaultError(f"--clock-skew: expected ID=S, got {text!r} (e.g. {ex})")
    return _robot(rid, "--clock-skew", ex), _number(s, "S", "--clock-skew", ex, nonneg=False)


def parse_faults(
    kills: list[str] | None = None,
    partitions: list[str] | None = None,
    skews: list[str] | None = None,
    slow_client: bool = False,
) -> Faults:
    return Faults(
        tuple(parse_kill(k) for k in kills or ()),
        tuple(parse_partition(p) for p in partitions or ()),
        tuple(parse_clock_skew(s) for s in skews or ()),
        slow_client,
    )


# ---------------------------------------------------------------------------------------------- carrying it out


@dataclass
class _Event:
    fault: str
    robot: int
    t: float  # s after the start
    end: float | None = None  # restart (kill) or end of the partition
    up: float | None = None  # restarted agent's bridge serves (its ready file, or its first answer)
    driving: float | None = None  # restarted agent resumed (initialized, heard its neighbours)
    rejoined: float | None = None  # every other robot had a summary of it from after `end`
    failed: bool = False  # the restart or the partition could not be done (see detail["error"]): no rejoin
    detail: dict[str, Any] = field(default_factory=dict)

    def report(self) -> dict[str, Any]:
        out = {k: (round(v, 3) if isinstance(v, float) else v) for k, v in asdict(self).items() if k != "detail"}
        out.update(self.detail)
        if self.rejoined is not None and self.end is not None:
            out["rejoin_s"] = round(self.rejoined - (self.up if self.up is not None else self.end), 3)
        return out


class FaultRunner:
    """Carries out a `Faults` plan in a running swarm. `respawn(proc, pose)` starts a killed agent again."""

    def __init__(
        self,
        faults: Faults,
        respawn: Callable[[Any, tuple[float, float, float]], Any],
        goals: dict[int, tuple[float, float]],
        progress: bool = False,
    ) -> None:
        self.faults, self.respawn, self.goals, self.progress = faults, respawn, goals, progress
        self.events: list[_Event] = []
        self.dead: set[int] = set()
        self._pending_kills = list(faults.kills)
        self._pending_parts = list(faults.partitions)
        self._restarts: list[tuple[float, Kill, _Event]] = []
        self._tasks: set[asyncio.Task] = set()
        self._last_poll = -math.inf
        self.slow: list[Any] = []

    @property
    def done(self) -> bool:
        """Every fault was carried out and every restarted or partitioned robot rejoined (or cannot)."""
        return not (self._pending_kills or self._restarts or self._pending_parts) and all(
            e.rejoined is not None or e.failed for e in self.events if e.end is not None
        )

    def _say(self, t: float, what: str) -> None:
        if self.progress:
            print(f"  t={t:5.1f}s  fault: {what}", flush=True)

    async def attach_slow_clients(self, urls: dict[int, str]) -> None:
        """One subscriber per robot that subscribes to belief, pose and plan (JSON) and then never reads."""
        from websockets.asyncio.client import connect

        for url in urls.values():
            ws = await connect(url, max_queue=2, ping_interval=None)
            for topic in ("belief", "pose", "plan"):
                await ws.send(json.dumps({"op": "subscribe", "topic": topic}))
            self.slow.append(ws)

    async def tick(self, procs: list, monitor: Any, t: float) -> None:
        """Called on every monitor tick with the time since the start."""
        for k in [k for k in self._pending_kills if t >= k.at]:
            self._pending_kills.remove(k)
            p = procs[k.robot]
            p.popen.send_signal(signal.SIGKILL)
            p.popen.wait()
            self.dead.add(k.robot)
            self._say(t, f"killed robot {k.robot}'s agent (SIGKILL)")
            ev = _Event("kill", k.robot, t)
            self.events.append(ev)
            if k.restart_after is not None:
                self._restarts.append((k.at + k.restart_after, k, ev))
        for due, k, ev in [r for r in self._restarts if t >= r[0]]:
            self._restarts.remove((due, k, ev))
            tr = monitor.tracks[k.robot]
            x, y = (tr[-1][1], tr[-1][2]) if tr else procs[k.robot].start[:2]
            g = self.goals[k.robot]
            procs[k.robot] = self.respawn(procs[k.robot], (x, y, math.atan2(g[1] - y, g[0] - x)))
            self.dead.discard(k.robot)
            self._say(t, f"restarted robot {k.robot}'s agent at ({x:.2f}, {y:.2f})")
            ev.end = t
            self._spawn(self._resume_when_ready(procs[k.robot], monitor, ev, time.time() - t))
        for part in [p for p in self._pending_parts if t >= p.at]:
            self._pending_parts.remove(part)
            ev = _Event("partition", part.robot, t, end=t + part.duration)
            self._say(t, f"robot {part.robot} partitioned for {part.duration:g} s")
            self.events.append(ev)
            self._spawn(self._partition(monitor, part, ev))
        waiting = [e for e in self.events if e.end is not None and e.end <= t and not e.failed and self._watch(e, t)]
        if waiting and t - self._last_poll >= 0.2:
            self._last_poll = t
            await self._check_rejoined(monitor, waiting, t)

    def _spawn(self, coro: Any) -> None:
        task = asyncio.create_task(coro)
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _resume_when_ready(self, proc: Any, monitor: Any, ev: _Event, t_start: float) -> None:
        """Wait for the restarted agent's bridge and its initialization, then resume it (the swarm's agents do not
        start by themselves)."""
        from bridge.protocol import BridgeError

        client = monitor.clients[proc.id]  # reconnects by itself once the new agent listens on the same port
        ready = getattr(proc, "ready_path", None)  # written by the agent once its bridge serves
        while proc.popen.poll() is None:
            if ev.up is None and ready is not None and ready.exists():
                ev.up = time.time() - t_start
            try:
                st = await client.call("status", timeout=1.0)
            except BridgeError:
                await asyncio.sleep(0.1)
                continue
            if ev.up is None:
                ev.up = time.time() - t_start
            if st.get("initialized"):
                try:
                    await client.call("resume", timeout=2.0)
                except BridgeError:
                    await asyncio.sleep(0.1)
                    continue
                ev.driving = time.time() - t_start
                return
            await asyncio.sleep(0.1)
        ev.detail["error"] = f"restarted agent exited with {proc.popen.returncode}; see {proc.log_path}"
        ev.failed = True

    async def _partition(self, monitor: Any, part: Partition, ev: _Event) -> None:
        from bridge.protocol import BridgeError

        try:
            await monitor.clients[part.robot].call("fault", {"partition_s": part.duration}, timeout=2.0)
        except BridgeError as exc:
            ev.detail["error"] = f"the fault service refused: {exc}"
            ev.failed = True

    @staticmethod
    def _watch(ev: _Event, t: float) -> bool:
        """Still to be polled: not rejoined yet, or a restarted robot that may still stand joining (up to
        `JOIN_TIMEOUT` s after it was resumed)."""
        from agent.core import JOIN_TIMEOUT

        if ev.rejoined is None:
            return True
        return ev.fault == "kill" and (ev.driving is None or t <= ev.driving + JOIN_TIMEOUT + 0.5)

    async def _check_rejoined(self, monitor: Any, waiting: list[_Event], t: float) -> None:
        """A robot rejoined when every other live robot holds a summary of it stamped after its restart (or the
        end of its partition). A restarted robot that stands joining (its status' `joining_neighbours`) notes
        whom it waited for (`detail["joining"]`) and until when (`detail["joining_until"]`, s after the restart)."""
        status = await monitor.poll()
        for ev in waiting:
            joining = status.get(ev.robot, {}).get("joining_neighbours") if ev.fault == "kill" else None
            if joining:
                ev.detail["joining"] = sorted(set(ev.detail.get("joining", [])) | set(joining))
                ev.detail["joining_until"] = round(t - ev.end, 3)
            if ev.rejoined is not None:
                continue
            since = t - ev.end  # s since the restart / the end of the partition
            fresh = []
            for rid, st in status.items():
                if rid == ev.robot or rid in self.dead:
                    continue
                nb = next((n for n in st.get("neighbours", []) if n["id"] == ev.robot), None)
                age = None if nb is None else nb.get("summary_age_s")
                fresh.append(age is not None and age < since)
            if fresh and all(fresh):
                ev.rejoined = t
                self._say(t, f"robot {ev.robot} rejoined: every other robot has a summary of it again")

    async def close(self) -> None:
        for task in list(self._tasks):
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        for ws in self.slow:
            with contextlib.suppress(Exception):
                ws.transport.abort()

    def report(self) -> dict[str, Any]:
        return {
            "plan": self.faults.to_json(),
            "events": [e.report() for e in self.events],
            "slow_clients": len(self.slow),
        }


__all__ = ["FaultError", "FaultRunner", "Faults", "Kill", "Partition", "parse_faults"]
