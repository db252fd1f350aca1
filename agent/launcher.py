"""The loopback swarm launcher: one agent process per simulated MBot on 127.0.0.1, and a monitor watching them.

Each robot is a separate `steinswarm agent --sim X,Y,THETA` process (its own bridge server on a free loopback
port, its simulated MBot on its own in-process `memq://` bus, its own LCM log). The monitor (`agent.monitor`, in
this process) reads every robot's loopback-only `true_pose` topic and `status` service through the bridge, starts
all robots together (`resume`) once every agent is initialized and hears all its neighbours, prints progress, and
ends the run when all robots are within the goal tolerance or at the timeout. Metrics (`agent.metrics`) come from
the simulators' ground truth; `agent.scene` says where robots start and go; `agent.plots` draws the run.

`agent_configs` builds every agent's config through the config checks (`agent.config`); `run_swarm` does the I/O.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from agent.config import AgentConfig, CommSettings, PlannerSettings, config_to_toml
from agent.errors import AgentError
from agent.faults import FaultRunner, Faults
from agent.fleet import Fleet, FleetEntry, fleet_to_toml
from agent.metrics import GOAL_TOLERANCE, metrics, run_line
from agent.monitor import Monitor
from agent.scene import SwarmScene

REPO_ROOT = Path(__file__).resolve().parent.parent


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


def swarm_fleet(scene: SwarmScene, ports: list[int], starts: list[tuple[float, float, float]]) -> Fleet:
    """The loopback swarm's fleet: robot i on 127.0.0.1:ports[i] starting at starts[i], the scene's bounds."""
    robots = tuple(FleetEntry(i, f"ws://127.0.0.1:{ports[i]}", starts[i]) for i in range(len(ports)))
    return Fleet(robots, tuple(scene.bounds))


def agent_configs(
    scene: SwarmScene, ports: list[int], token: str, planner: PlannerSettings, comm: CommSettings
) -> list[AgentConfig]:
    """Every robot's config: its simulated bus, goal and loopback port, and the shared planner and comm settings
    (checked like a TOML config: the dataclasses check their fields). No neighbours: the agents read them from
    the fleet file (`swarm_fleet`)."""
    n = len(scene.starts)
    out = []
    for i in range(n):
        out.append(
            AgentConfig(
                robot_id=i,
                lcm_url=f"memq://robot-{i}",
                goal=tuple(scene.goals[i]),
                token=token,
                autostart=False,
                bridge_port=ports[i],
                planner=planner,
                comm=comm,
                obstacles=tuple(scene.obstacles),
                arena=tuple(scene.bounds),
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
    """Start `steinswarm agent --sim` for `cfg` (its config written to run_dir, with run_dir/fleet.toml)."""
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
        "--fleet",
        str(run_dir / "fleet.toml"),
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


def proc_usage(pid: int) -> tuple[float, float, float] | None:
    """(CPU seconds used, resident MB, peak resident MB) of a live process, from Linux's /proc; None elsewhere or
    once it is gone."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    ticks = os.sysconf("SC_CLK_TCK")
    fields = stat[stat.rindex(")") + 2 :].split()  # after "pid (name) ": state is field 3, utime 14, stime 15
    cpu = (int(fields[11]) + int(fields[12])) / ticks
    mem = {k: float(v.split()[0]) / 1024 for k, _, v in (ln.partition(":") for ln in status.splitlines()) if "kB" in v}
    return cpu, mem.get("VmRSS", math.nan), mem.get("VmHWM", math.nan)


