"""Fault injection in the loopback swarm (`agent.faults`, `steinswarm swarm --kill/--partition/--clock-skew/
--slow-client`): the option parsing (pure), and real swarms of agent processes on loopback sockets."""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys

import pytest

from agent.faults import FaultError, Faults, Kill, Partition, parse_faults
from agent.launcher import run_swarm
from agent.scene import circle_scene
from tests.hwtest_util import REPO_ROOT


def test_fault_options_parse_to_a_plan():
    f = parse_faults(["1@3", "2@1.5+2"], ["0@2+1.5"], ["1=0.5", "2=-0.25"], slow_client=True)
    assert f.kills == (Kill(1, 3.0, None), Kill(2, 1.5, 2.0))
    assert f.partitions == (Partition(0, 2.0, 1.5),)
    assert f.clock_skews == ((1, 0.5), (2, -0.25)) and f.skew(2) == -0.25 and f.skew(0) == 0.0
    assert f.slow_client and f and not Faults()
    assert f.dead_for_good == {1}
    f.check(3)
    assert f.to_json()["kills"][1] == {"robot": 2, "at": 1.5, "restart_after": 2.0}


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ({"kills": ["1"]}, r"--kill: expected ID@T\[\+R\], got '1'"),
        ({"kills": ["x@2"]}, "--kill: the robot id must be a non-negative integer, got 'x'"),
        ({"kills": ["1@-2"]}, "--kill: T must be a non-negative number of seconds, got '-2'"),
        ({"kills": ["1@2+soon"]}, r"--kill: R \(restart after\) must be a non-negative number"),
        ({"partitions": ["1@2"]}, r"--partition: expected ID@T\+D, got '1@2'"),
        ({"partitions": ["1@2+0"]}, r"--partition: D \(duration\) must be > 0"),
        ({"skews": ["1:0.5"]}, "--clock-skew: expected ID=S, got '1:0.5'"),
        ({"skews": ["1=nan"]}, "--clock-skew: S must be a number of seconds"),
    ],
)
def test_bad_fault_options_say_what_was_expected(args, message):
    with pytest.raises(FaultError, match=message):
        parse_faults(**args)


def test_a_plan_is_checked_against_the_swarm():
    with pytest.raises(FaultError, match=r"--kill: no robot 3 in a swarm of 3 \(ids 0 to 2\)"):
        parse_faults(["3@1"]).check(3)
    with pytest.raises(FaultError, match="--clock-skew: robot 1 given twice"):
        parse_faults(skews=["1=0.1", "1=0.2"]).check(3)


def _swarm_cli(*flags: str) -> subprocess.CompletedProcess:
    """`steinswarm swarm FLAGS` run to its end (for the refusals, which end at once)."""
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    cmd = [sys.executable, "-m", "steinswarm", "swarm", *flags]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60)


def test_the_swarm_cli_refuses_a_bad_fault_option():
    proc = _swarm_cli("--kill", "5@1")
    assert proc.returncode == 2 and "--kill: no robot 5 in a swarm of 3" in proc.stderr


def test_a_killed_agent_is_avoided_where_it_stopped_and_rejoins_after_its_restart(tmp_path):
    """SIGKILL robot 1's agent 1 s in and start it again 1.5 s later: the run goes on; the others hold robot 1 as a
    standing robot (its connection closed) and do not hit it; the restarted agent resumes from where its robot
    stopped, every other robot has its summaries again, and every robot reaches its goal."""
    faults = parse_faults(["1@1+1.5"])
    result = asyncio.run(run_swarm(circle_scene(3), tmp_path, timeout=40, progress=False, plots=False, faults=faults))
    for r in result["robots"]:
        assert r["reached"] and not r["collided"] and r["expected"], r
    (kill,) = result["faults"]["events"]
    assert kill["fault"] == "kill" and kill["robot"] == 1 and 1.0 <= kill["t"] < 1.5
    assert kill["end"] >= 1.0 + 1.5  # restarted when planned (1.5 s after the planned kill)
    assert kill["driving"] is not None and kill["rejoined"] is not None and kill["rejoin_s"] < 5.0
    assert result["faults"]["plan"]["kills"] == [{"robot": 1, "at": 1.0, "restart_after": 1.5}]
    assert "cpu_fraction" not in result["agents"][1]  # restarted: no CPU share over the whole run
    assert result["agents"][1]["rss_mb"] > 50 and result["agents"][0]["cpu_fraction"] > 0


def test_partition_clock_skew_and_a_slow_client(tmp_path):
    """Robot 2 hears and sends no belief for 1.5 s, robot 1's clock runs 0.4 s ahead, and a subscriber that never
    reads hangs on every robot: no collision, every robot arrives, the others estimate robot 1's clock offset,
    and robot 2 rejoins after its partition."""
    faults = parse_faults(partitions=["2@1+1.5"], skews=["1=0.4"], slow_client=True)
    result = asyncio.run(run_swarm(circle_scene(3), tmp_path, timeout=40, progress=False, plots=False, faults=faults))
    for r in result["robots"]:
        assert r["reached"] and not r["collided"], r
    (part,) = result["faults"]["events"]
    assert part["fault"] == "partition" and part["robot"] == 2 and part["rejoined"] is not None
    assert result["faults"]["slow_clients"] == 3
    for i in (0, 2):
        assert result["agents"][i]["clock_offsets_s"][1] == pytest.approx(0.4, abs=0.05)
    assert result["agents"][1]["clock_offsets_s"][0] == pytest.approx(-0.4, abs=0.05)
    assert all(a["missed_deadlines"] == 0 for a in result["agents"])


