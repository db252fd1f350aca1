"""MBot LCM channels exposed as bridge topics, over real in-process LCM (memq://) and real loopback sockets.

The message types are generated here with lcm-gen from the MBot field layouts, so this test does not depend on
`hw/`; `bridge serve --lcm` uses `hw.mbot_lcm_msgs` by default.
"""

from __future__ import annotations

import asyncio
import importlib
import shutil
import subprocess
import sys

import lcm
import numpy as np
import pytest

from bridge.client import BridgeClient, RequestRefused
from bridge.lcm_topics import LcmTopics, lcm_to_dict
from bridge.server import BridgeServer
from tests.bridge_helpers import UNIT

pytestmark = pytest.mark.timeout(60)

MBOT_TYPES = """
package mbot_lcm_msgs;
struct twist2D_t { int64_t utime; float vx; float vy; float wz; }
struct pose2D_t { int64_t utime; float x; float y; float theta; }
struct mbot_motor_vel_t { int64_t utime; float velocity[3]; }
"""


@pytest.fixture(scope="module")
def msgs(tmp_path_factory):
    lcm_gen = shutil.which("lcm-gen") or str(__import__("pathlib").Path(sys.executable).parent / "lcm-gen")
    out = tmp_path_factory.mktemp("lcmtypes")
    (out / "mbot.lcm").write_text(MBOT_TYPES)
    subprocess.run([lcm_gen, "-p", "--ppath", str(out), str(out / "mbot.lcm")], check=True)
    sys.path.insert(0, str(out))
    try:
        yield importlib.import_module("mbot_lcm_msgs")
    finally:
        sys.path.remove(str(out))
        for name in [m for m in sys.modules if m.startswith("mbot_lcm_msgs")]:
            del sys.modules[name]


CHANNELS = {
    "MBOT_VEL_CMD": ("twist2D_t", True),
    "MBOT_ODOMETRY": ("pose2D_t", False),
    "MBOT_MOTOR_VEL": ("mbot_motor_vel_t", False),
    "LIDAR": ("lidar_t", False),  # not generated here: skipped with a warning
}


async def wait_for(predicate, timeout=20 * UNIT):
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout
    while not predicate():
        if loop.time() > end:
            raise TimeoutError("condition not reached")
        await asyncio.sleep(UNIT / 10)


def test_lcm_to_dict_turns_arrays_into_numpy(msgs):
    """Fixed arrays of an LCM message become numpy arrays of the LCM element type."""
    m = msgs.mbot_motor_vel_t()
    m.utime, m.velocity = 5, [1.0, 2.0, 3.0]
    d = lcm_to_dict(msgs.mbot_motor_vel_t.decode(m.encode()))
    assert d["utime"] == 5 and d["velocity"].dtype == np.float32
    np.testing.assert_array_equal(d["velocity"], [1, 2, 3])


async def test_lcm_channels_as_topics(msgs):
    """LCM odometry reaches subscribers decoded; velocity commands reach LCM; bad commands never do."""
    lc = lcm.LCM("memq://")
    commands: list = []
    lc.subscribe("MBOT_VEL_CMD", lambda ch, data: commands.append(msgs.twist2D_t.decode(data)))
    server = BridgeServer("127.0.0.1", 0, token="k", public_read=True)
    topics = LcmTopics(server, lc, msgs, channels=CHANNELS, cmd_timeout=6 * UNIT)
    assert set(topics.channels) == {"MBOT_VEL_CMD", "MBOT_ODOMETRY", "MBOT_MOTOR_VEL"}
    topics.attach()
    async with server, BridgeClient(server.url) as reader, BridgeClient(server.url, token="k") as driver:
        listing = await reader.call("list")
        types = {t["name"]: (t["type"], t["writable"]) for t in listing["topics"]}
        assert types["MBOT_ODOMETRY"] == ("mbot_lcm_msgs/pose2D_t", False)
        assert types["MBOT_VEL_CMD"] == ("mbot_lcm_msgs/twist2D_t", True)

        sub = await reader.subscribe("MBOT_ODOMETRY")
        pose = msgs.pose2D_t()
        pose.utime, pose.x, pose.y, pose.theta = 123, 1.5, -0.5, 0.25
        lc.publish("MBOT_ODOMETRY", pose.encode())
        assert await sub.get(timeout=20 * UNIT) == {"utime": 123, "x": 1.5, "y": -0.5, "theta": 0.25}

        with pytest.raises(RequestRefused, match="not authenticated"):
            await reader.publish("MBOT_VEL_CMD", {"vx": 0.1, "vy": 0.0, "wz": 0.0})
        with pytest.raises(RequestRefused, match="wz is nan"):
            await driver.publish("MBOT_VEL_CMD", {"vx": 0.0, "vy": 0.0, "wz": float("nan")})
        with pytest.raises(RequestRefused, match="missing field 'wz'"):
            await driver.publish("MBOT_VEL_CMD", {"vx": 0.0, "vy": 0.0})
        await asyncio.sleep(UNIT)
        assert commands == []

        await driver.publish("MBOT_VEL_CMD", {"vx": 0.2, "vy": 0.0, "wz": 0.5, "utime": 77})
        await wait_for(lambda: len(commands) == 1)
        assert (commands[0].utime, commands[0].vx, commands[0].wz) == (77, pytest.approx(0.2), 0.5)
        # Commands stop: the deadman sends a zero twist after cmd_timeout (the board would drive on).
        await wait_for(lambda: len(commands) == 2, timeout=40 * UNIT)
        assert (commands[1].vx, commands[1].vy, commands[1].wz) == (0.0, 0.0, 0.0)

        # Too fast: published at the limit (not refused: the robot must not drive on with its previous command),
        # and the publisher is told what was clamped.
        note = await driver.publish("MBOT_VEL_CMD", {"vx": 3.0, "vy": -2.0, "wz": 9.0})
        assert note == (
            "msg for MBOT_VEL_CMD: vx 3 m/s clamped to 1 m/s (the limit); vy -2 m/s clamped to -1 m/s (the limit); "
            "wz 9 rad/s clamped to 5 rad/s (the limit)"
        )
        await wait_for(lambda: len(commands) == 3)
        assert (commands[2].vx, commands[2].vy, commands[2].wz) == (1.0, -1.0, 5.0)
        assert await driver.publish("MBOT_VEL_CMD", {"vx": 0.1, "vy": 0.0, "wz": 0.0}) is None  # within: plain ok
        await wait_for(lambda: len(commands) == 4)
        topics.close()  # shutdown while moving: zero twist at once
        assert len(commands) == 4  # not handled any more on the loop: read what LCM queued
        lc.handle_timeout(int(20 * UNIT * 1000))
        assert commands[4].vx == 0.0
