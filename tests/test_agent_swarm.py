"""The loopback swarm end to end: one agent process per simulated MBot on 127.0.0.1, watched over the bridge."""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from agent.config import CommSettings
from agent.launcher import REPO_ROOT, _close_within, _steinswarm, respawn_agent, run_swarm, steinswarm_command
from agent.metrics import heading_reversals, metrics
from agent.scene import circle_scene
from steinswarm.cli import PARENT_ENV

REPO = Path(__file__).resolve().parent.parent


def _check(result: dict, n: int) -> None:
    assert len(result["robots"]) == n
    why = json.dumps({k: result.get(k) for k in ("robots", "agents", "duration")}, default=str)  # the whole story
    for r in result["robots"]:
        assert r["reached"], why
        assert not r["collided"], why
        assert r["min_separation"] > 0.205
        assert 0.8 * 2.2 < r["path_length"] < 2.0 * 2.2
    for a in result["agents"]:
        assert a["step_ms_median"] > 0 and a["steps"] > 0


def test_metrics_known_answers():
    """Path length, time to goal, separation, collisions and stop-and-go counts on hand-made tracks."""
    t = 0.05 * np.arange(101)  # 5 s at 20 Hz

    x = np.clip(t * 0.5, 0, 2.0)  # 0.5 m/s for 4 s, then still at the goal
    a = np.stack([t, x, np.zeros_like(t)], -1)
    # robot 1: drives, stops for 1 s far from its goal, drives again; passes 0.15 m from robot 0 at t=1
    x1 = np.interp(t, [0, 1, 2, 3, 5], [0.5, 0.5, 0.5, 1.0, 2.0])
    y1 = np.interp(t, [0, 1, 2, 3, 5], [1.0, 0.15, 0.15, 0.15, 1.0])
    b = np.stack([t, x1, y1], -1)
    robots, _grid, _ = metrics({0: a, 1: b}, {0: (2.0, 0.0), 1: (5.0, 5.0)}, 0.0, 5.0)
    r0, r1 = robots
    assert abs(r0["path_length"] - 2.0) < 1e-9
    assert abs(r0["time_to_goal"] - (2.0 - 0.15) / 0.5) < 0.051
    assert r0["reached"] and not r1["reached"] and r1["time_to_goal"] is None
    assert abs(r0["min_separation"] - 0.15) < 1e-9 and r0["collided"] and r1["collided"]
    assert r1["stops"] == 1 and r0["stops"] == 0
    assert r0["path_ratio"] == pytest.approx(1.0) and r0["heading_reversals"] == 0
    assert r1["heading_reversals"] == 0  # it turns, but never by more than 90 degrees within 0.25 s


def test_heading_reversals_known_answers():
    """A straight line and a gentle wiggle have no heading reversal, a back-and-forth track one per turn, a robot
    standing still none."""
    rate = 20.0
    t = np.arange(0, 5, 1 / rate)
    assert heading_reversals(np.stack([0.3 * t, 0 * t], -1), rate) == 0
    assert heading_reversals(np.stack([0.3 * t, 0.05 * np.sin(2 * math.pi * t)], -1), rate) == 0
    x = np.interp(t, [0, 1, 2, 3, 4, 5], [0, 0.3, 0, 0.3, 0, 0.3])
    assert heading_reversals(np.stack([x, 0 * x], -1), rate) == 4
    assert heading_reversals(np.zeros((50, 2)), rate) == 0


def test_two_robot_swarm_reaches_goals(tmp_path):
    """Two robots swapping places through the bridge both reach their goals without collision."""
    result = asyncio.run(run_swarm(circle_scene(2), tmp_path, timeout=30, progress=False, plots=False))
    _check(result, 2)
    assert json.loads((tmp_path / "metrics.json").read_text())["robots"][0]["id"] == 0
    assert all((tmp_path / f"robot{i}.lcmlog").stat().st_size > 1000 for i in range(2))
    tracks = np.load(tmp_path / "tracks.npz")  # the positions the metrics came from: the last one is at the goal
    assert list(tracks["ids"]) == [0, 1] and tracks["positions"].shape == (2, len(tracks["t"]), 2)
    for i, r in enumerate(result["robots"]):
        goal = np.array(circle_scene(2).goals[i])
        assert np.linalg.norm(tracks["positions"][i, -1] - goal) == pytest.approx(r["final_distance"])


