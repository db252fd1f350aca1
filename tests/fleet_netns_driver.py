"""The laptop of the simulated LAN (tests/test_fleet_netns.py), run inside one of its network namespaces.

    python tests/fleet_netns_driver.py run TOKEN N TIMEOUT   # discover N robots, start them together, watch them
    python tests/fleet_netns_driver.py gone TOKEN URL ID     # wait until the robot at URL no longer has ID as neighbour

`run` announces a fake robot 99 that speaks another protocol version (to be listed, not used), runs
`steinswarm bridge discover --json` until it lists the N robots, waits until every robot is initialized and hears the
others, resumes them all, records their true poses until all reached their goals or TIMEOUT, and prints one JSON
line: the discover listing, every robot's status, and the run's metrics. mDNS stays inside the namespaces.
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from agent.metrics import GOAL_TOLERANCE, metrics  # noqa: E402
from agent.monitor import Monitor  # noqa: E402


async def discover_cli(n: int, deadline: float) -> list[dict]:
    """`steinswarm bridge discover --json` until it lists n usable robots and the foreign one (or the deadline);
    a subprocess awaited without blocking this loop, whose zeroconf answers for the fake robot meanwhile."""
    env = dict(os.environ, PYTHONPATH=str(REPO))
    while True:
        proc = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "steinswarm", "bridge", "discover", "--json", "--timeout", "2",
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
        )  # fmt: skip
        out, err = await asyncio.wait_for(proc.communicate(), 60)
        if proc.returncode != 0:
            raise SystemExit(f"bridge discover failed: {err.decode()}")
        robots = json.loads(out)
        found = sum(r["usable"] for r in robots) >= n and any(r["id"] == 99 for r in robots)
        if found or time.monotonic() > deadline:
            return robots


async def announce_fake():
    from zeroconf import ServiceInfo
    from zeroconf.asyncio import AsyncZeroconf

    from bridge.discovery import SERVICE_TYPE, local_addresses, service_name

    zc = AsyncZeroconf()
    info = ServiceInfo(
        SERVICE_TYPE,
        service_name(99),
        port=9999,
        properties={"id": "99", "version": "99", "auth": "1"},
        parsed_addresses=local_addresses(),
    )
    await (await zc.async_register_service(info))
    return zc


async def run(token: str, n: int, timeout: float) -> dict:
    fake = await announce_fake()
    try:
        listing = await discover_cli(n, time.monotonic() + 60)
        robots = {r["id"]: r["url"] for r in listing if r["usable"]}
        monitor = Monitor(robots, token)
        await monitor.connect(60)
        deadline = time.monotonic() + 90
        while True:
            st = await monitor.poll()
            ready = len(st) == n and all(
                s.get("initialized")
                and len(s["neighbours"]) == n - 1
                and all(nb["received"] > 0 for nb in s["neighbours"])
                and any(d["id"] == 99 for d in s.get("discovered", []))
                for s in st.values()
            )
            if ready or time.monotonic() > deadline:
                break
            await asyncio.sleep(0.2)
        before = {i: dict(s) for i, s in st.items()}
        goals = {i: tuple(s["goal"]) for i, s in st.items()}
        await monitor.call_all("resume")
        t_start = time.time()
        while time.time() - t_start < timeout:
            if all(monitor.distance(i, goals[i]) < GOAL_TOLERANCE for i in robots):
                break
            await asyncio.sleep(0.05)
        t_end = time.time()
        after = await monitor.poll()
        await monitor.close()
        view = await view_discover()  # while the foreign robot is still announced
    finally:
        await fake.async_close()
    tracks = {i: np.array(monitor.tracks[i], dtype=float).reshape(-1, 3) for i in robots}
    result, _, _ = metrics(tracks, goals, t_start, t_end)
    return {
        "listing": listing, "ready": ready, "before": before, "after": after, "robots": result,
        "view": view,
    }  # fmt: skip


async def view_discover() -> dict:
    """`steinswarm view --discover`: the robots it found, as its `scene` service lists them, and what it said.
    It browses for 5 s: in 2 s on a busy machine the foreign robot's answer was once missed (the three were in)."""
    from bridge.client import BridgeClient

    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "steinswarm", "view", "--discover", "5", "--port", "0", "--host", "127.0.0.1",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    try:
        line = (await asyncio.wait_for(proc.stdout.readline(), 60)).decode()
        url = line.split()[1].replace("http://", "ws://").rstrip("/")
        async with BridgeClient(url) as client:
            scene = await client.call("scene")
    finally:
        proc.terminate()
        _, err = await proc.communicate()
    return {"line": line.strip(), "scene": scene, "stderr": err.decode()}


async def gone(token: str, url: str, robot_id: int, timeout: float = 30.0) -> dict:
    from bridge.client import BridgeClient

    async with BridgeClient(url, token=token) as client:
        deadline = time.monotonic() + timeout
        while True:
            st = await client.call("status")
            ids = [nb["id"] for nb in st["neighbours"]]
            if robot_id not in ids or time.monotonic() > deadline:
                return {"neighbours": ids, "discovered": st.get("discovered")}
            await asyncio.sleep(0.2)


def main() -> None:
    mode, token = sys.argv[1], sys.argv[2]
    if mode == "run":
        out = asyncio.run(run(token, int(sys.argv[3]), float(sys.argv[4])))
    else:
        out = asyncio.run(gone(token, sys.argv[3], int(sys.argv[4])))
    print(json.dumps(out, default=str))


if __name__ == "__main__":
    main()