def agent_report(i: int, first: dict[str, Any], last: dict[str, Any], usage: tuple, seconds: float) -> dict[str, Any]:
    """One agent's entry in the metrics: loop timing, neighbourhood changes, traffic per second and CPU and memory
    over the driving phase (`first` / `last`: its status at the start and end, `usage`: `proc_usage` at both)."""
    loop = last.get("loop", {})
    nbs = last.get("neighbours", [])
    out: dict[str, Any] = {
        "id": i,
        "step_ms_median": loop.get("step_ms_median"),
        "step_ms_p95": loop.get("step_ms_p95"),
        "missed_deadlines": loop.get("missed_deadlines"),
        "steps": loop.get("steps"),
        "command_accel_rms": loop.get("command_accel_rms"),
        "command_jerk_rms": loop.get("command_jerk_rms"),
        "clock_offsets_s": {nb["id"]: nb["clock_offset_s"] for nb in nbs},
        "invalid_beliefs": sum(nb["invalid"] for nb in nbs),
        "neighbourhood": last.get("neighbourhood"),
        "links": {nb["id"]: {"joined": nb.get("joined"), "left": nb.get("left"), "near": nb.get("near")} for nb in nbs},
    }
    a, b = first.get("traffic"), last.get("traffic")
    if a and b and seconds > 0:
        out["traffic"] = {
            "published_per_s": (b["published"] - a["published"]) / seconds,
            "sent_frames_per_s": (b["sent_frames"] - a["sent_frames"]) / seconds,
            "sent_kB_per_s": (b["sent_bytes"] - a["sent_bytes"]) / seconds / 1000,
            "received_per_s": (b["received"] - a["received"]) / seconds,
        }
    u0, u1 = usage  # u0 None: the process was restarted during the run (no CPU share over the whole of it)
    if u0 is not None and u1 is not None and seconds > 0:
        out["cpu_fraction"] = (u1[0] - u0[0]) / seconds  # of one core
    if u1 is not None:
        out["rss_mb"], out["peak_rss_mb"] = u1[1], u1[2]
    return out


def warm_kernels(progress: bool) -> None:
    """Compile the fused planning kernels (first run after an install: ~30 s here, minutes on a Pi) or load them
    from numba's on-disk cache (under a second)."""
    from runtime.mpc import warm_up

    if progress:
        print("preparing the planning kernels (compiled on the first run only) ...", flush=True)
    took = warm_up()
    if progress and took > 2.0:
        print(f"planning kernels compiled in {took:.0f} s and cached for later runs", flush=True)


async def start_together(monitor: Monitor, procs: list[Proc], timeout: float) -> dict[int, dict]:
    """Resume every agent at once when all are initialized and have heard every neighbour; returns their status
    then. An agent that exits meanwhile, or a swarm not ready within `timeout` s, raises AgentError."""
    deadline = time.monotonic() + timeout
    while True:
        for p in procs:
            if p.popen.poll() is not None:
                raise AgentError(f"agent {p.id} exited with {p.popen.returncode}; see {p.log_path}")
        st = await monitor.poll()
        ready = len(st) == len(procs) and all(
            s.get("initialized") and all(nb["received"] > 0 for nb in s["neighbours"]) for s in st.values()
        )
        if ready:
            await monitor.call_all("resume")
            return st
        if time.monotonic() > deadline:
            raise AgentError(f"agents not ready within {timeout} s: {st}")
        await asyncio.sleep(0.1)


