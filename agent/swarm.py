"""The loopback swarm: one agent process per simulated MBot on 127.0.0.1, and a monitor watching them.

Each robot is a separate `steinswarm agent --sim X,Y,THETA` process (its own bridge server on a free loopback
port, its simulated MBot on its own in-process `memq://` bus, its own LCM log). The monitor (this process) reads
every robot's loopback-only `true_pose` topic and `status` service through the bridge, starts all robots together
(`resume`) once every agent is initialized and hears all its neighbours, prints progress, and ends the run when
all robots are within the goal tolerance or at the timeout. Metrics come from the simulators' ground truth.

`metrics()` and the scene builders are pure; `run_swarm()` does the I/O.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from agent.config import AgentConfig, CommSettings, Neighbour, ObstacleSpec, PlannerSettings, config_to_toml
from agent.errors import AgentError

REPO_ROOT = Path(__file__).resolve().parent.parent
ROBOT_RADIUS = 0.1025  # m, MBot (sim_hw.mbot.MBOT_RADIUS)
GOAL_TOLERANCE = 0.15  # m: the monitor's "reached" (the agents stop tracking within 0.1 m)
STOP_SPEED = 0.05  # m/s: below this away from the goal counts as a stop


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


def load_swarm_scene(spec: str, robots: int | None, obstacle: bool) -> SwarmScene:
    if spec in ("crossing", "circle"):
        scene = circle_scene(robots or 3, name=spec)
    else:
        try:
            from experiments.planning.scenes import load_scene
        except ImportError as exc:  # pragma: no cover - experiments ships with the package
            raise AgentError(f"cannot load scene {spec!r}: {exc}") from exc
        try:
            sc = load_scene(spec)
        except Exception as exc:
            raise AgentError(f"cannot load scene {spec!r}: {exc}") from exc
        obs = [
            ObstacleSpec("rectangle", tuple(o.center), size=tuple(o.size))
            if o.shape == "rectangle"
            else ObstacleSpec("circle", tuple(o.center), radius=o.radius)
            for o in sc.obstacles
        ]
        n = robots or sc.num_robots
        scene = SwarmScene(sc.name, list(sc.starts)[:n], list(sc.goals)[:n], obs, tuple(sc.bounds))
    if obstacle:
        scene = replace(scene, name=scene.name + "+obstacle", obstacles=[*scene.obstacles, _box()])
    return scene


def _box() -> ObstacleSpec:
    return ObstacleSpec("rectangle", (0.0, 0.0), size=(0.4, 0.4))


# ------------------------------------------------------------------------------------------------- metrics


def metrics(
    tracks: dict[int, np.ndarray],
    goals: dict[int, tuple[float, float]],
    t_start: float,
    t_end: float,
    tolerance: float = GOAL_TOLERANCE,
    radius: float = ROBOT_RADIUS,
    rate: float = 20.0,
) -> tuple[list[dict[str, Any]], np.ndarray, dict[int, np.ndarray]]:
    """Per-robot metrics from true-pose tracks (rows t, x, y), resampled on a common grid from t_start to t_end.

    Returns (robots, grid times relative to t_start, {id: positions on the grid (G, 2)}).
    min_separation is the smallest centre-to-centre distance to any other robot; collided: below 2 radius.
    """
    ids = sorted(tracks)
    grid = np.arange(t_start, t_end, 1.0 / rate)  # G
    grid = np.append(grid, t_end)  # the run ends at t_end: the final state is on the grid
    pos = {}
    for i in ids:
        tr = tracks[i]
        if len(tr) == 0:
            raise AgentError(f"no true pose of robot {i} was received")
        pos[i] = np.stack([np.interp(grid, tr[:, 0], tr[:, 1]), np.interp(grid, tr[:, 0], tr[:, 2])], -1)  # G 2
    allp = np.stack([pos[i] for i in ids])  # R G 2
    sep = np.linalg.norm(allp[:, None] - allp[None], axis=-1)  # R R G
    sep[np.arange(len(ids)), np.arange(len(ids))] = np.inf
    out = []
    for r, i in enumerate(ids):
        p = pos[i]
        d = np.linalg.norm(p - np.asarray(goals[i]), axis=-1)  # G
        within = np.nonzero(d < tolerance)[0]
        ttg = float(grid[within[0]] - t_start) if within.size else None
        step = np.linalg.norm(np.diff(p, axis=0), axis=-1)  # G-1
        speed = np.convolve(step * rate, np.ones(5) / 5, mode="same")  # G-1, smoothed over 0.25 s
        moving = speed >= STOP_SPEED
        away = d[1:] > tolerance
        started = np.cumsum(moving) > 0
        stops = int(np.sum(moving[:-1] & ~moving[1:] & away[1:] & started[1:]))
        min_sep = float(sep[r].min()) if len(ids) > 1 else math.inf
        out.append(
            {
                "id": i,
                "reached": ttg is not None,
                "time_to_goal": ttg,
                "path_length": float(step.sum()),
                "min_separation": min_sep if math.isfinite(min_sep) else None,
                "collided": bool(min_sep < 2 * radius),
                "stops": stops,
                "final_distance": float(d[-1]),
            }
        )
    return out, grid - t_start, pos


# ------------------------------------------------------------------------------------------------- launcher


def free_ports(n: int) -> list[int]:
    """n distinct free loopback ports (bound once to port 0, then released for the agents to take)."""
    socks, ports = [], []
    for _ in range(n):
        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


def agent_configs(
    scene: SwarmScene,
    ports: list[int],
    token: str,
    seed: int,
    latency: float,
    drop: float,
    iterations: int | None = None,
    particles: int | None = None,
    stale_policy: str | None = None,
) -> list[AgentConfig]:
    n = len(scene.starts)
    planner = PlannerSettings(seed=seed)
    if iterations is not None:
        planner = replace(planner, iterations=iterations)
    if particles is not None:
        planner = replace(planner, particles=particles)
    comm = CommSettings(inject_latency=latency, inject_drop=drop)
    if stale_policy is not None:
        comm = replace(comm, stale_policy=stale_policy)
    out = []
    for i in range(n):
        nbs = tuple(Neighbour(j, f"ws://127.0.0.1:{ports[j]}") for j in range(n) if j != i)
        out.append(
            AgentConfig(
                robot_id=i,
                lcm_url=f"memq://robot-{i}",
                goal=tuple(scene.goals[i]),
                token=token,
                autostart=False,
                bridge_port=ports[i],
                neighbours=nbs,
                planner=planner,
                comm=comm,
                obstacles=tuple(scene.obstacles),
            )
        )
    return out


@dataclass
class Proc:
    id: int
    popen: subprocess.Popen
    config_path: Path
    ready_path: Path
    log_path: Path
    start: tuple[float, float, float]


def spawn_agent(cfg: AgentConfig, start: tuple[float, float, float], run_dir: Path) -> Proc:
    i = cfg.robot_id
    cfg_path = run_dir / f"robot{i}.toml"
    cfg_path.write_text(config_to_toml(cfg))
    ready = run_dir / f"robot{i}.ready"
    ready.unlink(missing_ok=True)
    log_path = run_dir / f"robot{i}.log"
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [
        sys.executable,
        "-m",
        "steinswarm",
        "agent",
        "--config",
        str(cfg_path),
        "--sim=" + ",".join(f"{v:.6f}" for v in start),  # "=": a start may begin with "-"
        "--sim-seed",
        str(i),
        "--record",
        str(run_dir / f"robot{i}.lcmlog"),
        "--ready-file",
        str(ready),
    ]
    with open(log_path, "w") as logf:
        popen = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, env=env, start_new_session=True)
    return Proc(i, popen, cfg_path, ready, log_path, start)


def respawn_agent(proc: Proc, start: tuple[float, float, float], run_dir: Path) -> Proc:
    """Start a killed agent again from its config file (same id and port), its robot at `start`."""
    from agent.config import load_config

    return spawn_agent(load_config(proc.config_path), start, run_dir)


def stop_agents(procs: list[Proc], timeout: float = 5.0) -> None:
    for p in procs:
        if p.popen.poll() is None:
            p.popen.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for p in procs:
        try:
            p.popen.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.popen.kill()
            p.popen.wait()


class Monitor:
    """Watches every agent through its bridge: true poses (subscription) and status (polled)."""

    def __init__(self, urls: dict[int, str], token: str) -> None:
        self.urls, self.token = urls, token
        self.clients: dict[int, Any] = {}
        self.tracks: dict[int, list[tuple[float, float, float]]] = {i: [] for i in urls}
        self.status: dict[int, dict] = {}

    async def connect(self, timeout: float, procs: list[Proc] | None = None) -> None:
        from bridge.client import BridgeClient
        from bridge.protocol import BridgeError

        deadline = time.monotonic() + timeout
        for i, url in self.urls.items():
            while True:
                c = BridgeClient(url, token=self.token, request_timeout=3.0, backoff_initial=0.2, backoff_max=1.0)
                try:
                    await c.connect()
                    await c.subscribe("true_pose", queue_length=10, callback=lambda m, i=i: self._pose(i, m))
                    break
                except BridgeError as exc:
                    await c.close()
                    for p in procs or []:
                        if p.popen.poll() is not None:
                            raise AgentError(
                                f"agent {p.id} exited with {p.popen.returncode}; see {p.log_path}"
                            ) from exc
                    if time.monotonic() > deadline:
                        raise AgentError(f"robot {i} at {url} did not come up: {exc}") from exc
                    await asyncio.sleep(0.2)
            self.clients[i] = c

    def _pose(self, i: int, msg: Any) -> None:
        if isinstance(msg, dict) and all(isinstance(msg.get(k), float | int) for k in ("t", "x", "y")):
            self.tracks[i].append((float(msg["t"]), float(msg["x"]), float(msg["y"])))

    async def poll(self) -> dict[int, dict]:
        from bridge.protocol import BridgeError

        async def one(i: int) -> None:
            with contextlib.suppress(BridgeError):
                self.status[i] = await self.clients[i].call("status", timeout=2.0)

        await asyncio.gather(*(one(i) for i in self.clients))
        return self.status

    async def call_all(self, service: str) -> None:
        await asyncio.gather(*(c.call(service, timeout=3.0) for c in self.clients.values()))

    async def close(self) -> None:
        await asyncio.gather(*(c.close() for c in self.clients.values()), return_exceptions=True)

    def distance(self, i: int, goal: tuple[float, float]) -> float:
        tr = self.tracks[i]
        if not tr:
            return math.inf
        return math.hypot(tr[-1][1] - goal[0], tr[-1][2] - goal[1])


def warm_kernels(progress: bool) -> None:
    """Compile the fused planning kernels (first run after an install: ~30 s here, minutes on a Pi) or load them
    from numba's on-disk cache (under a second)."""
    from runtime.mpc import warm_up

    if progress:
        print("preparing the planning kernels (compiled on the first run only) ...", flush=True)
    took = warm_up()
    if progress and took > 2.0:
        print(f"planning kernels compiled in {took:.0f} s and cached for later runs", flush=True)


