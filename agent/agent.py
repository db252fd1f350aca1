"""The robot agent's asyncio shell: decentralized SVBP-MPC over the bridge, driving one MBot through `hw`.

What the robot knows and decides is `agent.core.AgentCore` (pure, tested without sockets); this module only moves
bytes and time around it. One asyncio process per robot:
- a `BridgeServer` with the topic `belief` (this robot's summary after every SVBP iteration) and the services
  `goal`, `stop`, `resume` (commanding: they need the token when one is set), `belief`, `plan`, `status`;
- one `BridgeClient` per neighbour (configured, from the fleet file, or discovered over mDNS with
  `comm.discover`), subscribed to its `belief` topic with a callback that only validates and stores the newest
  summary (never blocking the control loop), at full rate while the robot is in this one's neighbourhood and
  throttled to one summary per `comm.far_period` otherwise (re-subscribed in the background when that changes),
  and to its small `plan` topic once per `comm.plan_period` (where a far robot is when it dies,
  `AgentCore.held_obstacles`),
  plus a periodic `time` call that estimates the clock offset (sender clock - ours, from the lowest-RTT sample);
- the planner loop at `dt`: `planner.init_iterations` initialization iterations when a goal first arrives, then
  per control step a warm-start shift to the measured pose and `planner.iterations` calls of `Planner.robot_step`
  with whatever neighbour summaries are fresh (time-aligned onto this robot's grid), publishing the summary after
  the last (`comm.publish = "step"`) or after each (`"iteration"`);
- the tracker loop at `tracker.rate_hz`: feed-forward + feedback tracking of the trajectory of the highest-weight
  particle (w = phi * prod_t m_{t->s}, paper Eq. 2) through `MBotInterface.drive_world` (whose deadman zeroes the
  robot if this loop stops commanding or the pose goes stale; the separate `steinswarm watchdog` covers a killed
  process).

Fault injection for loopback experiments (`comm.inject_latency`, `comm.inject_drop`) delays or drops received
beliefs here, before the core sees them; `comm.inject_clock_offset` offsets this agent's clock, and with
`comm.allow_faults` the commanding `fault` service partitions the robot (no belief in or out) for a while.
Torch runs on one thread (a Raspberry Pi 4 has four small cores, and the
bridge and LCM need the loop).
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import math
import random
import time
from collections.abc import Callable
from typing import Any

from agent import summary as sm
from agent.config import AgentConfig
from agent.core import GOAL_BLOCK_DISTANCE, AgentCore, Link, mpc_config
from agent.errors import AgentError
from agent.metrics import ROBOT_RADIUS
from agent.route import warm_up as route_warm_up
from bridge.client import BridgeClient, ConnectionLost
from bridge.errors import RequestRefused
from bridge.protocol import BridgeError, Schema
from bridge.server import BridgeServer, ServiceError
from hw.kinematics import ZERO_TWIST
from hw.robot import MBotInterface
from runtime.kernel_cache import cache_report
from runtime.mpc import warm_up

log = logging.getLogger("agent")
# s between tries to reach a neighbour that is not there (doubling from 0.2 s): a restarted agent's neighbours
# are back within about this of its bridge answering. A refused connection costs next to nothing.
RECONNECT_MAX = 0.5


class Agent:
    """One robot's bridge endpoint, neighbour links and loops around an `AgentCore`. `await agent.run()` until
    cancelled or `shutdown()`."""

    def __init__(
        self,
        config: AgentConfig,
        robot: MBotInterface,
        *,
        clock: Callable[[], float] = time.time,
        rng: random.Random | None = None,
    ) -> None:
        self.config = config
        self.robot = robot
        skew = config.comm.inject_clock_offset
        self.clock = clock if skew == 0 else (lambda: clock() + skew)
        self.partitioned_until = -math.inf  # time.monotonic(): no belief in or out before then (`fault` service)
        self.partition_drops = 0  # summaries not published because of a partition
        self.rng = rng or random.Random(config.planner.seed * 1000 + config.robot_id)
        self.core = AgentCore(config)
        self.clients: dict[int, BridgeClient] = {}  # neighbour id -> connected client
        self.rates: dict[int, float] = {}  # neighbour id -> throttle (ms) of its belief subscription (0: full rate)
        self._retuning: set[asyncio.Task] = set()
        self._link_tasks: dict[int, asyncio.Task] = {}  # neighbour id -> its connection task
        self.published = 0  # belief summaries published (each encoded once for all subscribers)
        self.discovered: dict[int, Any] = {}  # robot id -> bridge.discovery.DiscoveredRobot (comm.discover)
        self._discovery: list[Any] = []  # announcer, browser, their AsyncZeroconf
        self._stop = asyncio.Event()
        self._tasks: list[asyncio.Task] = []
        self.server = BridgeServer(
            config.bridge_host,
            config.bridge_port,
            token=config.token,
            public_read=config.public_read,
            info={"robot_id": config.robot_id, "role": "steinswarm agent", **scene_info(config)},
            clock=self.clock,
        )
        self._register()

    # The core's state, for callers of the shell (status readers, tests).
    mpc_config = property(lambda self: self.core.mpc_config)
    planner = property(lambda self: self.core.planner)
    links = property(lambda self: self.core.links)
    goal = property(lambda self: self.core.goal)
    plan = property(lambda self: self.core.plan)
    summary = property(lambda self: self.core.summary)
    mode = property(lambda self: self.core.mode)

    def _position(self) -> tuple[float, float] | None:
        pose = self.robot.pose_now()
        return None if pose is None else (pose.x, pose.y)

    # ------------------------------------------------------------------ bridge API

    def _register(self) -> None:
        s = self.server
        s.add_topic("belief", "steinswarm/BeliefSummary", description="belief summary once per control step")
        s.add_topic("pose", "steinswarm/Pose", description="the robot's pose estimate {t, x, y, theta}, tracker rate")
        s.add_topic(
            "plan",
            "steinswarm/Plan",
            description="the tracked trajectory {t0, dt, positions, seq} after every control step, and the robots "
            "held as standing (held)",
        )
        s.add_service(
            "goal", self._svc_goal, commanding=True, args=Schema({"x": float, "y": float}), description="set a goal"
        )
        s.add_service("stop", self._svc_stop, commanding=True, description="stop the robot and hold")
        s.add_service("resume", self._svc_resume, commanding=True, description="resume driving")
        s.add_service("belief", self._svc_belief, description="the latest belief summary")
        s.add_service("plan", self._svc_plan, description="the tracked trajectory (t0, dt, positions, seq, held)")
        s.add_service("status", lambda args: self.status(), description="mode, neighbours, loop timing")
        if self.config.comm.allow_faults:
            s.add_service(
                "fault",
                self._svc_fault,
                commanding=True,
                args=Schema({"partition_s": float}),
                description="fault injection (comm.allow_faults): drop every belief to and from this robot for a while",
            )

    def _svc_fault(self, args: dict[str, Any]) -> dict[str, Any]:
        d = args["partition_s"]
        if not (math.isfinite(d) and 0 <= d <= 3600):
            raise ServiceError(f"partition_s must be a number of seconds in [0, 3600], got {d!r}")
        self.partitioned_until = time.monotonic() + d
        log.warning("fault injected: partitioned for %.1f s (no belief in or out)", d)
        return {"partitioned_s": d}

    @property
    def partitioned(self) -> bool:
        return time.monotonic() < self.partitioned_until

    def _svc_goal(self, args: dict[str, Any]) -> dict[str, Any]:
        try:
            goal = self.core.set_goal(args["x"], args["y"])
        except AgentError as exc:  # a goal outside the arena, in an obstacle or not finite: refused, said why
            log.warning("goal refused: %s", exc)
            raise ServiceError(str(exc)) from None
        log.info("new goal (%.3f, %.3f)", *goal)
        return {"goal": list(goal)}

    def _svc_stop(self, args: dict[str, Any]) -> dict[str, Any]:
        self.core.stop()
        self.robot.stop("stop service")
        return {"mode": self.mode}

    def _svc_resume(self, args: dict[str, Any]) -> dict[str, Any]:
        self.core.resume()
        return {"mode": self.mode}

    def _svc_belief(self, args: dict[str, Any]) -> dict[str, Any]:
        if self.core.summary is None:
            raise ServiceError("no belief yet (planner not initialized)")
        return sm.encode(self.core.summary)

    def _svc_plan(self, args: dict[str, Any]) -> dict[str, Any]:
        if self.core.plan is None:
            raise ServiceError("no plan yet")
        return self.core.plan_message()

    def status(self) -> dict[str, Any]:
        """The core's status with the pose, each neighbour's connection and the robot's last command."""
        pose = self.robot.pose()
        out = self.core.status(self.clock(), None if pose is None else (pose.x, pose.y))
        out = {
            "robot_id": out.pop("robot_id"),
            "mode": out.pop("mode"),
            "pose": None if pose is None else [pose.x, pose.y, pose.theta],
            "pose_age_s": self.robot.pose_age,
            **out,
        }
        for nb in out["neighbours"]:
            client = self.clients.get(nb["id"])
            nb["connected"] = bool(client is not None and client.connected)
            nb["reconnects"] = 0 if client is None else client.reconnects
            nb["throttle_ms"] = self.rates.get(nb["id"])
        sent = self.server.stats()["topics"]["belief"]
        out["traffic"] = {  # belief summaries: published (encoded once each), frames and bytes sent, received
            "published": self.published,
            "sent_frames": sent["sent_frames"],
            "sent_bytes": sent["sent_bytes"],
            "received": sum(ln.received for ln in self.links),
        }
        if self.config.comm.discover:
            out["discovered"] = [
                {"id": r.id, "url": r.url, "version": r.version, "auth": r.auth, "usable": r.compatible}
                for r in sorted(self.discovered.values(), key=lambda r: r.id)
            ]
        if self.config.comm.allow_faults:
            out["faults"] = {"partitioned": self.partitioned, "unpublished": self.partition_drops}
        out["last_command"] = list(self.robot.last_command)
        out["stop_reason"] = self.robot.stop_reason
        return out

    # ------------------------------------------------------------------ neighbours

    def _on_belief(self, link: Link, msg: Any, topic: str = "belief") -> None:
        """A neighbour's `belief` or `plan` message, through the injected faults (partition, drop, latency)."""
        c = self.config.comm
        if self.partitioned or (c.inject_drop > 0 and self.rng.random() < c.inject_drop):
            link.injected_drops += 1
            return
        if c.inject_latency > 0:
            asyncio.get_running_loop().call_later(c.inject_latency, self._accept, link, msg, topic)
        else:
            self._accept(link, msg, topic)

    def _accept(self, link: Link, msg: Any, topic: str = "belief") -> None:
        before = link.invalid
        if topic == "belief":
            self.core.accept(link, msg, self.clock())
        else:
            self.core.accept_track(link, msg)
        if link.invalid > before and (link.invalid <= 5 or link.invalid % 100 == 0):
            log.warning("dropped %s (%d so far): %s", topic, link.invalid, link.last_error)

    def _throttle_ms(self, link: Link) -> float:
        """The belief throttle this robot wants from a neighbour: full rate inside the neighbourhood, one summary
        per `comm.far_period` outside it (0: full rate for all)."""
        far = self.config.comm.far_period
        return 0.0 if link.near or far == 0 else far * 1000.0

    def _retune(self) -> None:
        """Ask each connected neighbour whose neighbourhood membership changed for its new belief rate (in the
        background: the control loop never waits for a neighbour)."""
        for ln in self.links:
            client, want = self.clients.get(ln.id), self._throttle_ms(ln)
            if client is None or self.rates.get(ln.id) == want:
                continue
            self.rates[ln.id] = want  # also if the request fails: the client re-subscribes with it on reconnect
            d = "?" if ln.distance is None else f"{ln.distance:.2f} m"
            log.info("robot %d %s the neighbourhood (%s)", ln.id, "joined" if want == 0 else "left", d)
            task = asyncio.create_task(self._resubscribe(client, want), name=f"agent-retune-{ln.id}")
            self._retuning.add(task)
            task.add_done_callback(self._retuning.discard)

    @staticmethod
    async def _resubscribe(client: BridgeClient, throttle_ms: float) -> None:
        with contextlib.suppress(BridgeError):
            await client.resubscribe("belief", throttle_ms, timeout=1.0)

    async def _link_task(self, link: Link) -> None:
        """Connect (retrying), subscribe, then estimate the clock offset periodically. Never raises."""
        delay = 0.2
        while link.id not in self.clients:
            client = BridgeClient(
                link.url, token=self.config.token, request_timeout=2.0, backoff_initial=0.2, backoff_max=RECONNECT_MAX
            )
            throttle = self._throttle_ms(link)
            try:
                await client.connect()
                await client.subscribe(
                    "belief", throttle, queue_length=1, callback=lambda m, ln=link: self._on_belief(ln, m)
                )
                await self._subscribe_plan(client, link)
            except BridgeError as exc:
                link.last_error = f"cannot reach robot {link.id}: {exc}"
                await client.close()
                await asyncio.sleep(delay * random.uniform(0.5, 1.0))
                delay = min(RECONNECT_MAX, delay * 2)
                continue
            self.clients[link.id] = client
            self.rates[link.id] = throttle
        while True:
            await self._sync_clock(link)
            await asyncio.sleep(self.config.comm.clock_sync_period)

    async def _subscribe_plan(self, client: BridgeClient, link: Link) -> None:
        """The neighbour's small `plan` topic, one per `comm.plan_period` from every robot: where a far one is when
        it dies (its summaries come every `comm.far_period`). A bridge without it (another program's) is still
        planned with, on its summaries alone."""
        ms = self.config.comm.plan_period * 1000.0
        try:
            await client.subscribe("plan", ms, queue_length=1, callback=lambda m: self._on_belief(link, m, "plan"))
        except RequestRefused as exc:
            log.info("robot %d has no plan topic (%s): a far one is placed by its summaries alone", link.id, exc)

    def _start_link(self, link: Link) -> None:
        self._link_tasks[link.id] = asyncio.create_task(self._link_task(link), name=f"agent-link-{link.id}")

    def _drop_link(self, robot_id: int) -> None:
        """Stop talking to a neighbour and forget it (a discovered robot that went away or moved)."""
        task = self._link_tasks.pop(robot_id, None)
        if task is not None:
            task.cancel()
        client = self.clients.pop(robot_id, None)
        if client is not None:
            closing = asyncio.create_task(client.close(), name=f"agent-unlink-{robot_id}")
            self._retuning.add(closing)
            closing.add_done_callback(self._retuning.discard)
        self.rates.pop(robot_id, None)
        self.core.remove_link(robot_id)

    def _discovered(self, robot: Any, present: bool) -> None:
        """A robot appeared, changed or went on the network (comm.discover). Configured neighbours (config or
        fleet file) keep their URL; a robot that speaks another protocol version is listed, not used."""
        if robot.id == self.config.robot_id or any(nb.id == robot.id for nb in self.config.neighbours):
            return
        link = next((ln for ln in self.links if ln.id == robot.id), None)
        if not present:
            if self.discovered.get(robot.id) == robot:
                del self.discovered[robot.id]
                if link is not None:
                    log.info("robot %d at %s went away", robot.id, robot.url)
                    self._drop_link(robot.id)
            return
        self.discovered[robot.id] = robot
        if not robot.compatible:
            log.warning("robot %d at %s is listed but not used: %s", robot.id, robot.url, robot.why_not)
            if link is not None:
                self._drop_link(robot.id)
            return
        if link is not None and link.url == robot.url:
            return
        if link is not None:
            self._drop_link(robot.id)
        log.info("discovered robot %d at %s", robot.id, robot.url)
        self._start_link(self.core.add_link(robot.id, robot.url))

    async def _start_discovery(self) -> None:
        from bridge.discovery import Announcer, Browser, announce_addresses, start_zeroconf

        addresses = announce_addresses(self.config.bridge_host)
        zc = start_zeroconf()
        announcer = Announcer(self.config.robot_id, self.server.port, addresses, auth=self.config.token is not None)
        browser = Browser(self._discovered)
        self._discovery = [announcer, browser, zc]
        await announcer.start(zc)
        await browser.start(zc)
        log.info("announcing robot %d on %s (mDNS); browsing for others", self.config.robot_id, ", ".join(addresses))

    async def _stop_discovery(self) -> None:
        if not self._discovery:
            return
        announcer, browser, zc = self._discovery
        self._discovery = []
        for step in (announcer.close, browser.close, zc.async_close):  # the goodbye first: others drop us at once
            try:
                await step()
            except Exception as exc:  # shutting down: log, go on with the rest
                log.warning("closing discovery: %s: %s", type(exc).__name__, exc)

    async def _sync_clock(self, link: Link) -> None:
        client = self.clients.get(link.id)
        if client is None or not client.connected:
            return
        t1 = self.clock()
        try:
            values = await client.call("time", timeout=1.0)
        except BridgeError:
            return
        t2 = self.clock()
        try:
            remote = float(values["utime"]) / 1e6
        except (TypeError, KeyError, ValueError):
            return
        link.add_clock_sample(t2 - t1, remote - 0.5 * (t1 + t2))

    def select_neighbours(self, now: float) -> tuple[list[sm.BeliefSummary], list[float], list[bool]]:
        """The core's neighbour selection at the robot's current position."""
        return self.core.select_neighbours(now, self._position())

    # ------------------------------------------------------------------ loops

    def iterate(self, publish: bool = True) -> None:
        """One SVBP iteration with the neighbours at hand, then publish the summary (unless `publish` is False:
        then none is made)."""
        summary = self.core.iterate(self.clock(), self._position(), summarize=publish)
        if summary is None:
            return
        if self.partitioned:
            self.partition_drops += 1
        else:
            self.server.publish("belief", sm.encode(summary))
            self.published += 1

    async def _initialize(self) -> None:
        self.core.initialize(self.clock(), self._position())
        n = max(1, self.mpc_config.init_iterations)
        for i in range(n):
            self.iterate(publish=self.config.comm.publish == "iteration" or i == n - 1)
            await asyncio.sleep(0)  # let beliefs in between iterations

    async def _planner_loop(self) -> None:
        core, c = self.core, self.mpc_config
        loop = asyncio.get_running_loop()
        while True:
            if core.goal is None or self.robot.pose() is None:
                await asyncio.sleep(0.05)
                continue
            if core.state is None:
                await self._initialize()
                core.update_plan()
                self.server.publish("plan", self.core.plan_message())
                next_tick = loop.time()
            next_tick += c.dt
            delay = next_tick - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            elif -delay > c.dt:  # fell more than a step behind: skip, do not run a burst
                core.missed_deadlines += 1
                next_tick = loop.time()
            start = time.perf_counter()
            now = self.clock()
            for ln in self.links:  # a neighbour whose connection closed (its agent died) is known lost at once,
                client = self.clients.get(ln.id)  # from when its client found it closed, not from this step
                lost = ln.latest is not None and (client is None or not client.connected)
                dropped = None if client is None else client.dropped_at
                core.set_lost(ln, lost, now if dropped is None else now - max(0.0, loop.time() - dropped))
            blocked, aside = core.goal_blocked_by, core.aside
            core.control_step(now, self._position())
            if core.goal_blocked_by != blocked:
                self._log_blocked(blocked)
            if core.aside != aside:
                self._log_aside()
            every = self.config.comm.publish == "iteration"
            iterations = core.step_iterations()
            for i in range(iterations):
                self.iterate(publish=every or i == iterations - 1)
                await asyncio.sleep(0)
            arrived = core.arrived_at is not None
            core.finish_step((time.perf_counter() - start) * 1000, self.clock(), self._position())
            self.server.publish("plan", self.core.plan_message())
            self._retune()
            if core.arrived_at is not None and not arrived:
                log.info("arrived at goal")

    def _log_blocked(self, before: list[int]) -> None:
        now = self.core.goal_blocked_by
        if now:
            ids = ", ".join(map(str, now))
            log.warning(
                "goal may be blocked: robot(s) %s, held as standing, may stand within %.2f m of it",
                ids,
                GOAL_BLOCK_DISTANCE,
            )
        else:
            log.info("goal no longer blocked (robot(s) %s)", ", ".join(map(str, before)))

    def _log_aside(self) -> None:
        core = self.core
        if core.aside is not None:
            ids = ", ".join(map(str, core.making_way_for))
            log.info("making way for stalled robot(s) %s: standing aside at (%.2f, %.2f)", ids, *core.aside)
        else:
            log.info("back to the goal after making way")

    async def _tracker_loop(self) -> None:
        period = 1.0 / self.config.tracker.rate_hz
        loop = asyncio.get_running_loop()
        next_tick = loop.time()
        while True:
            pose = self.robot.pose_now()
            if pose is not None:
                self.server.publish("pose", {"t": self.clock(), "x": pose.x, "y": pose.y, "theta": pose.theta})
            v = self.core.command(self.clock(), None if pose is None else (pose.x, pose.y))
            if v is None:
                if self.robot.last_command != ZERO_TWIST:
                    self.robot.stop(self.core.stand_reason())
            else:
                self.robot.drive_world(float(v[0]), float(v[1]))
            next_tick += period
            await asyncio.sleep(max(0.0, next_tick - loop.time()))
            if loop.time() - next_tick > 5 * period:
                next_tick = loop.time()

    # ------------------------------------------------------------------ lifetime

    def shutdown(self) -> None:
        self._stop.set()

    async def start(self) -> None:
        """Start the bridge server and the background tasks (the robot interface must be started)."""
        if self.planner.backend == "torch":  # one thread: the swarm's agents share the cores
            import torch

            torch.set_num_threads(1)
        # before any deadline: compiles on the first run, then loads the cache
        took = warm_up(self.planner.dtype) if self.planner.backend == "numba" else 0.0
        route_warm_up()  # the route's kernel (every backend)
        # What is imported and compiled by now lives as long as the process: take it out of the cyclic collector's
        # view, so that a full collection later walks only what the run allocates (one over the ~120,000 objects
        # of a started agent took 40 ms on this machine and 0.23 s under a swarm's load: a late control step).
        gc.collect()
        gc.freeze()
        if took > 0.0:  # first agent in this process: say whether numba compiled or loaded, and where its cache is
            report = cache_report()
            (log.info if report.compiled == 0 else log.warning)("%s", report.describe(took))
        await self.server.start()
        for ln in self.links:
            self._start_link(ln)
        if self.config.comm.discover:
            await self._start_discovery()
        self._tasks.append(asyncio.create_task(self._planner_loop(), name="agent-planner"))
        self._tasks.append(asyncio.create_task(self._tracker_loop(), name="agent-tracker"))

    async def close(self) -> None:
        self.robot.stop("agent shutdown")
        await self._stop_discovery()
        tasks = [*self._tasks, *self._link_tasks.values(), *self._retuning]
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        self._link_tasks.clear()
        self._tasks.clear()
        for client in self.clients.values():
            with contextlib.suppress(Exception):
                await client.close()
        await self.server.stop()

    async def run(self, on_started: Callable[[Agent], Any] | None = None) -> None:
        """Start, run until `shutdown()` or until a background task fails (re-raised), then stop the robot and
        close."""
        await self.start()
        try:
            if on_started is not None:
                on_started(self)
            stop = asyncio.create_task(self._stop.wait())
            done, _ = await asyncio.wait([stop, *self._tasks], return_when=asyncio.FIRST_COMPLETED)
            stop.cancel()
            for t in done:
                if t is not stop and not t.cancelled() and t.exception() is not None:
                    raise t.exception()
        finally:
            await self.close()


def scene_info(config: AgentConfig) -> dict[str, Any]:
    """What a viewer needs to draw this robot and its world, for the `info` service: the robot's radius (m), its
    speed limit and the obstacles it plans around."""
    obstacles = [
        {"shape": o.shape, "center": list(o.center), "size": list(o.size), "radius": o.radius} for o in config.obstacles
    ]
    return {"robot_radius": ROBOT_RADIUS, "max_speed": config.max_speed, "obstacles": obstacles}


__all__ = ["Agent", "ConnectionLost", "mpc_config"]
