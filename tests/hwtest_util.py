"""Shared helpers of the hw/sim_hw tests: the timing unit and private-network-namespace runs."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from agent.launcher import NETNS_SETUP  # multicast only on the loopback of a fresh network namespace

# Every timing in the hw tests is a multiple of this unit (seconds); raise it on a slow machine.
UNIT = float(os.environ.get("STEINSWARM_TEST_UNIT", "1.0"))

REPO_ROOT = Path(__file__).resolve().parent.parent


def netns_unavailable() -> str | None:
    """None if `unshare -n` works here, else the reason to skip."""
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return "unshare or ip not installed: cannot make a private network namespace for udpm"
    probe = subprocess.run(["unshare", "-n", "sh", "-c", NETNS_SETUP], capture_output=True, text=True, timeout=10)
    if probe.returncode != 0:
        return f"cannot create a private network namespace (unshare -n): {probe.stderr.strip()[:200]}"
    return None


def run_in_netns(script: str, *args: str, timeout: float) -> subprocess.CompletedProcess[str]:
    """Run `python script args...` inside a new private network namespace with multicast on lo."""
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    quoted = " ".join(f"'{a}'" for a in (sys.executable, script, *args))
    return subprocess.run(
        ["unshare", "-n", "sh", "-c", f"{NETNS_SETUP} && exec {quoted}"],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=REPO_ROOT,
    )


async def until(cond, timeout: float = 10.0) -> None:
    """Poll `cond()` every 20 ms on the running loop until it holds; AssertionError after `timeout` s."""
    import asyncio

    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while not cond():
        if loop.time() > end:
            raise AssertionError("condition not met in time")
        await asyncio.sleep(0.02)