async def run_swarm(
    scene: SwarmScene,
    run_dir: Path,
    *,
    seed: int = 0,
    latency: float = 0.0,
    drop: float = 0.0,
    timeout: float = 40.0,
    startup_timeout: float = 60.0,
    iterations: int | None = None,
    particles: int | None = None,
    stale_policy: str | None = None,
    progress: bool = True,
    plots: bool = True,
    chaos: Any = None,
) -> dict[str, Any]:
    """One run of the loopback swarm; returns the metrics object (and writes metrics.json, plots, logs).

    `chaos(procs, monitor, t)` (tests): called every monitor tick, may kill and restart agents."""
    run_dir.mkdir(parents=True, exist_ok=True)
    n = len(scene.starts)
    token = secrets.token_hex(8)
    ports = free_ports(n)
    cfgs = agent_configs(scene, ports, token, seed, latency, drop, iterations, particles, stale_policy)
    starts = []
    for s, g in zip(scene.starts, scene.goals, strict=True):
        starts.append((s[0], s[1], math.atan2(g[1] - s[1], g[0] - s[0])))
    goals = {i: tuple(scene.goals[i]) for i in range(n)}
    warm_kernels(progress)  # once here, so that the agents load the compiled kernels instead of each compiling them
    procs = [spawn_agent(c, st, run_dir) for c, st in zip(cfgs, starts, strict=True)]
    monitor = Monitor({i: f"ws://127.0.0.1:{ports[i]}" for i in range(n)}, token)
    t0 = time.time()
    try:
        await monitor.connect(startup_timeout, procs)
        # Start together once every agent is initialized and has heard every neighbour.
        deadline = time.monotonic() + startup_timeout
        while True:
            for p in procs:
                if p.popen.poll() is not None:
                    raise AgentError(f"agent {p.id} exited with {p.popen.returncode}; see {p.log_path}")
            st = await monitor.poll()
            ready = len(st) == n and all(
                s.get("initialized") and all(nb["received"] > 0 for nb in s["neighbours"]) for s in st.values()
            )
            if ready:
                break
            if time.monotonic() > deadline:
                raise AgentError(f"agents not ready within {startup_timeout} s: {st}")
            await asyncio.sleep(0.1)
        await monitor.call_all("resume")
        t_start = time.time()
        if progress:
            print(f"[{scene.name}] {n} robots started ({t_start - t0:.1f} s to bring up); timeout {timeout:.0f} s")
        last_print = 0.0
        while True:
            now = time.time() - t_start
            dists = [monitor.distance(i, goals[i]) for i in range(n)]
            if chaos is not None:
                await chaos(procs, monitor, now)
            else:  # an agent that dies mid-run is an error, not a robot that merely did not arrive
                for p in procs:
                    if p.popen.poll() is not None:
                        raise AgentError(
                            f"agent {p.id} exited with {p.popen.returncode} at t={now:.1f} s; see {p.log_path}"
                        )
            if all(d < GOAL_TOLERANCE for d in dists) or now > timeout:
                break
            if progress and now - last_print >= 1.0:
                last_print = now
                txt = " ".join(f"r{i}:{d:4.2f}" for i, d in enumerate(dists))
                print(f"  t={now:5.1f}s  distance to goal [m] {txt}", flush=True)
            await asyncio.sleep(0.05)
        t_end = time.time()
        await asyncio.sleep(0.1)
        status = await monitor.poll()
    finally:
        await monitor.close()
        stop_agents(procs)
    tracks = {i: np.array(monitor.tracks[i], dtype=np.float64).reshape(-1, 3) for i in range(n)}
    robots, grid, pos = metrics(tracks, goals, t_start, t_end)
    agents = []
    for i in range(n):
        loop = status.get(i, {}).get("loop", {})
        agents.append(
            {
                "id": i,
                "step_ms_median": loop.get("step_ms_median"),
                "step_ms_p95": loop.get("step_ms_p95"),
                "missed_deadlines": loop.get("missed_deadlines"),
                "steps": loop.get("steps"),
                "clock_offsets_s": {nb["id"]: nb["clock_offset_s"] for nb in status.get(i, {}).get("neighbours", [])},
                "invalid_beliefs": sum(nb["invalid"] for nb in status.get(i, {}).get("neighbours", [])),
            }
        )
    result = {
        "scene": scene.name,
        "seed": seed,
        "latency": latency,
        "drop": drop,
        "duration": t_end - t_start,
        "all_reached": all(r["reached"] for r in robots),
        "any_collision": any(r["collided"] for r in robots),
        "robots": robots,
        "agents": agents,
    }
    (run_dir / "metrics.json").write_text(json.dumps(result, indent=2))
    if plots:
        try:
            plot_run(scene, grid, pos, goals, run_dir)
        except ImportError:
            print("matplotlib is not installed (pip install 'steinswarm[experiments]'): no plots", file=sys.stderr)
    if progress:
        print(f"{run_line(result)} -> {run_dir}")
    return result


