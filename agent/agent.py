"""The robot agent: decentralized SVBP-MPC over the bridge, driving one MBot through `hw`.

One asyncio process per robot:
- a `BridgeServer` with the topic `belief` (this robot's summary after every SVBP iteration) and the services
  `goal`, `stop`, `resume` (commanding: they need the token when one is set), `belief`, `plan`, `status`;
- one `BridgeClient` per configured neighbour, subscribed to its `belief` topic with a callback that only
  validates and stores the newest summary (never blocking the control loop), plus a periodic `time` call that
  estimates the clock offset (sender clock - ours, from the lowest-RTT sample);
- the planner loop at `dt`: `planner.init_iterations` initialization iterations when a goal first arrives, then
  per control step a warm-start shift to the measured pose and `planner.iterations` calls of `Planner.robot_step`
  with whatever neighbour summaries are fresh (time-aligned onto this robot's grid), publishing the summary after
  each;
- the tracker loop at `tracker.rate_hz`: feed-forward + feedback tracking of the trajectory of the highest-weight
  particle (w = phi * prod_t m_{t->s}, paper Eq. 2) through `MBotInterface.drive_world` (whose deadman zeroes the
  robot if this loop stops commanding or the pose goes stale; the separate `steinswarm watchdog` covers a killed
  process).

Torch runs on one thread (a Raspberry Pi 4 has four small cores, and the bridge and LCM need the loop).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import random
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from agent import summary as sm
from agent.config import AgentConfig
from agent.controller import Tracker
from agent.errors import SummaryError
from bridge.client import BridgeClient, ConnectionLost
from bridge.protocol import BridgeError, Schema
from bridge.server import BridgeServer, ServiceError
from hw.kinematics import ZERO_TWIST
from hw.robot import MBotInterface
from runtime.costs import CostWeights, Obstacles
from runtime.mpc import MPCConfig, NeighbourData, Planner, PlanState, warm_up

log = logging.getLogger("agent")


def mpc_config(cfg: AgentConfig) -> MPCConfig:
    """The planner settings of an agent config, in velocity space as on the real robots."""
    p = cfg.planner
    costs = CostWeights(
        goal_running=p.goal_running,
        goal_terminal=p.goal_terminal,
        velocity=0.0,
        control=p.control,
        max_speed=cfg.max_speed,
        max_control=cfg.max_speed,
        collision_radius=p.collision_radius,
        obstacle_margin=p.obstacle_margin,
    )
    return MPCConfig(
        particles=p.particles,
        iterations=p.iterations,
        init_iterations=p.init_iterations,
        horizon=p.horizon,
        dt=p.dt,
        dynamics="single",
        lr=p.lr,
        init_std=p.init_std,
        costs=costs,
    )


@dataclass
class Link:
    """What this robot knows about one neighbour."""

    id: int
    url: str
    client: BridgeClient | None = None
    latest: sm.BeliefSummary | None = None
    received_at: float = -math.inf  # our clock
    received: int = 0
    invalid: int = 0
    injected_drops: int = 0
    last_error: str | None = None
    offset: float = 0.0  # s, neighbour clock - our clock
    rtt: float | None = None
    sync_samples: deque = field(default_factory=lambda: deque(maxlen=8))
    used: bool = False


class Agent:
    """One robot's planner, tracker and bridge endpoint. `await agent.run()` until cancelled or `shutdown()`."""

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
        self.clock = clock
        self.rng = rng or random.Random(config.planner.seed * 1000 + config.robot_id)
        self.mpc_config = mpc_config(config)
        self.planner = Planner(self.mpc_config, Obstacles.from_specs(config.obstacles))
        self.gen = torch.Generator().manual_seed(config.planner.seed * 1000 + config.robot_id)
        self.tracker = Tracker(
            gain=config.tracker.gain, max_speed=config.max_speed, goal_tolerance=config.tracker.goal_tolerance
        )
        self.goal: tuple[float, float] | None = config.goal
        self.enabled = config.autostart
        self.links = [Link(nb.id, nb.url) for nb in config.neighbours]
        self.state: PlanState | None = None
        self.state_ids: list[int] = []  # neighbour ids of state.log_in's rows
        self.t0 = 0.0
        self.seq = 0
        self.summary: sm.BeliefSummary | None = None
        self.plan: tuple[np.ndarray, float] | None = None  # (T+1 2 positions, t0)
        self.step_ms: deque[float] = deque(maxlen=4000)
        self.steps = 0
        self.missed_deadlines = 0
        self.iterations = 0
        self.arrived_at: float | None = None
        self._goal_changed = False
        self._stop = asyncio.Event()
        self._tasks: list[asyncio.Task] = []
        self.server = BridgeServer(
            config.bridge_host,
            config.bridge_port,
            token=config.token,
            public_read=config.public_read,
            info={"robot_id": config.robot_id, "role": "steinswarm agent"},
        )
        self._register()

    # ------------------------------------------------------------------ bridge API

    def _register(self) -> None:
        s = self.server
        s.add_topic("belief", "steinswarm/BeliefSummary", description="belief summary after every SVBP iteration")
        s.add_service(
            "goal", self._svc_goal, commanding=True, args=Schema({"x": float, "y": float}), description="set a goal"
        )
        s.add_service("stop", self._svc_stop, commanding=True, description="stop the robot and hold")
        s.add_service("resume", self._svc_resume, commanding=True, description="resume driving")
        s.add_service("belief", self._svc_belief, description="the latest belief summary")
        s.add_service("plan", self._svc_plan, description="the tracked trajectory (t0, dt, positions)")
        s.add_service("status", lambda args: self.status(), description="mode, neighbours, loop timing")

    def _svc_goal(self, args: dict[str, Any]) -> dict[str, Any]:
        self.goal = (args["x"], args["y"])
        self._goal_changed = True
        self.arrived_at = None
        log.info("new goal (%.3f, %.3f)", *self.goal)
        return {"goal": list(self.goal)}

    def _svc_stop(self, args: dict[str, Any]) -> dict[str, Any]:
        self.enabled = False
        self.robot.stop("stop service")
        return {"mode": self.mode}

    def _svc_resume(self, args: dict[str, Any]) -> dict[str, Any]:
        self.enabled = True
        return {"mode": self.mode}

    def _svc_belief(self, args: dict[str, Any]) -> dict[str, Any]:
        if self.summary is None:
            raise ServiceError("no belief yet (planner not initialized)")
        return sm.encode(self.summary)

    def _svc_plan(self, args: dict[str, Any]) -> dict[str, Any]:
        if self.plan is None:
            raise ServiceError("no plan yet")
        plan, t0 = self.plan
        return {"t0": t0, "dt": self.mpc_config.dt, "positions": plan.astype(np.float32), "seq": self.seq}

    @property
    def mode(self) -> str:
        if not self.enabled:
            return "stopped"
        if self.goal is None:
            return "no goal"
        if self.plan is None:
            return "initializing"
        return "arrived" if self.arrived_at is not None else "running"

    def status(self) -> dict[str, Any]:
        now = self.clock()
        pose = self.robot.pose()
        steps = np.array(self.step_ms) if self.step_ms else np.zeros(1)
        dist = None
        if pose is not None and self.goal is not None:
            dist = math.hypot(pose.x - self.goal[0], pose.y - self.goal[1])
        return {
            "robot_id": self.config.robot_id,
            "mode": self.mode,
            "pose": None if pose is None else [pose.x, pose.y, pose.theta],
            "pose_age_s": self.robot.pose_age,
            "goal": None if self.goal is None else list(self.goal),
            "distance_to_goal": dist,
            "seq": self.seq,
            "initialized": self.plan is not None,
            "neighbours": [
                {
                    "id": ln.id,
                    "url": ln.url,
                    "connected": bool(ln.client is not None and ln.client.connected),
                    "summary_age_s": None if ln.latest is None else now - (ln.latest.t0 - ln.offset),
                    "used": ln.used,
                    "received": ln.received,
                    "invalid": ln.invalid,
                    "injected_drops": ln.injected_drops,
                    "last_error": ln.last_error,
                    "clock_offset_s": ln.offset,
                    "clock_rtt_s": ln.rtt,
                    "reconnects": 0 if ln.client is None else ln.client.reconnects,
                }
                for ln in self.links
            ],
            "loop": {
                "steps": self.steps,
                "iterations": self.iterations,
                "step_ms_median": float(np.median(steps)),
                "step_ms_p95": float(np.percentile(steps, 95)),
                "step_ms_max": float(steps.max()),
                "missed_deadlines": self.missed_deadlines,
                "dt": self.mpc_config.dt,
            },
            "last_command": list(self.robot.last_command),
            "stop_reason": self.robot.stop_reason,
        }

    # ------------------------------------------------------------------ neighbours

    def _on_belief(self, link: Link, msg: Any) -> None:
        c = self.config.comm
        if c.inject_drop > 0 and self.rng.random() < c.inject_drop:
            link.injected_drops += 1
            return
        if c.inject_latency > 0:
            asyncio.get_running_loop().call_later(c.inject_latency, self._accept, link, msg)
        else:
            self._accept(link, msg)

    def _accept(self, link: Link, msg: Any) -> None:
        """Validate and keep the newest summary of a neighbour; a bad one is counted and dropped."""
        try:
            s = sm.decode(msg, expect_particles=self.mpc_config.particles)
            if s.robot_id != link.id:
                raise SummaryError(f"belief on robot {link.id}'s bridge claims robot id {s.robot_id}")
        except SummaryError as exc:
            link.invalid += 1
            link.last_error = str(exc)
            if link.invalid <= 5 or link.invalid % 100 == 0:
                log.warning("dropped belief (%d so far): %s", link.invalid, exc)
            return
        if link.latest is not None and s.t0 < link.latest.t0:
            return  # out of order
        link.latest = s
        link.received += 1
        link.received_at = self.clock()

    async def _link_task(self, link: Link) -> None:
        """Connect (retrying), subscribe, then estimate the clock offset periodically. Never raises."""
        delay = 0.2
        while link.client is None:
            client = BridgeClient(
                link.url, token=self.config.token, request_timeout=2.0, backoff_initial=0.2, backoff_max=2.0
            )
            try:
                await client.connect()
                await client.subscribe("belief", queue_length=1, callback=lambda m, ln=link: self._on_belief(ln, m))
            except BridgeError as exc:
                link.last_error = f"cannot reach robot {link.id}: {exc}"
                await client.close()
                await asyncio.sleep(delay * random.uniform(0.5, 1.0))
                delay = min(2.0, delay * 2)
                continue
            link.client = client
        while True:
            await self._sync_clock(link)
            await asyncio.sleep(self.config.comm.clock_sync_period)

    async def _sync_clock(self, link: Link) -> None:
        if link.client is None or not link.client.connected:
            return
        t1 = self.clock()
        try:
            values = await link.client.call("time", timeout=1.0)
        except BridgeError:
            return
        t2 = self.clock()
        try:
            remote = float(values["utime"]) / 1e6
        except (TypeError, KeyError, ValueError):
            return
        link.sync_samples.append((t2 - t1, remote - 0.5 * (t1 + t2)))
        link.rtt, link.offset = min(link.sync_samples)  # the lowest-RTT sample has the tightest offset bound

    def select_neighbours(self, now: float) -> tuple[list[sm.BeliefSummary], list[float], list[bool]]:
        """Fresh (or, with stale_policy "predict", predictable) summaries of robots within the comm radius."""
        c = self.config.comm
        pose = self.robot.pose()
        chosen = []
        for ln in self.links:
            ln.used = False
            s = ln.latest
            if s is None:
                continue
            age = now - (s.t0 - ln.offset)
            stale = age > c.max_summary_age
            if stale and (c.stale_policy == "absent" or age > 3 * c.max_summary_age + s.dt * s.horizon):
                continue
            if pose is not None:
                d = float(np.linalg.norm(s.position_now(now + ln.offset) - np.array([pose.x, pose.y])))
                if d > c.radius:
                    continue
            else:
                d = 0.0
            chosen.append((d, ln, stale))
        chosen.sort(key=lambda x: x[0])
        if c.max_neighbours:
            chosen = chosen[: c.max_neighbours]
        for _, ln, _ in chosen:
            ln.used = True
        return [ln.latest for _, ln, _ in chosen], [ln.offset for _, ln, _ in chosen], [st for _, _, st in chosen]

    # ------------------------------------------------------------------ planning

    def neighbour_data(self, now: float) -> tuple[NeighbourData, list[int]]:
        sums, offsets, predict = self.select_neighbours(now)
        c = self.mpc_config
        nd = sm.neighbour_data(self.config.robot_id, sums, self.t0, c.dt, c.horizon, offsets, predict)
        return nd, [s.robot_id for s in sums]

    def iterate(self) -> None:
        """One SVBP iteration with the neighbours at hand, then publish the summary."""
        nd, ids = self.neighbour_data(self.clock())
        self.state, _ = self.planner.robot_step(self.state, nd)
        self.state_ids = ids
        self.iterations += 1
        self.publish_summary()

    def publish_summary(self) -> None:
        st = self.state
        summ = self.planner.summary(st)
        self.seq += 1
        self.summary = sm.BeliefSummary(
            self.config.robot_id,
            self.seq,
            self.t0,
            self.mpc_config.dt,
            summ.positions.numpy().astype(np.float32),
            summ.log_unary.numpy().astype(np.float32),
            summ.log_in.reshape(len(self.state_ids), self.mpc_config.particles).numpy().astype(np.float32),
            np.array(self.state_ids, dtype=np.int64),
        )
        self.server.publish("belief", sm.encode(self.summary))

    def _start_xy(self) -> torch.Tensor:
        pose = self.robot.pose()
        return torch.tensor([[pose.x, pose.y]], dtype=self.planner.dtype)

    async def _initialize(self) -> None:
        self.t0 = self.clock()
        goal = torch.tensor([self.goal], dtype=self.planner.dtype)
        self.state = self.planner.init(self._start_xy(), goal, self.gen, neighbour_slots=0)
        self.state_ids = []
        for _ in range(max(1, self.mpc_config.init_iterations)):
            self.iterate()
            await asyncio.sleep(0)  # let beliefs in between iterations

    def _control_step(self) -> None:
        now = self.clock()
        c = self.mpc_config
        steps = min(max(round((now - self.t0) / c.dt), 0), c.horizon)
        goal = torch.tensor([self.goal], dtype=self.planner.dtype) if self._goal_changed else None
        self._goal_changed = False
        self.state = self.planner.shift(self.state, self._start_xy(), goal, steps=steps)
        self.t0 = now

    async def _planner_loop(self) -> None:
        c = self.mpc_config
        loop = asyncio.get_running_loop()
        while True:
            if self.goal is None or self.robot.pose() is None:
                await asyncio.sleep(0.05)
                continue
            if self.state is None:
                await self._initialize()
                self.plan = (self.planner.best_trajectory(self.state)[0].numpy().copy(), self.t0)
                next_tick = loop.time()
            next_tick += c.dt
            delay = next_tick - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            elif -delay > c.dt:  # fell more than a step behind: skip, do not run a burst
                self.missed_deadlines += 1
                next_tick = loop.time()
            start = time.perf_counter()
            self._control_step()
            for _ in range(c.iterations):
                self.iterate()
                await asyncio.sleep(0)
            self.plan = (self.planner.best_trajectory(self.state)[0].numpy().copy(), self.t0)
            ms = (time.perf_counter() - start) * 1000
            self.step_ms.append(ms)
            self.steps += 1
            if ms > c.dt * 1000:
                self.missed_deadlines += 1
            pose = self.robot.pose()
            d = math.hypot(pose.x - self.goal[0], pose.y - self.goal[1])
            if d < self.config.tracker.goal_tolerance:
                if self.arrived_at is None:
                    self.arrived_at = self.clock()
                    log.info("arrived at goal (%.3f m)", d)
            elif d > 2 * self.config.tracker.goal_tolerance:
                self.arrived_at = None

    async def _tracker_loop(self) -> None:
        period = 1.0 / self.config.tracker.rate_hz
        loop = asyncio.get_running_loop()
        next_tick = loop.time()
        while True:
            pose = self.robot.pose()
            if not self.enabled or self.plan is None or pose is None or self.goal is None:
                if self.robot.last_command != ZERO_TWIST:
                    self.robot.stop("stopped" if not self.enabled else "no plan")
            else:
                plan, t0 = self.plan
                v = self.tracker.command(plan, t0, self.mpc_config.dt, self.clock(), (pose.x, pose.y), self.goal)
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
        torch.set_num_threads(1)
        took = warm_up(self.planner.dtype)  # before any deadline: compiles on the first run, then loads the cache
        if took > 1.0:
            log.info("planning kernels ready in %.1f s (compiled once, cached on disk)", took)
        await self.server.start()
        for ln in self.links:
            self._tasks.append(asyncio.create_task(self._link_task(ln), name=f"agent-link-{ln.id}"))
        self._tasks.append(asyncio.create_task(self._planner_loop(), name="agent-planner"))
        self._tasks.append(asyncio.create_task(self._tracker_loop(), name="agent-tracker"))

    async def close(self) -> None:
        self.robot.stop("agent shutdown")
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        for ln in self.links:
            if ln.client is not None:
                with contextlib.suppress(Exception):
                    await ln.client.close()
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


__all__ = ["Agent", "ConnectionLost", "mpc_config"]
