"""Multi-process tests over real udpm multicast, each inside its own private network namespace."""

from __future__ import annotations

import json
import re

import pytest

from tests.hwtest_util import REPO_ROOT, UNIT, netns_unavailable, run_in_netns

SCENARIOS = str(REPO_ROOT / "tests" / "netns_lcm_scenarios.py")
_reason = netns_unavailable()
pytestmark = [pytest.mark.netns, pytest.mark.skipif(_reason is not None, reason=_reason or "")]


def scenario(name: str, timeout: float) -> dict:
    proc = run_in_netns(SCENARIOS, name, str(UNIT), timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_sim_process_and_driving_process_over_udpm() -> None:
    """`steinswarm sim` and `steinswarm drive` as processes: 0.2 m/s for 1 s moves the SLAM pose 0.2 m."""
    out = scenario("drive", timeout=60 * UNIT)
    assert out["rc"] == 0, out
    drive = out["drive"]
    assert drive["start"] == pytest.approx([1.0, 2.0, 0.0], abs=1e-6)
    assert drive["end"][0] - drive["start"][0] == pytest.approx(0.2 * UNIT, abs=0.03)
    assert drive["end"][1] == pytest.approx(2.0, abs=1e-6)
    assert drive["stop_reason"] == "shutdown" or drive["stop_reason"] == "stop"
    # The sim's own report of its true pose agrees with what SLAM_POSE told the driver (no noise configured).
    match = re.search(r"true pose \(([-0-9.]+), ([-0-9.]+),", out["sim"])
    assert match, out["sim"]
    assert float(match[1]) == pytest.approx(drive["end"][0], abs=1e-3)


def test_watchdog_zeroes_robot_after_agent_sigkill() -> None:
    """An agent killed with SIGKILL leaves a latched command; the watchdog zeroes it within its timeout."""
    out = scenario("watchdog", timeout=90 * UNIT)
    assert out["moving_before_kill"], out
    assert out["agent_rc"] == -9
    timeout = 0.5 * UNIT
    assert out["first_zero_after_kill_s"] is not None, out
    # Heartbeats come every 0.1 s, so the last one is at most ~0.1 s (plus jitter) before the kill.
    assert timeout - 0.15 * UNIT <= out["first_zero_after_kill_s"] <= timeout + 0.15 * UNIT
    assert out["nonzero_commands_after_kill"] == 0
    assert out["first_stopped_after_kill_s"] <= timeout + 0.25 * UNIT
    assert out["late_pose_spread_m"] == pytest.approx(0.0, abs=1e-6)  # robot no longer moving
    assert "heartbeat lost" in out["watchdog"]


def test_watchdog_stops_robot_after_real_agent_sigkill() -> None:
    """`steinswarm agent` driving a `steinswarm sim` robot over udpm is SIGKILLed mid-drive: the watchdog zeroes
    the latched command within its timeout and the robot stops (a robot is never left driving)."""
    out = scenario("agent_watchdog", timeout=150 * UNIT)
    assert out["moving_before_kill"], out
    assert out["agent_rc"] == -9
    timeout = 0.5 * UNIT
    assert out["first_zero_after_kill_s"] is not None, out
    assert out["first_zero_after_kill_s"] <= timeout + 0.2 * UNIT, out
    assert out["nonzero_commands_after_kill"] == 0
    assert out["first_stopped_after_kill_s"] <= timeout + 0.3 * UNIT
    assert out["moving_samples_late"] == 0
    assert "heartbeat lost" in out["watchdog"]
