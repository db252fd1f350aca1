"""Multi-process LCM scenarios over real udpm multicast, run by test_hw_netns.py INSIDE a private netns.

Never run this on the host network: it uses udpm. Each scenario starts `steinswarm` processes, observes the
bus, and prints one JSON line of measurements for the test to assert on.

    python tests/netns_lcm_scenarios.py drive UNIT
    python tests/netns_lcm_scenarios.py watchdog UNIT
    python tests/netns_lcm_scenarios.py agent_watchdog UNIT
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import lcm

from hw.mbot_lcm_msgs import pose2D_t, twist2D_t

URL = "udpm://239.255.76.67:7667?ttl=0"


def steinswarm(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "steinswarm", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=dict(os.environ),
    )


def wait_line(proc: subprocess.Popen[str], prefix: str, timeout: float) -> str:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if line.startswith(prefix):
            return line.strip()
    raise RuntimeError(f"no line starting with {prefix!r} from {proc.args}")


def finish(proc: subprocess.Popen[str], timeout: float = 10) -> str:
    """SIGTERM the process if it still runs; its whole output."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate(timeout=timeout)
    return out


def drive(unit: float) -> dict:
    sim = steinswarm("sim", "--lcm", URL, "--id", "3", "--start", "1.0", "2.0", "0.0")
    try:
        wait_line(sim, "sim:", 10 * unit)
        out = subprocess.run(
            [
                sys.executable,
                "-m",
                "steinswarm",
                "drive",
                "--lcm",
                URL,
                "--vx",
                "0.2",
                "--duration",
                str(unit),
            ],
            capture_output=True,
            text=True,
            timeout=20 * unit,
        )
    finally:
        sim_out = finish(sim)
    result = json.loads(out.stdout.strip().splitlines()[-1]) if out.returncode == 0 else {}
    return {"rc": out.returncode, "drive": result, "stderr": out.stderr[-500:], "sim": sim_out[-500:]}


class Bus:
    """Records MBOT_VEL_CMD twists, MBOT_VEL speeds and SLAM_POSE x with their arrival times."""

    def __init__(self) -> None:
        self.lc = lcm.LCM(URL)
        self.cmds: list[tuple[float, tuple[float, float, float]]] = []
        self.vels: list[tuple[float, float]] = []
        self.poses: list[tuple[float, float]] = []
        self.lc.subscribe("MBOT_VEL_CMD", self._cmd)
        self.lc.subscribe("MBOT_VEL", lambda c, d: self.vels.append((time.monotonic(), twist2D_t.decode(d).vx)))
        self.lc.subscribe("SLAM_POSE", lambda c, d: self.poses.append((time.monotonic(), pose2D_t.decode(d).x)))

    def _cmd(self, channel: str, data: bytes) -> None:
        tw = twist2D_t.decode(data)
        self.cmds.append((time.monotonic(), (tw.vx, tw.vy, tw.wz)))

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.lc.handle_timeout(20)

    def after_kill(self, killed_at: float) -> dict:
        zero = [t - killed_at for t, tw in self.cmds if t > killed_at and tw == (0.0, 0.0, 0.0)]
        nonzero = [t - killed_at for t, tw in self.cmds if t > killed_at and tw != (0.0, 0.0, 0.0)]
        stopped = [t - killed_at for t, vx in self.vels if t > killed_at and vx == 0.0]
        return {
            "first_zero_after_kill_s": zero[0] if zero else None,
            "nonzero_commands_after_kill": len(nonzero),
            "first_stopped_after_kill_s": stopped[0] if stopped else None,
        }


def kill_while_driving(unit: float, driver: list[str], moving_speed: float, wait_s: float) -> dict:
    """Start `steinswarm sim` and `steinswarm watchdog`, then the driving process `steinswarm *driver`; once the
    robot moves faster than `moving_speed`, SIGKILL the driver and watch the bus for the watchdog's timeout plus
    a margin. Returns what happened after the kill."""
    timeout = 0.5 * unit
    bus = Bus()
    sim = steinswarm("sim", "--lcm", URL)
    wd = steinswarm("watchdog", "--lcm", URL, "--timeout", str(timeout))
    proc = None
    driver_out = ""
    try:
        wait_line(sim, "sim:", 10 * unit)
        wait_line(wd, "watchdog:", 10 * unit)
        proc = steinswarm(*driver)
        deadline = time.monotonic() + wait_s * unit
        while time.monotonic() < deadline and not (bus.vels and abs(bus.vels[-1][1]) > moving_speed):
            bus.pump(0.05)
        moving_before_kill = bool(bus.vels and abs(bus.vels[-1][1]) > moving_speed)
        bus.pump(0.3 * unit)
        proc.send_signal(signal.SIGKILL)
        killed_at = time.monotonic()
        proc.wait(timeout=5)
        bus.pump(timeout + 1.0 * unit)
    finally:
        if proc is not None:
            if proc.poll() is None:
                proc.kill()
            driver_out = proc.communicate(timeout=10)[0]
        wd_out = finish(wd)
        sim_out = finish(sim)
    late_from = killed_at + timeout + 0.3 * unit
    late_poses = [x for t, x in bus.poses if t > late_from]
    return {
        "agent_rc": proc.returncode if proc is not None else None,
        "moving_before_kill": moving_before_kill,
        **bus.after_kill(killed_at),
        "late_pose_spread_m": (max(late_poses) - min(late_poses)) if late_poses else None,
        "moving_samples_late": sum(1 for t, vx in bus.vels if t > late_from and vx != 0.0),
        "watchdog": wd_out[-500:],
        "sim": sim_out[-300:],
        "agent": driver_out[-1500:],
    }


def watchdog(unit: float) -> dict:
    """`steinswarm drive` (a stand-in agent) SIGKILLed while driving at 0.2 m/s."""
    return kill_while_driving(unit, ["drive", "--lcm", URL, "--vx", "0.2", "--duration", "60"], 0.19, 15)


AGENT_CONFIG = """
robot_id = 7
lcm_url = "udpm://239.255.76.67:7667?ttl=0"
goal = [3.0, 0.0]
autostart = true
[bridge]
host = "127.0.0.1"
port = 0
[planner]
init_iterations = 5
iterations = 1
"""


def agent_watchdog(unit: float) -> dict:
    """The real agent (`steinswarm agent`) drives a `steinswarm sim` robot towards a goal 3 m away, each its own
    process on udpm; the agent is SIGKILLed mid-drive, and `steinswarm watchdog` must zero the latched command."""
    import tempfile

    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write(AGENT_CONFIG)
    try:
        return kill_while_driving(unit, ["agent", "--config", f.name], 0.1, 60)
    finally:
        os.unlink(f.name)


if __name__ == "__main__":
    name, unit = sys.argv[1], float(sys.argv[2])
    scenarios = {"drive": drive, "watchdog": watchdog, "agent_watchdog": agent_watchdog}
    print(json.dumps(scenarios[name](unit)), flush=True)