async def run_swarm(
    scene: SwarmScene,
    run_dir: Path,
    *,
    seed: int = 0,
    planner: PlannerSettings | None = None,
    comm: CommSettings | None = None,
    timeout: float = 40.0,
    startup_timeout: float = 60.0,
    progress: bool = True,
    plots: bool = True,
    chaos: Any = None,
    view_port: int | None = None,
    faults: Faults | None = None,
) -> dict[str, Any]:
    """One run of the loopback swarm; returns the metrics object (and writes metrics.json, plots, logs).

    `view_port`: also serve the live view (`bridge.view`) on 127.0.0.1 at this port (0: any) and keep running
    after the robots arrived, until Ctrl-C (then the metrics are written as usual).

    `planner` and `comm` (defaults: the config defaults) are every agent's settings; `seed` is the planner seed.
    `faults` (`agent.faults`): agents to kill and restart, robots to partition, clocks to skew, slow subscribers;
    what happened goes into the metrics under "faults". A robot killed for good is not expected to arrive.
    `chaos(procs, monitor, t)` (tests): called every monitor tick, may kill and restart agents."""
    run_dir.mkdir(parents=True, exist_ok=True)
    n = len(scene.starts)
    token = secrets.token_hex(8)
    ports = free_ports(n)
    planner = replace(planner or PlannerSettings(), seed=seed)
    comm = comm or CommSettings()
    faults = faults or Faults()
    faults.check(n)
    cfgs = agent_configs(scene, ports, token, planner, comm)
    if faults:
        cfgs = [
            replace(c, comm=replace(c.comm, allow_faults=True, inject_clock_offset=faults.skew(c.robot_id)))
            for c in cfgs
        ]
    starts = []
    for s, g in zip(scene.starts, scene.goals, strict=True):
        starts.append((s[0], s[1], math.atan2(g[1] - s[1], g[0] - s[0])))
    goals = {i: tuple(scene.goals[i]) for i in range(n)}
    (run_dir / "fleet.toml").write_text(fleet_to_toml(swarm_fleet(scene, ports, starts)))
    warm_kernels(progress)  # once here, so that the agents load the compiled kernels instead of each compiling them
    procs = [spawn_agent(c, st, run_dir) for c, st in zip(cfgs, starts, strict=True)]
    monitor = Monitor({i: f"ws://127.0.0.1:{ports[i]}" for i in range(n)}, token)
    (run_dir / "scene.json").write_text(json.dumps(_scene_doc(scene)))
    view = None
    runner = FaultRunner(faults, lambda p, pose: respawn_agent(p, pose, run_dir), goals, progress) if faults else None
    expected = [i for i in range(n) if i not in faults.dead_for_good]
    t0 = time.time()
    try:
        await monitor.connect(startup_timeout, procs)
        if faults.slow_client:
            await runner.attach_slow_clients(monitor.urls)
        if view_port is not None:
            view = await _start_view(scene, ports, token, view_port)
        st = await start_together(monitor, procs, startup_timeout)
        t_start = time.time()
        first, usage0 = dict(st), [proc_usage(p.popen.pid) for p in procs]  # poll() refills the same dict
        pids0 = [p.popen.pid for p in procs]
        if progress:
            print(f"[{scene.name}] {n} robots started ({t_start - t0:.1f} s to bring up); timeout {timeout:.0f} s")
        last_print, announced = 0.0, False
        try:
            while True:
                now = time.time() - t_start
                dists = [monitor.distance(i, goals[i]) for i in range(n)]
                if runner is not None:
                    await runner.tick(procs, monitor, now)
                if chaos is not None:
                    await chaos(procs, monitor, now)
                else:  # an agent that dies mid-run (not killed on purpose) is an error, not a robot that is late
                    for p in procs:
                        if p.popen.poll() is not None and (runner is None or p.id not in runner.dead):
                            raise AgentError(
                                f"agent {p.id} exited with {p.popen.returncode} at t={now:.1f} s; see {p.log_path}"
                            )
                arrived = all(dists[i] < GOAL_TOLERANCE for i in expected)
                done = (arrived and (runner is None or runner.done)) or now > timeout
                if done and view is None:
                    break
                if done and not announced:  # with the view: keep watching, for new goals, until Ctrl-C
                    announced = True
                    if progress:
                        what = "all robots arrived" if now <= timeout else "timeout"
                        print(f"  t={now:5.1f}s  {what}; the view stays up for new goals until Ctrl-C", flush=True)
                if progress and not announced and now - last_print >= 1.0:
                    last_print = now
                    txt = " ".join(f"r{i}:{d:4.2f}" for i, d in enumerate(dists))
                    print(f"  t={now:5.1f}s  distance to goal [m] {txt}", flush=True)
                await asyncio.sleep(0.05)
        except asyncio.CancelledError:
            task = asyncio.current_task()
            if view is None or task is None:
                raise
            task.uncancel()  # Ctrl-C ends a run with the view: its metrics are still written
        t_end = time.time()
        await asyncio.sleep(0.1)
        status = await monitor.poll()
        usage1 = [proc_usage(p.popen.pid) for p in procs]
        usage0 = [u if p.popen.pid == pid else None for u, p, pid in zip(usage0, procs, pids0, strict=True)]
    finally:
        if runner is not None:
            await runner.close()
        if view is not None:
            await view.stop()
        await monitor.close()
        stop_agents(procs)
    tracks = {i: np.array(monitor.tracks[i], dtype=np.float64).reshape(-1, 3) for i in range(n)}
    robots, grid, pos = metrics(tracks, goals, t_start, t_end)
    for r in robots:
        r["expected"] = r["id"] in expected  # False: killed for good, not expected to arrive
    agents = [
        agent_report(i, first.get(i, {}), status.get(i, {}), (usage0[i], usage1[i]), t_end - t_start) for i in range(n)
    ]
    result = {
        "scene": scene.name,
        "seed": seed,
        "latency": comm.inject_latency,
        "drop": comm.inject_drop,
        "duration": t_end - t_start,
        "all_reached": all(r["reached"] for r in robots if r["expected"]),
        "any_collision": any(r["collided"] for r in robots),
        "robots": robots,
        "agents": agents,
    }
    if runner is not None:
        result["faults"] = runner.report()
    (run_dir / "metrics.json").write_text(json.dumps(result, indent=2))
    if plots:
        from agent.plots import plot_run

        try:
            plot_run(scene, grid, pos, goals, run_dir)
        except ImportError:
            print("matplotlib is not installed (pip install 'steinswarm[experiments]'): no plots", file=sys.stderr)
    if progress:
        print(f"{run_line(result)} -> {run_dir}")
    return result