def test_with_stale_policy_absent_robots_stand_while_a_near_robot_is_partitioned(tmp_path):
    """`stale_policy = "absent"`: from the control step that finds robot 1's summaries stale (1 s into its 2 s
    partition) every robot near it stands, robot 1 too (it no longer hears the others), within 0.5 s, until it
    is heard again; then all of them drive on and arrive without a collision."""
    import time

    import numpy as np

    from agent.config import CommSettings

    seen: dict = {}

    async def watch(procs, monitor, t):  # keeps the monitor (true poses) and the run's start on the wall clock
        seen.setdefault("monitor", monitor)
        seen.setdefault("t0", time.time() - t)

    faults = parse_faults(partitions=["1@1+2"])
    comm = CommSettings(stale_policy="absent")
    result = asyncio.run(
        run_swarm(
            circle_scene(3), tmp_path, comm=comm, timeout=40, progress=False, plots=False, faults=faults, chaos=watch
        )
    )
    for r in result["robots"]:
        assert r["reached"] and not r["collided"], r
    (part,) = result["faults"]["events"]
    # stale 1 s after the partition began, found within a control step (0.25 s), the robot stopped within 0.5 s
    a = seen["t0"] + part["t"] + 1.0 + 0.25 + 0.5
    b = seen["t0"] + part["end"] + 0.1  # heard again a step after the partition ends, at the earliest
    for i in range(3):
        tr = np.array(seen["monitor"].tracks[i])
        inside = tr[(tr[:, 0] >= a) & (tr[:, 0] <= b)]
        assert len(inside) >= 5  # true poses at 20 Hz
        moved = np.linalg.norm(inside[-1, 1:] - inside[0, 1:])
        assert moved < 0.03, (i, moved)  # stood
        before = tr[(tr[:, 0] >= seen["t0"]) & (tr[:, 0] <= seen["t0"] + part["t"])]
        assert np.linalg.norm(before[-1, 1:] - before[0, 1:]) > 0.2  # and had been driving


def test_stopped_after_known_tracks():
    import numpy as np

    from agent.metrics import stopped_after

    t = np.arange(0.0, 2.0, 0.05)
    x = np.minimum(t, 1.0)  # 1 m/s until t = 1, then standing
    track = np.stack([t, x, np.zeros_like(t)], 1)
    assert stopped_after(track, 0.5, 1.9) == pytest.approx(0.5, abs=0.051)  # at rest from the sample after t = 1
    assert stopped_after(track, 1.2, 1.9) == 0.0  # already standing
    assert stopped_after(track, 0.5, 0.9) == pytest.approx(0.4)  # still moving at the end: the whole interval
    assert stopped_after(track, 2.5, 3.0) is None  # no samples


def test_the_watchdog_swarm_refuses_the_view():
    proc = _swarm_cli("--watchdog", "--view")
    assert proc.returncode == 2 and "--view cannot watch a --watchdog swarm" in proc.stderr


def test_with_the_watchdog_a_killed_agents_robot_stops_within_half_a_second(tmp_path):
    """`steinswarm swarm --watchdog`: each robot's simulator and watchdog are processes of their own on a udpm bus
    per robot, in a private network namespace the swarm makes. Robot 1's agent is SIGKILLed while driving: its
    simulator keeps the robot's track, the watchdog zeroes the latched command, the robot stands within 0.5 s,
    and the restarted agent drives it on to its goal."""
    from tests.hwtest_util import netns_unavailable

    reason = netns_unavailable()
    if reason:
        pytest.skip(reason)
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    cmd = [sys.executable, "-m", "steinswarm", "swarm", "--watchdog", "--kill", "1@1.5+1.5", "--timeout", "40"]
    cmd += ["--out", str(tmp_path), "--no-plots", "--quiet"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    result = json.loads((tmp_path / "metrics.json").read_text())
    assert result["watchdog"] is True
    for r in result["robots"]:
        assert r["reached"] and not r["collided"], r
    (kill,) = result["faults"]["events"]
    assert kill["fault"] == "kill" and kill["stopped_s"] is not None
    assert kill["stopped_s"] <= 0.5, kill
    assert kill["rejoined"] is not None, kill
    watchdog_log = (tmp_path / "robot1.watchdog.log").read_text()
    assert "heartbeat lost, zeroed MBOT_VEL_CMD" in watchdog_log
    assert "udpm://239.255.76.67:7701" in (tmp_path / "robot1.sim.log").read_text()
