"""Robots on a LAN, simulated: three private network namespaces joined by a bridge of veth pairs (10.77.0.0/24),
one `steinswarm agent --sim` per namespace with its own LCM udpm:// bus (ttl=0: it stays in its namespace), finding
each other over mDNS (comm.discover) and crossing paths. A fourth namespace holds the bridge; everything is deleted
at the end. mDNS and multicast never leave these namespaces."""

from __future__ import annotations

import json
import math
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time

import pytest

from agent.config import AgentConfig, CommSettings, config_to_toml
from tests.hwtest_util import REPO_ROOT

DRIVER = str(REPO_ROOT / "tests" / "fleet_netns_driver.py")
N = 3


def _ip(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10)


def _lan_unavailable() -> str | None:
    if shutil.which("ip") is None:
        return "ip (iproute2) not installed: cannot make network namespaces"
    name = f"ssfprobe{os.getpid()}"
    made = _ip("netns", "add", name)
    if made.returncode != 0:
        return f"cannot create a named network namespace (ip netns add): {made.stderr.strip()[:200]}"
    try:
        veth = _ip("-n", name, "link", "add", "p0", "type", "veth", "peer", "name", "p1")
        if veth.returncode != 0:
            return f"cannot create veth pairs: {veth.stderr.strip()[:200]}"
        br = _ip("-n", name, "link", "add", "b0", "type", "bridge")
        if br.returncode != 0:
            return f"cannot create a bridge: {br.stderr.strip()[:200]}"
    finally:
        _ip("netns", "del", name)
    return None


_reason = _lan_unavailable()
pytestmark = [
    pytest.mark.netns,
    pytest.mark.skipif(_reason is not None, reason=_reason or ""),
    pytest.mark.timeout(240),
]


@pytest.fixture
def lan():
    """Namespaces {p}0..{p}2 at 10.77.0.11-13, each with a veth to the bridge in {p}lan; deleted afterwards."""
    p = f"ssf{os.getpid() % 100000}x"
    names = [f"{p}{i}" for i in range(N)]
    hub = f"{p}lan"
    try:
        for ns in [*names, hub]:
            assert _ip("netns", "add", ns).returncode == 0
        steps = [("-n", hub, "link", "add", "br0", "type", "bridge"), ("-n", hub, "link", "set", "br0", "up")]
        for i, ns in enumerate(names):
            steps += [
                ("-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", f"port{i}", "netns", hub),
                ("-n", hub, "link", "set", f"port{i}", "master", "br0"),
                ("-n", hub, "link", "set", f"port{i}", "up"),
                ("-n", ns, "addr", "add", f"10.77.0.{11 + i}/24", "dev", "eth0"),
                ("-n", ns, "link", "set", "eth0", "up"),
                ("-n", ns, "link", "set", "lo", "up"),
                ("-n", ns, "route", "add", "224.0.0.0/4", "dev", "eth0"),  # multicast (mDNS, LCM) on the LAN port
            ]
        for step in steps:
            out = _ip(*step)
            assert out.returncode == 0, f"ip {' '.join(step)}: {out.stderr}"
        yield names
    finally:
        for ns in [*names, hub]:
            _ip("netns", "del", ns)


def _exec(ns: str, *cmd: str, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT))
    return subprocess.Popen(["ip", "netns", "exec", ns, *cmd], env=env, cwd=REPO_ROOT, **kw)


def test_three_robots_on_a_lan_discover_each_other_and_cross(lan, tmp_path):
    token = secrets.token_hex(8)
    procs, logs = [], []
    r = 1.1
    try:
        for i, ns in enumerate(lan):
            a = math.pi / 2 + 2 * math.pi * i / N
            start, goal = (r * math.cos(a), r * math.sin(a)), (-r * math.cos(a), -r * math.sin(a))
            cfg = AgentConfig(
                robot_id=i,
                lcm_url=f"udpm://239.255.76.67:{7667 + i}?ttl=0",
                goal=goal,
                token=token,
                autostart=False,
                bridge_host="0.0.0.0",
                bridge_port=9090,
                comm=CommSettings(discover=True),
            )
            (tmp_path / f"robot{i}.toml").write_text(config_to_toml(cfg))
            log = open(tmp_path / f"robot{i}.log", "w")  # noqa: SIM115 (closed in finally)
            logs.append(log)
            sim = f"--sim={start[0]:.4f},{start[1]:.4f},{math.atan2(goal[1] - start[1], goal[0] - start[0]):.4f}"
            cmd = [sys.executable, "-m", "steinswarm", "agent", "--config", str(tmp_path / f"robot{i}.toml"), sim]
            procs.append(_exec(ns, *cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True))
        run = subprocess.run(
            ["ip", "netns", "exec", lan[0], sys.executable, DRIVER, "run", token, str(N), "40"],
            capture_output=True, text=True, timeout=200, env=dict(os.environ, PYTHONPATH=str(REPO_ROOT)),
        )  # fmt: skip
        agent_logs = "".join((tmp_path / f"robot{i}.log").read_text()[-1500:] for i in range(N))
        assert run.returncode == 0, run.stderr[-3000:] + agent_logs
        out = json.loads(run.stdout.strip().splitlines()[-1])
        why = json.dumps(out["robots"]) + agent_logs

        # `steinswarm bridge discover` lists the three robots at their LAN addresses, and the foreign one as unusable
        listing = {d["id"]: d for d in out["listing"]}
        for i in range(N):
            assert listing[i]["url"] == f"ws://10.77.0.{11 + i}:9090" and listing[i]["auth"] is True
            assert listing[i]["usable"] is True
        assert listing[99]["usable"] is False and listing[99]["version"] == 99
        assert out["ready"], out["before"]
        for i, st in out["before"].items():
            nbs = {nb["id"]: nb["url"] for nb in st["neighbours"]}
            assert nbs == {j: f"ws://10.77.0.{11 + j}:9090" for j in range(N) if j != int(i)}  # found, not configured
            assert {d["id"]: d["usable"] for d in st["discovered"]}[99] is False  # listed, never a neighbour
        for rob in out["robots"]:
            assert rob["reached"] and not rob["collided"], why
        assert "listed but not used: it speaks bridge protocol 99" in (tmp_path / "robot0.log").read_text()
        # `steinswarm view --discover` serves the three robots it found, and says why it left the foreign one out
        view = out["view"]
        assert "3 robot(s)" in view["line"], view
        assert sorted(r["url"] for r in view["scene"]["robots"]) == [f"ws://10.77.0.{11 + i}:9090" for i in range(N)]
        assert "robot 99" in view["stderr"] and "listed but not used" in view["stderr"], view["stderr"]

        # a robot that goes away (SIGTERM: it unannounces) is dropped by the others without a restart
        procs[2].send_signal(signal.SIGTERM)
        procs[2].wait(20)
        left = subprocess.run(
            ["ip", "netns", "exec", lan[0], sys.executable, DRIVER, "gone", token, "ws://10.77.0.11:9090", "2"],
            capture_output=True, text=True, timeout=60, env=dict(os.environ, PYTHONPATH=str(REPO_ROOT)),
        )  # fmt: skip
        assert left.returncode == 0, left.stderr[-2000:]
        log2 = (tmp_path / "robot2.log").read_text()[-2000:]
        assert json.loads(left.stdout.strip().splitlines()[-1])["neighbours"] == [1], log2
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + 10
        for p in procs:
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for log in logs:
            log.close()
