"""The view end to end in a real browser: Debian's chromium driven by Playwright against `steinswarm swarm --view`
(3 agent processes on loopback). The page shows 3 connected robots that move; a click on the map with a robot
selected sets its goal (read back from the agent's own `status` service); "stop" brings it to mode stopped with a
zero command, "resume" moves it again; a goal outside the arena is refused and the page says why.

Screenshots go to the test's folder (mid-crossing, and after the commands); set STEINSWARM_VIEW_SCREENSHOT=PATH
to also save the mid-crossing one there (docs/figures/view.png is made so)."""

from __future__ import annotations

import asyncio
import concurrent.futures
import math
import os
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from bridge.client import BridgeClient

CHROMIUM = shutil.which("chromium")
try:
    from playwright.sync_api import sync_playwright
except ImportError:  # pragma: no cover - the [test] extra has it
    sync_playwright = None

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(
        CHROMIUM is None,
        reason="no chromium: install Debian's with `apt-get install -y chromium` (Playwright drives it; no "
        "browser download)",
    ),
    pytest.mark.skipif(sync_playwright is None, reason="playwright missing: pip install -e '.[test]'"),
]
REPO = Path(__file__).resolve().parent.parent


def _status(out: Path, rid: int) -> dict:
    """The agent's own `status`, over its bridge (port and token from the config the swarm wrote)."""
    cfg = tomllib.loads((out / f"robot{rid}.toml").read_text())

    async def call():
        async with BridgeClient(f"ws://127.0.0.1:{cfg['bridge']['port']}", token=cfg.get("token")) as c:
            return await c.call("status", timeout=5)

    with concurrent.futures.ThreadPoolExecutor(1) as pool:  # Playwright's sync API holds this thread's loop
        return pool.submit(asyncio.run, call()).result()


def _wait(cond, timeout: float, what: str, every: float = 0.1):
    end = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > end:
            raise AssertionError(f"not within {timeout} s: {what}")
        time.sleep(every)


def _click(page, x: float, y: float) -> None:
    """A click on the map at the world point (x, y) m."""
    pt = page.evaluate(f"window.steinswarmView.toScreen({x}, {y})")
    page.mouse.click(pt["x"], pt["y"])