def test_links_appear_when_robots_meet_and_go_when_they_part(tmp_path):
    """Two robots start 4 m apart (comm radius 1.5 m, hysteresis 0.3 m) and swap places: each starts outside the
    other's neighbourhood (throttled beliefs only), the link appears as they approach and goes once they are
    more than 1.8 m apart again; no missed deadline, no collision, both reach their goals."""
    comm = CommSettings(radius=1.5, hysteresis=0.3)
    scene = circle_scene(2, radius=2.0)
    result = asyncio.run(run_swarm(scene, tmp_path, comm=comm, timeout=40, progress=False, plots=False))
    why = json.dumps(result, default=str)
    for r in result["robots"]:
        assert r["reached"] and not r["collided"], why
    for a in result["agents"]:
        other = a["links"][1 - a["id"]]
        assert other["joined"] >= 1 and other["left"] >= 1 and other["near"] is False, why
        assert a["neighbourhood"] == [], why
        assert a["missed_deadlines"] == 0, why
        assert a["traffic"]["received_per_s"] > 0 and a["cpu_fraction"] > 0 and a["rss_mb"] > 50, why
    # while apart each saw the other at one summary per 2 s; together, at 4 Hz
    assert all(a["traffic"]["received_per_s"] < 3.5 for a in result["agents"]), why
    assert all(3.0 < a["traffic"]["published_per_s"] < 4.5 for a in result["agents"]), why  # once per 0.25 s step


def test_three_robot_swarm_via_cli(tmp_path):
    """`steinswarm swarm` (default scene: 3 crossing robots) succeeds and writes metrics JSON and plots."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "steinswarm", "swarm", "--out", str(out), "--json", str(tmp_path / "m.json")],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "distance to goal" in proc.stdout
    doc = json.loads((tmp_path / "m.json").read_text())
    _check(doc, 3)
    for key in ("id", "reached", "time_to_goal", "path_length", "min_separation", "collided", "stops"):
        assert key in doc["robots"][0]
    for key in ("id", "step_ms_median", "step_ms_p95", "missed_deadlines"):
        assert key in doc["agents"][0]
    assert (out / "trajectories.png").stat().st_size > 5000
    assert (out / "distance_to_goal.png").stat().st_size > 5000


def test_neighbour_killed_and_restarted(tmp_path):
    """SIGKILL one agent mid-run and start it again on the same port: the others drop it as stale, reconnect,
    plan with it again, and every robot still reaches its goal."""
    events: dict[str, float] = {}

    async def chaos(procs, monitor, t):
        if "killed" not in events and t > 1.0:
            procs[1].popen.send_signal(signal.SIGKILL)
            procs[1].popen.wait()
            events["killed"] = t
        elif "killed" in events and "restarted" not in events and t > events["killed"] + 1.5:
            # the robot stays where it stopped; its new agent starts from there
            _, x, y = monitor.tracks[1][-1]
            g = (-procs[1].start[0], -procs[1].start[1])
            procs[1] = respawn_agent(procs[1], (x, y, math.atan2(g[1] - y, g[0] - x)), tmp_path)
            events["restarted"] = t
        elif "restarted" in events and "resumed" not in events:
            st = await monitor.poll()
            s1 = st.get(1, {})
            if s1.get("initialized") and s1.get("seq", 0) > 0 and monitor.clients[1].connected:
                try:
                    await monitor.clients[1].call("resume", timeout=1.0)
                    events["resumed"] = t
                except Exception:
                    pass

    result = asyncio.run(run_swarm(circle_scene(3), tmp_path, timeout=45, progress=False, plots=False, chaos=chaos))
    assert {"killed", "restarted", "resumed"} <= set(events)
    for r in result["robots"]:
        assert r["reached"], r
    status0 = result["agents"][0]
    assert status0["steps"] > 0


def test_run_line_prints_zero_as_zero():
    """The run's report line prints a 0.0 separation or time to goal as 0.0, and inf only for missing values."""
    from agent.metrics import run_line

    robot = {"min_separation": 0.0, "time_to_goal": 0.0}
    result = {"scene": "s", "seed": 1, "all_reached": True, "any_collision": True, "robots": [robot, robot]}
    result["agents"] = [{"step_ms_median": 4.0}, {"step_ms_median": None}]
    line = run_line(result)
    assert "min separation 0.00 m" in line and "time to goal 0.0 s" in line and "step median 4.0 ms" in line
    result["robots"] = [{"min_separation": None, "time_to_goal": None}, {"min_separation": 0.7, "time_to_goal": 2.5}]
    line = run_line(result)
    assert "min separation 0.70 m" in line and "time to goal inf s" in line