def run_line(result: dict[str, Any]) -> str:
    """The one-line report of a run's metrics: min separation (inf with one robot) and the time to goal of the last
    robot (inf when one did not arrive); a 0.0 stays 0.0."""
    robots, agents = result["robots"], result["agents"]
    ok = "all reached" if result["all_reached"] else "NOT all reached"
    col = "collision!" if result["any_collision"] else "no collision"
    sep = min((r["min_separation"] for r in robots if r["min_separation"] is not None), default=math.inf)
    ttg = max((math.inf if r["time_to_goal"] is None else r["time_to_goal"] for r in robots), default=math.inf)
    steps = [a["step_ms_median"] for a in agents if a["step_ms_median"] is not None]
    return (
        f"[{result['scene']}] seed {result['seed']}: {ok}, {col}, min separation {sep:.2f} m, "
        f"time to goal {ttg:.1f} s, step median {np.median(steps) if steps else float('nan'):.1f} ms"
    )


def plot_run(
    scene: SwarmScene, grid: np.ndarray, pos: dict[int, np.ndarray], goals: dict[int, tuple], out: Path
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, ax = plt.subplots(figsize=(5, 5))
    for ob in scene.obstacles:
        if ob.shape == "rectangle":
            (cx, cy), (w, h) = ob.center, ob.size
            ax.add_patch(Rectangle((cx - w / 2, cy - h / 2), w, h, color="0.5"))
        else:
            ax.add_patch(Circle(ob.center, ob.radius, color="0.5"))
    for i, p in pos.items():
        c = colors[i % len(colors)]
        ax.plot(p[:, 0], p[:, 1], color=c, label=f"robot {i}")
        ax.add_patch(Circle(p[0], ROBOT_RADIUS, fill=False, color=c))
        ax.plot(*goals[i], marker="x", color=c, markersize=10, mew=2)
    x0, x1, y0, y1 = scene.bounds
    ax.set(xlim=(x0, x1), ylim=(y0, y1), aspect="equal", xlabel="x [m]", ylabel="y [m]", title=scene.name)
    ax.legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "trajectories.png", dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for i, p in pos.items():
        d = np.linalg.norm(p - np.asarray(goals[i]), axis=-1)
        ax.plot(grid, d, color=colors[i % len(colors)], label=f"robot {i}")
    ax.axhline(GOAL_TOLERANCE, color="0.6", ls="--", lw=1)
    ax.set(xlabel="time [s]", ylabel="distance to goal [m]", title=f"{scene.name}: distance to goal")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "distance_to_goal.png", dpi=120)
    plt.close(fig)


