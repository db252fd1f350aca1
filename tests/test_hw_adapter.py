"""The asyncio LCM adapter on real memq:// LCM: delivery from the event loop, bad input, stats, recording."""

from __future__ import annotations

import asyncio
import subprocess

import lcm
import pytest
from tests.hwtest_util import UNIT

from hw.errors import AdapterClosed, ConfigError
from hw.lcm_adapter import LcmAdapter
from hw.mbot_lcm_msgs import pose2D_t, twist2D_t
from hw.record import LcmRecorder
from hw.regen_types import LcmGenMissing, find_lcm_tool


def pose(x: float, utime: int = 0) -> pose2D_t:
    p = pose2D_t()
    p.utime, p.x = utime, x
    return p


async def test_typed_subscribe_delivers_from_event_loop() -> None:
    """Messages published on memq reach a typed callback through loop.add_reader, without drain()."""
    with LcmAdapter("memq://") as adapter:
        got: list[tuple[float, str]] = []
        adapter.subscribe("SLAM_POSE", pose2D_t, lambda msg, ch: got.append((msg.x, ch)))
        assert adapter.attached
        for k in range(5):
            adapter.publish("SLAM_POSE", pose(float(k)))
        for _ in range(50):
            if len(got) == 5:
                break
            await asyncio.sleep(0.01 * UNIT)
        assert got == [(float(k), "SLAM_POSE") for k in range(5)]


def test_undecodable_messages_are_counted_and_skipped() -> None:
    """Wrong-type and truncated payloads are skipped and counted; good messages around them still arrive."""
    with LcmAdapter("memq://") as adapter:
        got: list[float] = []
        adapter.subscribe("SLAM_POSE", pose2D_t, lambda msg, ch: got.append(msg.x))
        adapter.publish("SLAM_POSE", pose(1.0))
        adapter.publish("SLAM_POSE", twist2D_t())  # another type on the channel
        adapter.publish("SLAM_POSE", pose(2.0).encode()[:10])  # truncated
        adapter.publish("SLAM_POSE", b"")
        adapter.publish("SLAM_POSE", pose(3.0))
        assert adapter.drain() == 5
        assert got == [1.0, 3.0]
        stats = adapter.stats("SLAM_POSE")
        assert (stats.received, stats.undecodable, stats.published) == (5, 3, 5)


def test_callback_errors_do_not_stop_delivery() -> None:
    """A callback that raises is counted; it and other subscribers keep receiving later messages."""
    with LcmAdapter("memq://") as adapter:
        seen: list[float] = []
        other: list[float] = []

        def flaky(msg: pose2D_t, ch: str) -> None:
            seen.append(msg.x)
            if msg.x == 1.0:
                raise RuntimeError("boom")

        adapter.subscribe("P", pose2D_t, flaky)
        adapter.subscribe("P", pose2D_t, lambda msg, ch: other.append(msg.x))
        for x in (0.0, 1.0, 2.0):
            adapter.publish("P", pose(x))
        adapter.drain()
        assert seen == [0.0, 1.0, 2.0] and other == [0.0, 1.0, 2.0]
        assert adapter.stats("P").callback_errors == 1


def test_rate_and_age_statistics() -> None:
    """Receive rate over the window, time since last message and utime age follow the clock."""
    now = [100.0]
    with LcmAdapter("memq://", rate_window_s=1.0, clock=lambda: now[0]) as adapter:
        adapter.subscribe("P", pose2D_t, lambda msg, ch: None)
        for _ in range(11):  # 11 messages 0.05 s apart: 20 Hz
            adapter.publish("P", pose(0.0, utime=1))
            adapter.drain()
            now[0] += 0.05
        stats = adapter.stats("P")
        assert stats.rate_hz == pytest.approx(20.0)
        assert stats.since_last_s == pytest.approx(0.05)
        assert stats.msg_age_s > 1e9  # utime 1 us after the epoch is decades old
        now[0] += 5.0  # nothing for longer than the window
        assert adapter.stats("P").rate_hz == 0.0
        assert adapter.stats("never").since_last_s == float("inf")