def _ctrl_c_works() -> None:
    """In the child before exec: SIGINT at its default, so that the test's SIGINT is a Ctrl-C even where this test
    runs with SIGINT ignored (a background job of a non-interactive shell ignores it, and exec keeps that)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_view_in_chromium_against_a_three_robot_swarm(tmp_path):
    out = tmp_path / "swarm"
    env = dict(os.environ, PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "steinswarm", "swarm", "--view", "--view-port", "0", "--out", str(out)]
    proc = subprocess.Popen(
        [*cmd, "--no-plots", "--timeout", "300"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        preexec_fn=_ctrl_c_works,
    )
    lines: list[str] = []
    try:
        url = None
        end = time.monotonic() + 120
        while url is None:
            line = proc.stdout.readline()
            assert line or proc.poll() is None, f"swarm exited: {''.join(lines)}"
            lines.append(line)
            if line.startswith("view: "):
                url = line.split()[1]
            assert time.monotonic() < end, f"no view URL printed: {''.join(lines)}"
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 760})
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.goto(url)
                robots = lambda: page.evaluate("window.steinswarmView.robots()")  # noqa: E731
                _wait(lambda: len(robots()) == 3 and all(r["connected"] for r in robots()), 60, "3 connected robots")
                first = {r["id"]: (r["x"], r["y"]) for r in robots()}
                moved = lambda: all(  # noqa: E731
                    math.dist(first[r["id"]], (r["x"], r["y"])) > 0.05 for r in robots()
                )
                _wait(moved, 60, "every robot moving on the page")
                page.evaluate("window.steinswarmView.select(1)")
                time.sleep(1.5)  # mid-crossing: plans and particles of all three in the picture
                page.screenshot(path=str(tmp_path / "view_running.png"))
                if os.environ.get("STEINSWARM_VIEW_SCREENSHOT"):
                    shutil.copy(tmp_path / "view_running.png", os.environ["STEINSWARM_VIEW_SCREENSHOT"])

                # a goal by click: select robot 0, click the map at a point inside the arena
                assert page.evaluate("window.steinswarmView.select(0)") is True
                goal = (0.6, -0.6)
                _click(page, *goal)
                _wait(lambda: math.dist(_status(out, 0)["goal"], goal) < 0.01, 10, "robot 0's goal set by a click")
                _wait(lambda: (g := robots()[0]["goal"]) and math.dist(g, goal) < 0.01, 5, "the goal on the page")

                # outside the arena (+-1.5 m): refused, the page says why, the goal stays
                _click(page, 1.7, 0.0)
                _wait(lambda: "outside the arena" in page.inner_text("#messages"), 5, "refusal shown")
                assert math.dist(_status(out, 0)["goal"], goal) < 0.01

                # stop robot 0: mode stopped, zero command; resume: it moves again
                page.click('[data-action="stop"][data-robot="0"]')
                _wait(lambda: _status(out, 0)["mode"] == "stopped", 10, "robot 0 stopped")
                s = _status(out, 0)
                assert s["last_command"] == [0.0, 0.0, 0.0]
                _wait(lambda: robots()[0]["mode"] == "stopped", 5, "stopped on the page")
                _click(page, -0.6, -0.6)
                _wait(lambda: math.dist(_status(out, 0)["goal"], (-0.6, -0.6)) < 0.01, 10, "new goal while stopped")
                time.sleep(0.5)  # it has come to rest (the MBot decelerates)
                held = _status(out, 0)["pose"][:2]
                time.sleep(0.5)
                assert math.dist(_status(out, 0)["pose"][:2], held) < 0.01  # a stopped robot does not drive
                page.click('[data-action="resume"][data-robot="0"]')
                _wait(lambda: _status(out, 0)["mode"] in ("running", "arrived"), 10, "robot 0 resumed")
                _wait(lambda: math.dist(_status(out, 0)["pose"][:2], held) > 0.1, 20, "robot 0 moving again")
                time.sleep(1.0)
                page.screenshot(path=str(tmp_path / "view.png"))  # after the commands, their messages shown
                assert errors == []
            finally:
                browser.close()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # Ctrl-C: the run ends, stops its agents and writes its metrics
        try:
            rest, _ = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            rest, _ = proc.communicate()
    # 1: not every robot reached the scene's goal (robot 0 was sent elsewhere); the run is still written
    assert proc.returncode in (0, 1), "".join(lines) + rest
    assert (out / "metrics.json").exists() and "[crossing] seed 0:" in rest
    _replay_in_chromium(out, env)


def _serve_replay(out: Path, env: dict, port: int = 0) -> tuple[subprocess.Popen, str]:
    cmd = [sys.executable, "-m", "steinswarm", "view", "--replay", str(out), "--port", str(port)]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, preexec_fn=_ctrl_c_works
    )
    line = proc.stdout.readline()
    assert line.startswith("view: "), line + proc.stdout.read()
    return proc, line.split()[1]


def _replay_in_chromium(out: Path, env: dict) -> None:
    """The finished run replayed: 3 robots that move while playing and hold still when paused; commands disabled;
    the page reconnects by itself when its view server comes back."""
    proc, url = _serve_replay(out, env)
    try:
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
            try:
                page = browser.new_page(viewport={"width": 1280, "height": 760})
                page.goto(url)
                robots = lambda: page.evaluate("window.steinswarmView.robots()")  # noqa: E731
                _wait(lambda: len(robots()) == 3 and robots()[0]["x"] is not None, 30, "3 replayed robots")
                assert page.is_visible("#replay") and page.is_disabled('[data-action="stop"][data-robot="all"]')
                page.click("#replay-play")  # pause
                _wait(lambda: page.inner_text("#replay-play") == "play", 5, "paused")
                time.sleep(0.5)  # frames sent before the pause may still arrive
                held = robots()
                time.sleep(0.5)
                assert robots() == held
                page.click("#replay-play")  # play again (from the start, if it had reached the end)
                _wait(lambda: robots() != held, 10, "replayed robots moving")
                port = url.rsplit(":", 1)[1].strip("/")
                proc.send_signal(signal.SIGINT)
                proc.communicate(timeout=15)
                _wait(lambda: "unreachable" in page.inner_text("#link"), 10, "the page noticing its server left")
                proc, _ = _serve_replay(out, env, int(port))
                _wait(lambda: page.inner_text("#link") == "live", 20, "the page reconnected")
            finally:
                browser.close()
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=15)