def main(args: argparse.Namespace) -> int:
    if args.runs < 1:
        raise AgentError(f"--runs must be >= 1, got {args.runs}")
    if not 0 <= args.drop < 1:
        raise AgentError(f"--drop must be in [0, 1), got {args.drop}")
    if args.latency < 0:
        raise AgentError(f"--latency must be >= 0, got {args.latency}")
    scene = load_swarm_scene(args.scene, args.robots, args.obstacle)
    out = Path(args.out)
    results = []
    for r in range(args.runs):
        run_dir = out if args.runs == 1 else out / f"run{r:02d}"
        results.append(
            asyncio.run(
                run_swarm(
                    scene,
                    run_dir,
                    seed=args.seed + r,
                    latency=args.latency,
                    drop=args.drop,
                    timeout=args.timeout,
                    iterations=args.iterations,
                    particles=args.particles,
                    stale_policy=args.stale_policy,
                    progress=not args.quiet,
                    plots=not args.no_plots,
                )
            )
        )
    doc: dict[str, Any] = results[0] if args.runs == 1 else {"runs": results}
    if args.runs > 1:
        ok = sum(r["all_reached"] and not r["any_collision"] for r in results)
        doc["summary"] = {"runs": args.runs, "all_reached_no_collision": ok}
        print(f"{ok} of {args.runs} runs: all robots reached their goals with no collision")
        (out / "metrics.json").write_text(json.dumps(doc, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=2))
    return 0 if all(r["all_reached"] and not r["any_collision"] for r in results) else 1
