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

from agent.config import AgentConfig, CommSettings, PlannerSettings, TrackerSettings, config_to_toml
from agent.errors import AgentError
from agent.faults import FaultRunner, Faults
from agent.fleet import Fleet, FleetEntry, fleet_to_toml
from agent.metrics import GOAL_TOLERANCE, metrics, run_line, stopped_after
from agent.monitor import Monitor
from agent.scene import SwarmScene
from steinswarm.cli import PARENT_ENV

REPO_ROOT = Path(__file__).resolve().parent.parent
CLOSE_TIMEOUT = 10.0  # s for the monitor's, the view's and the fault runner's connections to close at the end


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


def start_poses(scene: SwarmScene) -> list[tuple[float, float, float]]:
    """Each robot's start pose: at its start, facing its goal."""
    return [(s[0], s[1], math.atan2(g[1] - s[1], g[0] - s[0])) for s, g in zip(scene.starts, scene.goals, strict=True)]


def robot_bus(i: int, watchdog: bool) -> str:
    """Robot i's LCM bus: in-process `memq://` (its simulated MBot lives in its agent's process), or with the
    watchdog a `udpm://` port of its own, shared by its agent, simulator and watchdog processes (multicast: only
    inside the private network namespace that `--watchdog` runs in, `in_private_netns`)."""
    return f"udpm://239.255.76.67:{7700 + i}?ttl=0" if watchdog else f"memq://robot-{i}"