def test_two_robot_swarm_with_the_torch_backend(tmp_path):
    """The loopback swarm with every agent on the torch planner (`planner.backend = "torch"`) crosses safely too."""
    from agent.config import PlannerSettings

    scene = circle_scene(2)
    planner = PlannerSettings(backend="torch")
    result = asyncio.run(run_swarm(scene, tmp_path, planner=planner, timeout=30, progress=False, plots=False))
    _check(result, 2)
    assert all(a["step_ms_median"] < 250 for a in result["agents"])  # inside the control period


def test_agents_run_the_launchers_code_whatever_the_working_directory(tmp_path, monkeypatch):
    """A swarm started from inside another checkout (here a folder with a decoy `steinswarm` package) still starts
    its agents from the launcher's own code: `python -P -m steinswarm`, the working directory off the path."""
    decoy = tmp_path / "steinswarm"
    decoy.mkdir()
    (decoy / "__init__.py").write_text("")
    (decoy / "__main__.py").write_text("print('the decoy ran')\n")
    monkeypatch.chdir(tmp_path)
    log = tmp_path / "out.log"
    proc = _steinswarm(["--help"], log)
    assert proc.wait(timeout=60) == 0
    text = log.read_text()
    assert "the decoy ran" not in text and "usage: steinswarm" in text, text


def _alive(pid: int) -> bool:
    """pid is a running process (not gone, not a zombie left for a parent that does not reap it)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's prctl")
def test_processes_a_launcher_started_end_when_it_is_killed(tmp_path):
    """A launcher killed with SIGKILL (no chance to stop its children) leaves nothing running: each process it
    started with `_steinswarm` (here a real `steinswarm watchdog` on an in-process LCM bus) gets SIGTERM from the
    kernel as its parent dies, and one started by a process that is no longer its parent does not start at all."""
    launcher = tmp_path / "launcher.py"
    launcher.write_text(
        "import sys, time\n"
        "from pathlib import Path\n"
        "from agent.launcher import _steinswarm\n"
        "p = _steinswarm(['watchdog', '--lcm', 'memq://', '--timeout', '0.4'], Path(sys.argv[1]))\n"
        "print(p.pid, flush=True)\n"
        "time.sleep(120)\n"
    )
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    parent = subprocess.Popen(
        [sys.executable, str(launcher), str(tmp_path / "watchdog.log")], stdout=subprocess.PIPE, text=True, env=env
    )
    child = 0
    try:
        child = int(parent.stdout.readline())
        deadline = time.monotonic() + 60
        while "watchdog" not in (tmp_path / "watchdog.log").read_text() and time.monotonic() < deadline:
            time.sleep(0.1)  # the child is up (its first log line) and past end_with_parent
        assert _alive(child), (tmp_path / "watchdog.log").read_text()
        parent.kill()
        parent.wait()
        deadline = time.monotonic() + 10
        while _alive(child) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(child), "the watchdog outlived its killed launcher"
    finally:
        parent.kill()
        parent.wait()
        parent.stdout.close()
        if child and _alive(child):
            os.kill(child, signal.SIGKILL)
    # a process told its launcher is a pid that is not its parent refuses to run
    orphan = subprocess.run(
        steinswarm_command(["--help"]),
        env=dict(env, **{PARENT_ENV: "1" if os.getppid() != 1 else "2"}),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert orphan.returncode != 0 and "has ended" in orphan.stderr, orphan


def test_the_end_of_a_run_does_not_wait_forever_for_a_connection_to_close(capsys):
    """A monitor whose close never returns (a stuck connection): the run's closing gives up after its timeout and
    says so, and a quick close is simply awaited."""

    class Closing:
        def __init__(self, hang: bool) -> None:
            self.hang, self.closed = hang, False

        async def close(self) -> None:
            if self.hang:
                await asyncio.Event().wait()
            self.closed = True

    async def main() -> tuple[float, bool]:
        t = asyncio.get_running_loop().time()
        await _close_within(0.2, None, None, Closing(hang=True))
        quick = Closing(hang=False)
        await _close_within(0.2, None, None, quick)
        return asyncio.get_running_loop().time() - t, quick.closed

    took, closed = asyncio.run(main())
    assert 0.2 <= took < 1.0 and closed
    assert "closing the run's connections took over 0.2 s" in capsys.readouterr().err
