"""roslibpy, the rosbridge client from PyPI, against a live agent with its simulated MBot and against
`bridge serve --lcm` with a `steinswarm sim` MBot (inside a private network namespace: udpm between processes).

roslibpy runs twisted's reactor, which starts once per process, so the client runs as a process
(tests/bridge_roslibpy_checks.py) that prints what it saw; the asserts are here."""

from __future__ import annotations

import asyncio
import json
import sys
from pathlib import Path

import pytest

from agent.config import AgentConfig
from tests.hwtest_util import netns_unavailable, run_in_netns
from tests.test_agent_live import _run_agent

pytestmark = pytest.mark.timeout(240)
HERE = Path(__file__).resolve().parent


async def roslibpy_checks(mode: str, port: int, token: str) -> dict:
    proc = await asyncio.create_subprocess_exec(
        sys.executable, str(HERE / "bridge_roslibpy_checks.py"), mode, str(port), token,
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    out, err = await asyncio.wait_for(proc.communicate(), 180)
    assert proc.returncode == 0, err.decode()[-3000:]
    return json.loads(out.decode().strip().splitlines()[-1])


def check_listing(out: dict, topics: dict[str, str]) -> None:
    assert out["connected"] is True, out
    listed = dict(zip(out["topics"], out["types"], strict=True))  # get_topics(), and the types of /rosapi/topics
    for name, kind in topics.items():
        assert listed.get(name) == kind, listed
    assert all(name.startswith("/") for name in out["topics"]), out
    assert {"/info", "/list", "/rosapi/topics", "/rosapi/get_time", "/rosapi/nodes"} <= set(out["services"]), out
    secs, nsecs = out["time"]
    assert secs > 1_700_000_000 and 0 <= nsecs < 1_000_000_000, out
    assert len(out["nodes"]) == 1 and out["nodes"][0].startswith("/steinswarm"), out


async def test_roslibpy_against_a_live_agent():
    """roslibpy lists topics, services, types and the time, calls status, is refused a goal without the token,
    sets one after a raw auth op, and receives belief summaries as JSON (positions as nested lists)."""
    cfg = AgentConfig(robot_id=2, bridge_port=0, token="s3cret", goal=None, lcm_url="memq://x")
    agent, _sim, close = await _run_agent(cfg)
    try:
        out = await roslibpy_checks("agent", agent.server.port, "s3cret")
    finally:
        await close()
    check_listing(out, {"/belief": "steinswarm/BeliefSummary"})
    assert out["belief_type"] == "steinswarm/BeliefSummary", out
    assert out["nodes"] == ["/steinswarm_robot_2"], out
    assert out["status"]["values"]["robot_id"] == 2 and out["status"]["values"]["mode"] == "no goal", out
    assert "not authenticated" in out["goal_without_token"]["error"], out
    assert out["goal_with_token"] == {"values": {"goal": [0.5, 0.0]}}, out
    assert len(out["beliefs"]) == 3, out
    seqs = [b["seq"] for b in out["beliefs"]]
    assert seqs == sorted(seqs) and len(set(seqs)) == 3, out
    for belief in out["beliefs"]:
        assert belief["robot_id"] == 2, out
        positions = belief["positions"]  # M T+1 2 as nested lists
        assert (len(positions), len(positions[0]), len(positions[0][0])) == (50, 11, 2), out
        assert len(belief["log_unary"]) == 50, out
    assert out["status_after"]["values"]["mode"] not in ("no goal", "stopped"), out


_reason = netns_unavailable()


@pytest.mark.netns
@pytest.mark.skipif(_reason is not None, reason=_reason or "")
def test_roslibpy_against_bridge_serve_lcm_with_a_simulated_mbot():
    """roslibpy lists the MBot channels with their LCM types, receives odometry, cannot drive without the token
    and drives the simulated MBot after a raw auth op (the bridge's deadman stops it afterwards)."""
    proc = run_in_netns(str(HERE / "bridge_netns_serve.py"), timeout=200)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(proc.stdout.strip().splitlines()[-1])
    out = report["roslibpy"]
    assert report["rc"] == 0 and out is not None, report
    check_listing(out, {"/MBOT_ODOMETRY": "mbot_lcm_msgs/pose2D_t", "/MBOT_VEL_CMD": "mbot_lcm_msgs/twist2D_t"})
    assert dict(zip(out["topics"], out["types"], strict=True))["/SLAM_POSE"] == "mbot_lcm_msgs/pose2D_t"
    assert out["pose_type"] == "mbot_lcm_msgs/pose2D_t"
    assert len(out["poses"]) == 3 and set(out["poses"][0]) == {"utime", "x", "y", "theta"}
    assert out["pose_before_auth"][0]["x"] == pytest.approx(0.0, abs=1e-6), report  # refused: did not move
    assert out["pose_after_drive"][0]["x"] > 0.1, report  # 0.2 m/s for about 1 s
    assert out["status"]["values"]["auth_required"] is True