def test_shared_adapter_per_url_and_isolated_memq_buses() -> None:
    """shared(url) hands out one instance per URL; distinct memq URLs are distinct buses."""
    a1 = LcmAdapter.shared("memq://robot-1")
    a1b = LcmAdapter.shared("memq://robot-1")
    a2 = LcmAdapter.shared("memq://robot-2")
    try:
        assert a1 is a1b and a1 is not a2
        got: list[float] = []
        a2.subscribe("P", pose2D_t, lambda msg, ch: got.append(msg.x))
        a1.publish("P", pose(1.0))
        a1.drain()
        a2.drain()
        assert got == []
    finally:
        a1.close()
        assert not a1.closed  # one reference left
        a1b.close()
        a2.close()
    assert a1.closed and a2.closed


def test_bad_arguments_raise_clear_errors() -> None:
    """Bad URL, bad payload, bad type and use after close raise hw errors naming the problem."""
    with pytest.raises(ConfigError, match="provider"):
        LcmAdapter("not-a-url")
    with pytest.raises(ConfigError, match="cannot open"):
        LcmAdapter("bogus://x")
    adapter = LcmAdapter("memq://")
    with pytest.raises(ConfigError, match="lcm message or bytes"):
        adapter.publish("P", 3.5)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="lcm-gen message class"):
        adapter.subscribe("P", int, lambda m, c: None)
    adapter.close()
    with pytest.raises(AdapterClosed):
        adapter.publish("P", b"x")


def test_unsubscribe_stops_delivery() -> None:
    """After unsubscribe a callback sees no more messages."""
    with LcmAdapter("memq://") as adapter:
        got: list[float] = []
        sub = adapter.subscribe("P", pose2D_t, lambda msg, ch: got.append(msg.x))
        adapter.publish("P", pose(1.0))
        adapter.drain()
        sub.unsubscribe()
        adapter.publish("P", pose(2.0))
        adapter.drain()
        assert got == [1.0]


def test_recorder_writes_a_log_lcm_logplayer_plays(tmp_path) -> None:
    """A recorded memq run is a valid LCM log: EventLog reads it, lcm-logplayer replays it byte for byte."""
    path = tmp_path / "run.lcmlog"
    with LcmAdapter("memq://") as adapter:
        recorder = LcmRecorder(adapter, path)
        sent = []
        for k in range(20):
            msg = pose(k * 0.1, utime=k)
            adapter.publish("SLAM_POSE", msg)
            adapter.publish("MBOT_VEL_CMD", twist2D_t())
            sent += [("SLAM_POSE", msg.encode()), ("MBOT_VEL_CMD", twist2D_t().encode())]
        adapter.drain()
        recorder.close()
        assert recorder.events == 40
    with pytest.raises(ConfigError, match="exists"):
        LcmRecorder(LcmAdapter("memq://"), path)
    assert [(e.channel, e.data) for e in lcm.EventLog(str(path), "r")] == sent
    decoded = [pose2D_t.decode(e.data).x for e in lcm.EventLog(str(path), "r") if e.channel == "SLAM_POSE"]
    assert decoded == pytest.approx([k * 0.1 for k in range(20)])

    # lcm-logplayer can publish onto any provider: play into a file:// log and compare (no network).
    try:
        player = find_lcm_tool("lcm-logplayer")
    except LcmGenMissing as exc:
        pytest.skip(str(exc))
    replay = tmp_path / "replay.lcmlog"
    subprocess.run(
        [player, "-s", "100", "-l", f"file://{replay}?mode=w", str(path)], check=True, timeout=30 * UNIT
    )
    assert [(e.channel, e.data) for e in lcm.EventLog(str(replay), "r")] == sent


def test_hw_and_sim_hw_import_without_torch() -> None:
    """hw and sim_hw (and their CLIs) load without importing torch, so a laptop or Pi needs none for them."""
    import os
    import sys

    from tests.hwtest_util import REPO_ROOT

    code = (
        "import sys, hw.robot, hw.watchdog, hw.record, hw.cli, sim_hw.mbot, sim_hw.world, sim_hw.cli; "
        "print('torch' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ, PYTHONPATH=str(REPO_ROOT)),
        check=True,
    )
    assert out.stdout.strip() == "False"
