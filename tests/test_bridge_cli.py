"""`steinswarm bridge ...` as a user runs it: subprocesses against a real server on loopback."""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import sys
from pathlib import Path

import numpy as np
import pytest

from bridge import protocol as p
from bridge.client import BridgeClient
from bridge.server import BridgeServer
from tests.bridge_helpers import UNIT

pytestmark = pytest.mark.timeout(90)
ROOT = Path(__file__).resolve().parents[1]


async def steinswarm(*args: str, timeout: float = 30.0) -> tuple[int, str, str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("STEINSWARM_TOKEN", None)
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "steinswarm",
        *args,
        env=env,
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.PIPE,
    )
    out, err = await asyncio.wait_for(proc.communicate(), timeout)
    return proc.returncode, out.decode(), err.decode()


@pytest.fixture
async def server():
    server = BridgeServer("127.0.0.1", 0, token="k", public_read=True, info={"robot_id": 4})
    commands: list = []
    server.add_topic("belief", "steinswarm/Belief")
    server.add_topic("cmd", "twist", writable=True, handler=commands.append, schema=p.Schema({"vx": float}))
    server.add_service("goal", lambda a: {"ok": a["x"]}, commanding=True, args=p.Schema({"x": float}))
    server.commands = commands
    await server.start()
    yield server
    await server.stop()


async def test_list_info_call(server):
    """list shows topics and services, info the robot id and clock offset, call prints values or JSON."""
    rc, out, err = await steinswarm("bridge", "list", server.url)
    assert rc == 0, err
    assert "r  belief  [steinswarm/Belief]" in out and "rw cmd  [twist]" in out and "goal  (commanding)" in out
    rc, out, err = await steinswarm("bridge", "info", server.url)
    assert rc == 0 and "robot_id: 4" in out and "protocol_version: 1" in out and "clock offset:" in out
    rc, out, err = await steinswarm("bridge", "call", server.url, "goal", '{"x": 2}', "--token", "k", "--json")
    assert rc == 0, err
    assert json.loads(out) == {"ok": 2.0}
    rc, out, err = await steinswarm("bridge", "call", server.url, "goal", '{"x": 2}')
    assert rc == 2 and "error: not authenticated" in err
    rc, out, err = await steinswarm("bridge", "call", server.url, "nope")
    assert rc == 2 and "unknown service 'nope'" in err
    rc, out, err = await steinswarm("bridge", "call", server.url, "goal", "{x")
    assert rc == 2 and "invalid JSON" in err


async def test_pub_reaches_handler_and_needs_token(server):
    """pub publishes a JSON message with the token; without it the error is printed and the exit code is 2."""
    rc, out, err = await steinswarm("bridge", "pub", server.url, "cmd", '{"vx": 0.3}', "--token", "k")
    assert rc == 0 and "published to cmd" in out, err
    assert server.commands == [{"vx": 0.3}]
    rc, _, err = await steinswarm("bridge", "pub", server.url, "cmd", '{"vx": 0.3}')
    assert rc == 2 and "not authenticated" in err
    assert len(server.commands) == 1


async def test_echo_once_summarizes_arrays(server):
    """echo --once prints one message with arrays summarized by dtype, shape and stats."""
    task = asyncio.create_task(steinswarm("bridge", "echo", server.url, "belief", "--once"))
    while not any(c["subscriptions"] for c in server.stats()["clients"].values()):
        await asyncio.sleep(UNIT)
    server.publish("belief", {"seq": 3, "particles": np.arange(100, dtype=np.float32).reshape(50, 2)})
    rc, out, err = await task
    assert rc == 0, err
    assert "seq: 3" in out and "particles: array float32 [50, 2] min 0 max 99 mean 49.5" in out


async def test_hz_measures_rate(server):
    """hz reports the rate of a topic published at 50 Hz."""
    task = asyncio.create_task(steinswarm("bridge", "hz", server.url, "belief", "--window", "0.5", "--duration", "2"))
    loop = asyncio.get_running_loop()
    end = loop.time() + 30
    while not task.done() and loop.time() < end:
        server.publish("belief", 0)
        await asyncio.sleep(0.02)
    rc, out, err = await task
    assert rc == 0, err
    rates = [float(r) for r in re.findall(r"average rate: ([0-9.]+) Hz", out)]
    assert rates and 30 < max(rates) < 70, out


async def test_serve_runs_a_bridge_and_stops_on_sigterm():
    """serve binds 127.0.0.1, answers info with the robot id, and exits 0 on SIGTERM."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "steinswarm", "bridge", "serve", "--port", "0", "--robot-id", "9",
        env=env, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    try:
        line = (await asyncio.wait_for(proc.stdout.readline(), 30)).decode()
        url = re.search(r"ws://127\.0\.0\.1:\d+", line).group(0)
        async with BridgeClient(url) as client:
            assert (await client.call("info"))["robot_id"] == 9
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = await asyncio.wait_for(proc.wait(), 30)
    assert rc == 0


async def test_list_shows_service_types_and_the_rosapi_services(server):
    """list prints each service's type (what /rosapi/service_type reports), the rosapi services among them."""
    rc, out, err = await steinswarm("bridge", "list", server.url)
    assert rc == 0, err
    assert "goal  (commanding)  [steinswarm/Goal]" in out
    assert "rosapi/topics  (read-only)  [rosapi/Topics]" in out
    rc, out, err = await steinswarm("bridge", "info", server.url)
    assert rc == 0 and "rosbridge v2 JSON (text frames)" in out, err
    assert "topic types: belief [steinswarm/Belief], cmd [twist]" in out
