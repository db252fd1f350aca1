"""Smoke-test a robot install: one `steinswarm agent` with its simulated MBot drives to a goal and stops.

    python tools/robot_smoke.py [--timeout 300] [--goal 1.0 0.5]

Starts the agent as its own process (`--sim 0,0,0` on `memq://`, bridge on 127.0.0.1, a free port), runs
`steinswarm bridge info` against it, polls its `status` service over the bridge until it reports `arrived`, checks
that the robot then stands still with a zero command, reads the agent process's memory from /proc, stops it with
SIGTERM and prints one JSON line of measurements. Exit status 0 when every check passed, 1 otherwise.

`tools/aarch64-check` runs it inside an emulated arm64 Debian; it also runs as it is on a laptop or a Pi.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CONFIG = """robot_id = 1
lcm_url = "memq://"
goal = [{gx}, {gy}]
autostart = true
[bridge]
host = "127.0.0.1"
port = 0
"""


def memory_kb(pid: int) -> dict[str, int]:
    """VmRSS, VmHWM (peak RSS), RssAnon and RssFile of a process, in kB."""
    fields = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM", "RssAnon", "RssFile"):
            fields[key] = int(value.split()[0])
    return fields


def emulator_share_kb(pid: int) -> dict[str, int] | None:
    """Under qemu-user (an emulated run), the resident kB that belong to the emulator rather than to the emulated
    program: its translated-code buffer (the read-write-execute anonymous mapping), its own heap and its binary.
    None when the process is not emulated. RSS minus these estimates the program's memory on a real board."""
    try:
        exe = os.readlink(f"/proc/{pid}/exe")
    except OSError:
        return None
    if "qemu" not in Path(exe).name:
        return None
    share = {"code_buffer": 0, "heap": 0, "binary": 0}
    kind = None
    for line in Path(f"/proc/{pid}/smaps").read_text().splitlines():
        parts = line.split()
        if "-" in parts[0] and len(parts) >= 5:  # a mapping's header: range perms offset dev inode [path]
            path = parts[5] if len(parts) > 5 else ""
            kind = None
            if path == "[heap]":
                kind = "heap"
            elif path and Path(path).name == Path(exe).name:
                kind = "binary"
            elif not path and parts[1].startswith("rwx"):
                kind = "code_buffer"
        elif parts[0] == "Rss:" and kind is not None:
            share[kind] += int(parts[1])
    return share


async def drive(url: str, timeout: float) -> dict:
    from bridge.client import BridgeClient

    deadline = time.monotonic() + timeout
    async with BridgeClient(url) as client:
        status = await client.call("status", timeout=30)
        while status["mode"] != "arrived" and time.monotonic() < deadline:
            await asyncio.sleep(0.5)
            status = await client.call("status", timeout=30)
        arrived = status["mode"] == "arrived"
        await asyncio.sleep(1.0)
        before = await client.call("status", timeout=30)
        await asyncio.sleep(1.0)
        after = await client.call("status", timeout=30)
    moved = [abs(a - b) for a, b in zip(before["pose"] or [], after["pose"] or [], strict=True)]
    still = bool(moved) and max(moved) < 1e-3
    return {
        "arrived": arrived,
        "distance_to_goal_m": after["distance_to_goal"],
        "stopped": still and all(v == 0.0 for v in after["last_command"]),
        "last_command": after["last_command"],
        "step_ms_median": after["loop"]["step_ms_median"],
        "step_ms_p95": after["loop"]["step_ms_p95"],
        "missed_deadlines": after["loop"]["missed_deadlines"],
        "steps": after["loop"]["steps"],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--timeout", type=float, default=300.0, help="s for the whole run (default 300)")
    parser.add_argument("--goal", type=float, nargs=2, default=(1.0, 0.5), metavar=("X", "Y"))
    args = parser.parse_args()
    started = time.monotonic()
    result: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        config, ready, log_path = Path(tmp, "robot.toml"), Path(tmp, "ready"), Path(tmp, "agent.log")
        config.write_text(CONFIG.format(gx=args.goal[0], gy=args.goal[1]))
        with open(log_path, "w") as log:
            command = ["agent", "--config", str(config), "--sim", "0,0,0", "--ready-file", str(ready)]
            agent = subprocess.Popen(
                [sys.executable, "-m", "steinswarm", *command],
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        try:
            while not ready.exists() and agent.poll() is None and time.monotonic() - started < args.timeout:
                time.sleep(0.1)
            if not ready.exists():
                raise RuntimeError("the agent did not start its bridge")
            result["start_s"] = round(time.monotonic() - started, 1)
            url = f"ws://127.0.0.1:{int(ready.read_text())}"
            info = subprocess.run(
                [sys.executable, "-m", "steinswarm", "bridge", "info", url], capture_output=True, text=True, timeout=120
            )
            result["bridge_info_rc"] = info.returncode
            result["bridge_info"] = info.stdout.strip().splitlines()[:3]
            result["memory_after_warm_up_kb"] = memory_kb(agent.pid)
            if (share := emulator_share_kb(agent.pid)) is not None:
                result["emulator_share_kb"] = share
            remaining = args.timeout - (time.monotonic() - started)
            result.update(asyncio.run(drive(url, remaining)))
            result["memory_after_drive_kb"] = memory_kb(agent.pid)
        except Exception as exc:  # report what happened instead of a traceback; the exit status says it failed
            result["error"] = f"{type(exc).__name__}: {exc}"
        finally:
            if agent.poll() is None:
                agent.send_signal(signal.SIGTERM)
            try:
                result["agent_rc"] = agent.wait(timeout=60)
            except subprocess.TimeoutExpired:
                agent.kill()
                result["agent_rc"] = agent.wait()
            text = log_path.read_text()
            cache = re.search(r"planning kernels (?:loaded|compiled)[^\n]*", text)
            result["kernel_cache"] = cache[0] if cache else None
            result["agent_log_tail"] = text.strip().splitlines()[-5:]
    result["total_s"] = round(time.monotonic() - started, 1)
    ok = (
        "error" not in result
        and result.get("bridge_info_rc") == 0
        and result.get("arrived")
        and result.get("stopped")
        and result.get("agent_rc") == 0
    )
    result["ok"] = bool(ok)
    print(json.dumps(result))
    return 0 if ok else 1


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    raise SystemExit(main())