def _scene_doc(scene: SwarmScene) -> dict[str, Any]:
    """scene.json of a run: what a replay draws besides the robots' logs (arena bounds, obstacles, starts, goals)."""
    return {
        "name": scene.name,
        "bounds": list(scene.bounds),
        "starts": [list(s) for s in scene.starts],
        "goals": [list(g) for g in scene.goals],
        "obstacles": [
            {"shape": o.shape, "center": list(o.center), "size": list(o.size), "radius": o.radius}
            for o in scene.obstacles
        ],
    }


async def _start_view(scene: SwarmScene, ports: list[int], token: str, port: int) -> Any:
    """The live view of the swarm on 127.0.0.1: commands go to the robots with the swarm's token, the page
    needs none (loopback only)."""
    from bridge.view.server import ViewServer

    robots = [(i, f"ws://127.0.0.1:{p}") for i, p in enumerate(ports)]
    obstacles = _scene_doc(scene)["obstacles"]
    view = ViewServer(robots, port=port, robot_token=token, bounds=scene.bounds, obstacles=obstacles)
    try:
        await view.start()
    except OSError as exc:
        raise AgentError(f"cannot serve the view on 127.0.0.1:{port}: {exc.strerror or exc}") from None
    print(f"view: {view.url}", flush=True)
    return view


def run_swarms(
    scene: SwarmScene,
    out: Path,
    runs: int = 1,
    *,
    seed: int = 0,
    json_path: Path | None = None,
    **options: Any,
) -> int:
    """`runs` runs with seeds seed, seed+1, ... (each in its own folder when runs > 1); writes the metrics JSON
    and returns 0 when every run had all robots reach their goals without a collision, else 1. `options` go to
    `run_swarm`."""
    if not (isinstance(runs, int) and runs >= 1):
        raise AgentError(f"runs must be an integer >= 1, got {runs!r}")
    results = []
    for r in range(runs):
        run_dir = out if runs == 1 else out / f"run{r:02d}"
        results.append(asyncio.run(run_swarm(scene, run_dir, seed=seed + r, **options)))
    doc: dict[str, Any] = results[0] if runs == 1 else {"runs": results}
    if runs > 1:
        ok = sum(r["all_reached"] and not r["any_collision"] for r in results)
        doc["summary"] = {"runs": runs, "all_reached_no_collision": ok}
        print(f"{ok} of {runs} runs: all robots reached their goals with no collision")
        (out / "metrics.json").write_text(json.dumps(doc, indent=2))
    if json_path is not None:
        Path(json_path).write_text(json.dumps(doc, indent=2))
    return 0 if all(r["all_reached"] and not r["any_collision"] for r in results) else 1