def agent_configs(
    scene: SwarmScene,
    ports: list[int],
    token: str,
    planner: PlannerSettings,
    comm: CommSettings,
    watchdog: bool = False,
    tracker: TrackerSettings | None = None,
) -> list[AgentConfig]:
    """Every robot's config: its bus (`robot_bus`), goal and loopback port, and the shared planner, comm and
    tracker settings (checked like a TOML config: the dataclasses check their fields). No neighbours: the agents read
    them from the fleet file (`swarm_fleet`)."""
    n = len(scene.starts)
    out = []
    for i in range(n):
        out.append(
            AgentConfig(
                robot_id=i,
                lcm_url=robot_bus(i, watchdog),
                goal=tuple(scene.goals[i]),
                token=token,
                autostart=False,
                bridge_port=ports[i],
                planner=planner,
                comm=comm,
                tracker=tracker or TrackerSettings(),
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


def steinswarm_command(args: list[str]) -> list[str]:
    """`python -P -m steinswarm ARGS`: `-P` keeps the working directory off the module path, so that a swarm
    started from inside another checkout runs the code it was started with (with `PYTHONPATH` at `REPO_ROOT`)
    rather than that checkout's."""
    return [sys.executable, "-P", "-m", "steinswarm", *args]


def _steinswarm(args: list[str], log_path: Path, env: dict[str, str] | None = None) -> subprocess.Popen:
    """`steinswarm_command(ARGS)` from this checkout, in a session of its own (so a Ctrl-C reaches the launcher
    alone, which stops it), its output in log_path; it ends when this process ends, however that happens
    (`steinswarm.cli.end_with_parent`)."""
    env = dict(
        env or os.environ,
        PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
        **{PARENT_ENV: str(os.getpid())},
    )
    with open(log_path, "w") as logf:
        return subprocess.Popen(
            steinswarm_command(args),
            stdout=logf,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )


def spawn_agent(cfg: AgentConfig, start: tuple[float, float, float], run_dir: Path, sim: bool = True) -> Proc:
    """Start `steinswarm agent` for `cfg` (its config written to run_dir, with run_dir/fleet.toml): with its
    simulated MBot in-process (`--sim`, the default) or, `sim=False`, on the bus of a `spawn_robot` robot."""
    i = cfg.robot_id
    cfg_path = run_dir / f"robot{i}.toml"
    cfg_path.write_text(config_to_toml(cfg))
    ready = run_dir / f"robot{i}.ready"
    ready.unlink(missing_ok=True)
    log_path = run_dir / f"robot{i}.log"
    args = ["agent", "--config", str(cfg_path), "--fleet", str(run_dir / "fleet.toml")]
    if sim:  # "=": a start may begin with "-"
        args += ["--sim=" + ",".join(f"{v:.6f}" for v in start), "--sim-seed", str(i)]
    args += ["--record", str(run_dir / f"robot{i}.lcmlog"), "--ready-file", str(ready)]
    return Proc(i, _steinswarm(args, log_path), cfg_path, ready, log_path, start)


def respawn_agent(proc: Proc, start: tuple[float, float, float], run_dir: Path, sim: bool = True) -> Proc:
    """Start a killed agent again from its config file (same id and port); with `sim` its in-process robot at
    `start` (without, the robot is where its own simulator process holds it)."""
    from agent.config import load_config

    return spawn_agent(load_config(proc.config_path), start, run_dir, sim)


# s without a heartbeat (10 Hz) before the watchdog zeroes the command: with the simulator's 25 Hz tick a robot
# stands within 0.5 s of its agent's death
WATCHDOG_TIMEOUT = 0.4


def spawn_robot(
    i: int, start: tuple[float, float, float], truth_port: int, token: str, run_dir: Path
) -> list[subprocess.Popen]:
    """Robot i as on a real MBot, for `--watchdog`: `steinswarm sim` (the board and SLAM, with its ground truth on
    a loopback bridge at truth_port) and `steinswarm watchdog` (zeroes the latched command `WATCHDOG_TIMEOUT` s after
    the agent's last heartbeat), both on `robot_bus(i, True)`; they outlive the robot's agent."""
    bus = robot_bus(i, True)
    x, y, th = (f"{v:.6f}" for v in start)
    sim = ["sim", "--lcm", bus, "--id", str(i), "--start", x, y, th, "--seed", str(i), "--truth-port", str(truth_port)]
    env = dict(os.environ, STEINSWARM_TOKEN=token)  # the truth bridge's token, not on a command line
    return [
        _steinswarm(sim, run_dir / f"robot{i}.sim.log", env),
        _steinswarm(["watchdog", "--lcm", bus, "--timeout", str(WATCHDOG_TIMEOUT)], run_dir / f"robot{i}.watchdog.log"),
    ]


def _netns() -> int | None:
    """The inode of this process's network namespace (Linux), None where /proc cannot tell."""
    try:
        return os.stat("/proc/self/ns/net").st_ino
    except OSError:
        return None


def in_private_netns() -> bool:
    """True in a network namespace other than the one `netns_command` was called in (or than pid 1's), where
    `--watchdog`'s multicast LCM buses stay (Linux; False where /proc cannot tell)."""
    here = _netns()
    outer = os.environ.get("STEINSWARM_OUTER_NETNS")
    if here is None:
        return False
    if outer is not None:
        return str(here) != outer
    try:
        return here != os.stat("/proc/1/ns/net").st_ino
    except OSError:
        return False


NETNS_SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 224.0.0.0/4 dev lo"


def netns_command(command: list[str]) -> list[str]:
    """`command` run in a new private network namespace with multicast on its loopback (as root `unshare -n`,
    else a user namespace `unshare -rn`); AgentError when this machine cannot make one."""
    import shutil

    if "STEINSWARM_OUTER_NETNS" in os.environ:  # run again once already, and still not in a namespace of its own
        raise AgentError("--watchdog: the private network namespace was not made (STEINSWARM_OUTER_NETNS is set)")
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        raise AgentError("--watchdog needs `unshare` (util-linux) and `ip` (iproute2) for a private network namespace")
    for flags in (["-n"], ["-rn"]) if os.geteuid() == 0 else (["-rn"],):
        probe = subprocess.run(["unshare", *flags, "sh", "-c", NETNS_SETUP], capture_output=True, text=True)
        if probe.returncode == 0:
            inner = NETNS_SETUP + ' && exec "$@"'
            marker = f"STEINSWARM_OUTER_NETNS={_netns()}"  # how the command inside knows it is inside
            return ["unshare", *flags, "env", marker, "sh", "-c", inner, "sh", *command]
    raise AgentError(
        "--watchdog runs each robot's LCM bus as multicast inside a private network namespace, and this machine "
        f"refused to make one ({probe.stderr.strip() or probe.returncode}); run as root or allow user namespaces"
    )


async def _close_within(timeout: float, runner: FaultRunner | None, view: Any, monitor: Monitor) -> None:
    """Close the fault runner's clients, the view and the monitor, giving up after `timeout` s (saying so): a
    connection that never finishes closing must not keep a run, or Ctrl-C, from ending."""
    try:
        async with asyncio.timeout(timeout):
            if runner is not None:
                await runner.close()
            if view is not None:
                await view.stop()
            await monitor.close()
    except TimeoutError:
        print(f"closing the run's connections took over {timeout:g} s; left them", file=sys.stderr, flush=True)


def stop_agents(procs: list[Proc], timeout: float = 5.0) -> None:
    stop_processes([p.popen for p in procs], timeout)


def stop_processes(popens: list[subprocess.Popen], timeout: float = 5.0) -> None:
    """SIGTERM each live process, then SIGKILL those not gone within `timeout` s."""
    for p in popens:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for p in popens:
        try:
            p.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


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
        "shed_steps": loop.get("shed_steps"),
        "steps": loop.get("steps"),
        "guarded": loop.get("guarded"),
        "command_accel_rms": loop.get("command_accel_rms"),
        "command_jerk_rms": loop.get("command_jerk_rms"),
        "clock_offsets_s": {nb["id"]: nb["clock_offset_s"] for nb in nbs},
        "invalid_beliefs": sum(nb["invalid"] for nb in nbs),
        "neighbourhood": last.get("neighbourhood"),
        "goal_blocked_by": last.get("goal_blocked_by", []),  # at the end: held robots that may stand on its goal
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
    from agent.route import warm_up as route_warm_up
    from runtime.mpc import warm_up

    if progress:
        print("preparing the planning kernels (compiled on the first run only) ...", flush=True)
    t0 = time.perf_counter()
    warm_up()
    route_warm_up()
    took = time.perf_counter() - t0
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
    tracker: TrackerSettings | None = None,
    timeout: float = 40.0,
    startup_timeout: float = 60.0,
    progress: bool = True,
    plots: bool = True,
    chaos: Any = None,
    view_port: int | None = None,
    faults: Faults | None = None,
    watchdog: bool = False,
) -> dict[str, Any]:
    """One run of the loopback swarm; returns the metrics object (and writes metrics.json, plots, logs).

    `view_port`: also serve the live view (`bridge.view`) on 127.0.0.1 at this port (0: any) and keep running
    after the robots arrived, until Ctrl-C (then the metrics are written as usual).

    `planner`, `comm` and `tracker` (defaults: the config defaults) are every agent's settings; `seed` is the
    planner seed.
    `faults` (`agent.faults`): agents to kill and restart, robots to partition, clocks to skew, slow subscribers;
    what happened goes into the metrics under "faults". A robot killed for good is not expected to arrive.
    `watchdog`: each robot's simulator and watchdog run as processes of their own beside its agent
    (`spawn_robot`), so that a killed agent's robot is stopped by its watchdog as on a real MBot (each kill event
    then has `stopped_s`, from the kill until the robot stood); only inside a private network namespace
    (`netns_command`), where the robots' multicast LCM buses stay.
    `chaos(procs, monitor, t)` (tests): called every monitor tick, may kill and restart agents."""
    if watchdog and not in_private_netns():
        raise AgentError(
            "the watchdog swarm's robots talk udpm multicast LCM, which must stay inside a private network "
            "namespace: run `steinswarm swarm --watchdog` (it makes one) or run this inside `unshare -n`"
        )
    if watchdog and view_port is not None:
        raise AgentError("the watchdog swarm runs in a private network namespace, which no browser can reach")
    run_dir.mkdir(parents=True, exist_ok=True)
    n = len(scene.starts)
    token = secrets.token_hex(8)
    ports = free_ports(2 * n if watchdog else n)
    truth_ports, ports = ports[n:], ports[:n]
    planner = replace(planner or PlannerSettings(), seed=seed)
    comm = comm or CommSettings()
    faults = faults or Faults()
    faults.check(n)
    cfgs = agent_configs(scene, ports, token, planner, comm, watchdog, tracker)
    if faults:
        cfgs = [
            replace(c, comm=replace(c.comm, allow_faults=True, inject_clock_offset=faults.skew(c.robot_id)))
            for c in cfgs
        ]
    starts = start_poses(scene)
    goals = {i: tuple(scene.goals[i]) for i in range(n)}
    (run_dir / "fleet.toml").write_text(fleet_to_toml(swarm_fleet(scene, ports, starts)))
    warm_kernels(progress)  # once here, so that the agents load the compiled kernels instead of each compiling them
    robots_hw = [spawn_robot(i, starts[i], truth_ports[i], token, run_dir) for i in range(n)] if watchdog else []
    procs = [spawn_agent(c, st, run_dir, not watchdog) for c, st in zip(cfgs, starts, strict=True)]
    truth = {i: f"ws://127.0.0.1:{truth_ports[i]}" for i in range(n)} if watchdog else None
    monitor = Monitor({i: f"ws://127.0.0.1:{ports[i]}" for i in range(n)}, token, truth)
    (run_dir / "scene.json").write_text(json.dumps(_scene_doc(scene)))
    view = None
    runner = None
    if faults:
        runner = FaultRunner(faults, lambda p, pose: respawn_agent(p, pose, run_dir, not watchdog), goals, progress)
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
        await _close_within(CLOSE_TIMEOUT, runner, view, monitor)
        stop_agents(procs)
        stop_processes([p for hw in robots_hw for p in hw])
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
        "started_at": t_start,  # wall-clock time (Unix s) of the goals' start: t = 0 of the tracks and metrics
        "duration": t_end - t_start,
        "all_reached": all(r["reached"] for r in robots if r["expected"]),
        "any_collision": any(r["collided"] for r in robots),
        "robots": robots,
        "agents": agents,
    }
    if runner is not None:
        result["faults"] = runner.report()
        if watchdog:  # the robot's own simulator kept its track through the kill
            for ev in result["faults"]["events"]:
                if ev["fault"] == "kill":
                    until = t_end if ev.get("end") is None else t_start + ev["end"]
                    ev["stopped_s"] = stopped_after(tracks[ev["robot"]], t_start + ev["t"], until)
    result["watchdog"] = watchdog
    (run_dir / "metrics.json").write_text(json.dumps(result, indent=2))
    ids = sorted(pos)  # the true positions on the metrics' 20 Hz grid, for replays and analysis
    np.savez_compressed(run_dir / "tracks.npz", t=grid, ids=np.array(ids), positions=np.stack([pos[i] for i in ids]))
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
