"""Benchmark of the view: the page's frame rate in headless Chromium and the view server's CPU, with 16 robots
and particles shown; and the view server's memory while 100 pages open and close.

Three processes: 16 stand-in robots (one `BridgeServer` each, publishing `pose` at 20 Hz, `plan` at 4 Hz and a
full 50 x 11 x 2 `belief` at 12 Hz as an agent does, answering `status`), the view server as a user runs it
(`steinswarm view --fleet FILE`), and this script driving Debian's chromium with Playwright. The view server's
CPU is its own process's user + system time from /proc over the measuring window.

    PYTHONPATH=. python benchmarks/bench_view.py [--robots 16] [--seconds 20]
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a process, from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return math.nan


async def fleet(n: int, fleet_file: Path) -> None:
    """n stand-in robots on loopback; writes the fleet file once all serve, then publishes until killed."""
    from bridge.server import BridgeServer

    servers, rng = [], np.random.default_rng(0)
    for i in range(n):
        s = BridgeServer("127.0.0.1", 0, info={"robot_id": i, "robot_radius": 0.1025})
        for topic in ("pose", "plan", "belief"):
            s.add_topic(topic, f"steinswarm/{topic}")
        s.add_service("status", lambda a, i=i: _status(i))
        await s.start()
        servers.append(s)
    entries = "".join(f'[[robot]]\nid = {i}\nurl = "{s.url}"\n\n' for i, s in enumerate(servers))
    tmp = fleet_file.with_suffix(".tmp")
    tmp.write_text(entries)
    tmp.replace(fleet_file)
    t0, k = time.monotonic(), 0
    while True:
        t = time.monotonic() - t0
        for i, s in enumerate(servers):
            a = 2 * math.pi * i / n + 0.2 * t
            x, y = 1.3 * math.cos(a), 1.3 * math.sin(a)
            s.publish("pose", {"t": t, "x": x, "y": y, "theta": a + math.pi / 2})
            if k % 5 == 0:
                path = np.stack([1.3 * np.cos(a + 0.05 * np.arange(11)), 1.3 * np.sin(a + 0.05 * np.arange(11))], -1)
                s.publish("plan", {"t0": t, "dt": 0.25, "positions": path.astype(np.float32), "seq": k})
            if k % 2 == 0:  # ~12 Hz (3 iterations per 0.25 s step)
                pos = path[None] + rng.normal(0, 0.04, (50, 11, 2)) * np.arange(11)[None, :, None] ** 0.5
                s.publish(
                    "belief",
                    {
                        "robot_id": i, "seq": k, "t0": t, "dt": 0.25, "positions": pos.astype(np.float32),
                        "log_unary": np.zeros(50, np.float32), "log_in": np.zeros((2, 50), np.float32),
                        "neighbour_ids": np.array([(i + 1) % n, (i - 1) % n]),
                    },
                )  # fmt: skip
        k += 1
        await asyncio.sleep(max(0.0, t0 + k * 0.05 - time.monotonic()))


def _status(i: int) -> dict:
    return {
        "mode": "running", "goal": [0.0, 0.0], "distance_to_goal": 1.3, "initialized": True,
        "loop": {"step_ms_median": 9.0, "step_ms_p95": 15.0, "missed_deadlines": 0, "steps": 100},
        "neighbours": [{"id": (i + 1) % 16, "summary_age_s": 0.1, "clock_offset_s": 0.0}],
        "stop_reason": None, "pose_age_s": 0.01,
    }  # fmt: skip


async def raw_pages(url: str, n: int, pid: int) -> list[float]:
    """n pages over raw websockets, 10 at a time: subscribe to every fleet topic, read for 0.2 s, close."""
    import json

    from websockets.asyncio.client import connect

    async def one() -> None:
        async with connect(url, compression=None, max_size=1 << 24) as ws:
            for topic in ("fleet/state", "fleet/particles", "fleet/status"):
                await ws.send(json.dumps({"op": "subscribe", "topic": topic}))
            await ws.send(json.dumps({"op": "call_service", "service": "scene", "id": 1}))
            end = time.monotonic() + 0.2
            while time.monotonic() < end:
                try:
                    await asyncio.wait_for(ws.recv(), 0.2)
                except TimeoutError:
                    break

    rss = [rss_mb(pid)]
    for k in range(n // 10):
        await asyncio.gather(*(one() for _ in range(10)))
        if (k + 1) * 10 % (n // 5) == 0:
            await asyncio.sleep(1.0)
            rss.append(rss_mb(pid))
    return rss


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, default=16)
    ap.add_argument("--seconds", type=float, default=20.0, help="measuring window (default 20 s)")
    ap.add_argument("--raw-pages", type=int, default=1000, help="then this many raw websocket pages (0: none)")
    ap.add_argument("--fleet-only", metavar="FILE", help=argparse.SUPPRESS)  # the stand-in robots' process
    args = ap.parse_args()
    if args.fleet_only:
        asyncio.run(fleet(args.robots, Path(args.fleet_only)))
        return 0
    chromium = shutil.which("chromium")
    if chromium is None:
        sys.exit("no chromium: apt-get install -y chromium")
    from playwright.sync_api import sync_playwright

    env = dict(os.environ, PYTHONPATH=str(REPO))
    with tempfile.TemporaryDirectory() as tmp:
        fleet_file = Path(tmp) / "fleet.toml"
        robots = subprocess.Popen(
            [sys.executable, __file__, "--robots", str(args.robots), "--fleet-only", str(fleet_file)], env=env
        )
        view = None
        try:
            while not fleet_file.exists():
                time.sleep(0.1)
            view = subprocess.Popen(
                [sys.executable, "-m", "steinswarm", "view", "--fleet", str(fleet_file), "--port", "0"],
                stdout=subprocess.PIPE,
                text=True,
                env=env,
            )
            url = view.stdout.readline().split()[1]
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
                page = browser.new_page(viewport={"width": 1280, "height": 760})
                page.goto(url)
                end = time.monotonic() + 30
                count = "window.steinswarmView.robots().filter(r => r.connected).length"
                while page.evaluate(count) < args.robots and time.monotonic() < end:
                    time.sleep(0.2)
                time.sleep(3.0)  # particles subscribed at the robots (the view asks within a second or two)
                drawn = page.evaluate("document.querySelectorAll('.card').length")
                f0, c0, t0 = (
                    page.evaluate("window.steinswarmView.stats().frames"),
                    cpu_seconds(view.pid),
                    time.monotonic(),
                )
                time.sleep(args.seconds)
                f1, c1, t1 = (
                    page.evaluate("window.steinswarmView.stats().frames"),
                    cpu_seconds(view.pid),
                    time.monotonic(),
                )
                fps = (f1 - f0) / (t1 - t0)
                draw_ms = page.evaluate("window.steinswarmView.stats().draw_ms")
                cpu = 100 * (c1 - c0) / (t1 - t0)
                page.screenshot(path=str(Path(tmp) / "bench.png"))
                shutil.copy(Path(tmp) / "bench.png", "/tmp/bench_view.png")
                load = os.getloadavg()[0]
                print(
                    f"{args.robots} robots ({drawn} cards), particles on, {args.seconds:.0f} s window, load {load:.1f}:"
                )
                print(f"  page: {fps:.1f} frames/s in headless chromium, map redraw {draw_ms:.1f} ms")
                print(f"  view server: {cpu:.1f} % of one core (user + system), RSS {rss_mb(view.pid):.1f} MB")

                # 100 pages opening and closing, 3 at a time; the view server's memory before and after
                before = rss_mb(view.pid)
                context = browser.new_context()
                sys.stdout.flush()
                for _ in range(100 // 4):
                    tabs = [context.new_page() for _ in range(4)]
                    for tab in tabs:
                        tab.goto(url)
                    for tab in tabs:
                        tab.wait_for_function("window.steinswarmView.robots().length > 0", timeout=120_000)
                    for tab in tabs:
                        tab.close()
                time.sleep(2.0)
                after = rss_mb(view.pid)
                print(f"  100 pages opened and closed: view server RSS {before:.1f} -> {after:.1f} MB")
                context.close()
                browser.close()
            if args.raw_pages:
                ws_url = "ws" + url[4:]
                rss = asyncio.run(raw_pages(ws_url, args.raw_pages, view.pid))
                print(
                    f"  {args.raw_pages} raw JSON pages (subscribe all, scene, read 0.2 s, close), RSS after each "
                    f"{args.raw_pages // 5}: " + " -> ".join(f"{v:.1f}" for v in rss) + " MB"
                )
        finally:
            for p in (view, robots):
                if p is not None:
                    p.terminate()
                    p.wait(10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
