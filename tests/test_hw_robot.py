"""The robot interface against a real-time simulated MBot on memq://: driving, frames, limits, deadman."""

from __future__ import annotations

import asyncio
import contextlib
import math

import pytest

from hw.channels import MBOT_VEL, MBOT_VEL_CMD, SLAM_POSE, STEINSWARM_HEARTBEAT
from hw.errors import CommandError, ConfigError, PoseTimeout
from hw.kinematics import ZERO_TWIST
from hw.lcm_adapter import LcmAdapter
from hw.mbot_lcm_msgs import pose2D_t, timestamp_t, twist2D_t
from hw.robot import DEADMAN_MAX_SLEEP, MBotInterface, RobotConfig
from hw.watchdog import WatchdogCore, run_watchdog
from sim_hw.mbot import SimConfig, SimMBot
from sim_hw.world import World
from tests.hwtest_util import UNIT


class Rig:
    """A memq bus with a real-time simulated MBot and a log of every MBOT_VEL_CMD (arrival time, twist)."""

    def __init__(self, start=(0.0, 0.0, 0.0), kinematics: str = "omni") -> None:
        self.adapter = LcmAdapter("memq://")
        self.sim = SimMBot(self.adapter, SimConfig(kinematics=kinematics), start=start)
        self.loop = asyncio.get_running_loop()
        self.commands: list[tuple[float, tuple[float, float, float]]] = []
        self.adapter.subscribe(
            MBOT_VEL_CMD, twist2D_t, lambda m, c: self.commands.append((self.loop.time(), (m.vx, m.vy, m.wz)))
        )
        self.stop_sim = asyncio.Event()
        self.task = asyncio.create_task(self.sim.run(stop=self.stop_sim))

    async def close(self) -> None:
        self.stop_sim.set()
        await self.task
        self.adapter.close()


@pytest.fixture
async def rig():
    r = Rig()
    yield r
    await r.close()


async def drive_for(robot: MBotInterface, seconds: float, fn, rate: float = 10.0) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + seconds
    while loop.time() < end:
        fn()
        await asyncio.sleep(min(1.0 / rate, max(0.0, end - loop.time())))


async def test_drive_0_2_for_one_second_reads_0_2(rig: Rig) -> None:
    """vx = 0.2 m/s for 1 s through the interface: SLAM pose and odometry read about 0.2 m."""
    async with MBotInterface(rig.adapter) as robot:
        start = await robot.wait_for_pose(timeout=2 * UNIT)
        await drive_for(robot, 1.0 * UNIT, lambda: robot.drive(0.2, 0.0, 0.0))
        robot.stop()
        await asyncio.sleep(0.25 * UNIT)
        end = robot.pose()
        assert end is not None and robot.pose_age < 0.2 * UNIT
        assert end.x - start.x == pytest.approx(0.2 * UNIT, abs=0.03)
        assert end.y == pytest.approx(0.0, abs=1e-6)
        assert rig.sim.odometry[0] == pytest.approx(end.x, abs=1e-5)
        assert rig.commands[-1][1] == (0.0, 0.0, 0.0)


async def test_drive_world_at_several_headings() -> None:
    """Omni robots at headings 0, pi/2, 2.5, -2 driven at world velocity (0.2, 0.1) all move by it * t."""
    world = World()
    headings = [0.0, math.pi / 2, 2.5, -2.0]
    adapters = [LcmAdapter(f"memq://robot-{k}") for k in range(len(headings))]
    sims = [
        SimMBot(a, robot_id=k, start=(k, 0.0, th), world=world)
        for k, (a, th) in enumerate(zip(adapters, headings, strict=True))
    ]
    stop = asyncio.Event()
    task = asyncio.create_task(world.run(stop=stop))
    robots = [await MBotInterface(a).start() for a in adapters]
    try:
        starts = [await r.wait_for_pose(timeout=2 * UNIT) for r in robots]
        seconds = 0.6 * UNIT

        def command_all() -> None:
            for r in robots:
                r.drive_world(0.2, 0.1)

        await drive_for(robots[0], seconds, command_all)
        for r in robots:
            r.stop()
        await asyncio.sleep(0.25 * UNIT)
        for r, s, sim, th in zip(robots, starts, sims, headings, strict=True):
            p = r.pose()
            assert (p.x - s.x) / (p.y - s.y) == pytest.approx(2.0, rel=0.05)  # direction (2, 1) in the world
            assert p.x - s.x == pytest.approx(0.2 * seconds, abs=0.03)
            assert p.theta == pytest.approx(th, abs=1e-5)
            assert sim.true_pose[0] - s.x == pytest.approx(p.x - s.x, abs=1e-6)
    finally:
        for r in robots:
            await r.close()
        stop.set()
        await task
        for a in adapters:
            a.close()


async def test_differential_drive_world_turns_then_drives() -> None:
    """A Classic facing +y told to go world +x turns towards +x and moves along it, never commanding vy."""
    rig = Rig(start=(0.0, 0.0, math.pi / 2), kinematics="differential")
    cfg = RobotConfig(kinematics="differential", heading_gain=3.0)
    try:
        async with MBotInterface(rig.adapter, cfg) as robot:
            await robot.wait_for_pose(timeout=2 * UNIT)
            await drive_for(robot, 1.5 * UNIT, lambda: robot.drive_world(0.2, 0.0), rate=25.0)
            robot.stop()
            await asyncio.sleep(0.2 * UNIT)
            p = robot.pose()
            assert abs(p.theta) < 0.15
            assert p.x > 0.1 * UNIT
            assert p.y < 0.12  # it turned mostly on the spot before driving off
            assert all(vy == 0.0 for _, (_, vy, _) in rig.commands)
    finally:
        await rig.close()


async def test_velocity_limits(rig: Rig) -> None:
    """Commands above the limits are scaled along their direction and clipped in wz, on the wire too."""
    cfg = RobotConfig(max_linear=0.5, max_angular=1.0)
    async with MBotInterface(rig.adapter, cfg) as robot:
        await robot.wait_for_pose(timeout=2 * UNIT)
        sent = robot.drive(3.0, 4.0, -9.0)
        assert sent == pytest.approx((0.3, 0.4, -1.0))
        await asyncio.sleep(0.05 * UNIT)
        assert any(tw == pytest.approx((0.3, 0.4, -1.0)) for _, tw in rig.commands)
        assert all(math.hypot(vx, vy) <= 0.5 + 1e-6 and abs(wz) <= 1.0 + 1e-6 for _, (vx, vy, wz) in rig.commands)


async def test_stale_pose_zeroes_within_configured_time(rig: Rig) -> None:
    """When poses stop (sim frozen), the deadman sends a zero twist within stale_pose_s of the last pose."""
    stale = 0.3 * UNIT
    cfg = RobotConfig(stale_pose_s=stale, command_timeout_s=None)
    async with MBotInterface(rig.adapter, cfg) as robot:
        await robot.wait_for_pose(timeout=2 * UNIT)
        robot.drive(0.2)
        await asyncio.sleep(0.2 * UNIT)
        assert robot.last_command != ZERO_TWIST  # still driving: poses are fresh, no command timeout
        rig.stop_sim.set()  # SLAM dies: no more poses
        await rig.task
        last_pose = robot.pose().received
        await asyncio.sleep(stale + 0.2 * UNIT)
        zeros = [t for t, tw in rig.commands if tw == (0.0, 0.0, 0.0) and t > last_pose]
        assert zeros, "no zero twist after the pose went stale"
        delay = zeros[0] - last_pose
        assert stale <= delay <= stale + 0.1 * UNIT
        assert robot.stop_reason == "stale pose"
        assert robot.drive(0.2) == ZERO_TWIST  # a stale pose refuses to drive
        await asyncio.sleep(0.05 * UNIT)
        assert rig.commands[-1][1] == (0.0, 0.0, 0.0)


async def test_command_timeout_zeroes_when_caller_goes_quiet(rig: Rig) -> None:
    """A moving robot whose caller stops sending commands is zeroed after command_timeout_s."""
    timeout = 0.25 * UNIT
    async with MBotInterface(rig.adapter, RobotConfig(command_timeout_s=timeout)) as robot:
        await robot.wait_for_pose(timeout=2 * UNIT)
        robot.drive(0.2)
        sent_at = asyncio.get_running_loop().time()
        await asyncio.sleep(timeout + 0.2 * UNIT)
        zeros = [t for t, tw in rig.commands if tw == (0.0, 0.0, 0.0) and t > sent_at]
        assert zeros and timeout <= zeros[0] - sent_at <= timeout + 0.1 * UNIT
        assert robot.stop_reason == "command timeout"
        await asyncio.sleep(0.2 * UNIT)
        assert rig.sim.latched == ZERO_TWIST


async def test_exception_and_cancellation_send_zero(rig: Rig) -> None:
    """Leaving the async-with by an exception or by cancellation publishes a zero twist last."""
    robot = MBotInterface(rig.adapter)
    with pytest.raises(RuntimeError, match="planner crashed"):
        async with robot:
            await robot.wait_for_pose(timeout=2 * UNIT)
            robot.drive(0.2)
            raise RuntimeError("planner crashed")
    await asyncio.sleep(0.05 * UNIT)
    assert rig.commands[-1][1] == (0.0, 0.0, 0.0) and robot.stop_reason == "exception"

    robot2 = MBotInterface(rig.adapter)
    driving = asyncio.Event()

    async def agent() -> None:
        async with robot2:
            await robot2.wait_for_pose(timeout=2 * UNIT)
            robot2.drive(0.3)
            driving.set()
            await asyncio.sleep(60)

    task = asyncio.create_task(agent())
    await driving.wait()
    await asyncio.sleep(0.05 * UNIT)
    assert rig.commands[-1][1] == pytest.approx((0.3, 0.0, 0.0))
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task
    await asyncio.sleep(0.05 * UNIT)
    assert rig.commands[-1][1] == (0.0, 0.0, 0.0) and robot2.stop_reason == "cancelled"
    await asyncio.sleep(0.1 * UNIT)
    assert rig.sim.latched == ZERO_TWIST


async def test_bad_commands_raise_and_stop(rig: Rig) -> None:
    """NaN or non-numeric velocities raise CommandError after sending a zero twist."""
    async with MBotInterface(rig.adapter) as robot:
        await robot.wait_for_pose(timeout=2 * UNIT)
        robot.drive(0.2)
        with pytest.raises(CommandError, match="finite"):
            robot.drive(float("nan"), 0.0, 0.0)
        assert robot.last_command == ZERO_TWIST
        robot.drive(0.2)
        with pytest.raises(CommandError, match="three numbers"):
            robot.drive("fast")  # type: ignore[arg-type]
        with pytest.raises(CommandError, match="world velocity"):
            robot.drive_world(float("inf"), 0.0)
        assert robot.last_command == ZERO_TWIST
    with pytest.raises(ConfigError, match="kinematics"):
        RobotConfig(kinematics="legs")
    with pytest.raises(ConfigError, match="stale_pose_s"):
        RobotConfig(stale_pose_s=-1.0)


async def test_wait_for_pose_times_out_without_slam() -> None:
    """With nothing publishing poses, wait_for_pose raises PoseTimeout naming the channel."""
    with LcmAdapter("memq://") as adapter:
        async with MBotInterface(adapter) as robot:
            with pytest.raises(PoseTimeout, match="SLAM_POSE"):
                await robot.wait_for_pose(timeout=0.1 * UNIT)
            assert robot.drive(0.2) == ZERO_TWIST  # no pose: refuses to move


async def test_heartbeat_rate() -> None:
    """The interface publishes timestamp_t heartbeats at heartbeat_hz."""
    with LcmAdapter("memq://") as adapter:
        beats: list[float] = []
        loop = asyncio.get_running_loop()
        adapter.subscribe(STEINSWARM_HEARTBEAT, timestamp_t, lambda m, c: beats.append(loop.time()))
        async with MBotInterface(adapter, RobotConfig(heartbeat_hz=20.0)):
            await asyncio.sleep(0.6 * UNIT)
        rate = (len(beats) - 1) / (beats[-1] - beats[0])
        assert rate == pytest.approx(20.0, rel=0.1)


def test_watchdog_core_transitions() -> None:
    """The watchdog arms on the first beat, trips once after the timeout with N zeros, and re-arms."""
    core = WatchdogCore(timeout_s=0.5, zero_repeats=2)
    assert [core.poll(t) for t in (0.0, 10.0)] == [False, False]  # never armed: never fights teleop
    core.heartbeat(10.0)
    assert core.poll(10.4) is False
    assert [core.poll(10.6), core.poll(10.65), core.poll(10.7), core.poll(20.0)] == [True, True, False, False]
    core.heartbeat(21.0)
    assert core.poll(21.6) is True and core.trips == 2
    with pytest.raises(ConfigError):
        WatchdogCore(timeout_s=0.0)


async def test_watchdog_zeroes_after_heartbeats_stop() -> None:
    """In-process: heartbeats then silence: the watchdog publishes zero twists within timeout + one poll."""
    timeout = 0.3 * UNIT
    with LcmAdapter("memq://") as adapter:
        loop = asyncio.get_running_loop()
        zeros: list[float] = []
        adapter.subscribe(
            MBOT_VEL_CMD,
            twist2D_t,
            lambda m, c: zeros.append(loop.time()) if (m.vx, m.vy, m.wz) == (0, 0, 0) else None,
        )
        stop = asyncio.Event()
        wd = asyncio.create_task(run_watchdog(adapter, timeout_s=timeout, stop=stop))
        beat = timestamp_t()
        for _ in range(5):
            adapter.publish(STEINSWARM_HEARTBEAT, beat)
            last_beat = loop.time()
            await asyncio.sleep(0.05 * UNIT)
        assert zeros == []
        await asyncio.sleep(timeout + 0.3 * UNIT)
        stop.set()
        core = await wd
        assert core.trips == 1 and len(zeros) == core.zero_repeats
        assert timeout <= zeros[0] - last_beat <= timeout + 0.1 * UNIT


async def test_diagnostics_report_pose_rate_and_stop_reason(rig: Rig) -> None:
    """diagnostics() reports the SLAM pose rate (10 Hz), a fresh pose age and the last stop reason."""
    async with MBotInterface(rig.adapter) as robot:
        await robot.wait_for_pose(timeout=2 * UNIT)
        await asyncio.sleep(0.6 * UNIT)
        robot.stop()
        d = robot.diagnostics()
        assert d["pose_channel"] == "SLAM_POSE" and d["stop_reason"] == "stop"
        assert d["pose_rate_hz"] == pytest.approx(10.0, rel=0.15)
        assert d["pose_age_s"] < 0.2 * UNIT
        assert d["channels"]["SLAM_POSE"]["received"] >= 5


async def test_deadman_sleeps_until_a_command_or_pose_could_go_stale() -> None:
    """The deadman looks again when a moving robot's command or pose would go stale (known answers on a fake
    clock), never sooner than deadman_period_s, and at most DEADMAN_MAX_SLEEP while the robot stands."""
    now = [100.0]
    adapter = LcmAdapter("memq://")
    cfg = RobotConfig(stale_pose_s=0.5, command_timeout_s=0.3, deadman_period_s=0.02)
    try:
        robot = await MBotInterface(adapter, cfg, clock=lambda: now[0]).start()  # no await below: its tasks wait
        assert robot.deadman_delay() == DEADMAN_MAX_SLEEP  # standing: nothing can go stale
        pose = pose2D_t()
        pose.utime = 1
        adapter.publish(SLAM_POSE, pose)
        assert adapter.drain() == 1 and robot.pose_age == 0.0
        robot.drive(0.2)
        assert robot.last_command != ZERO_TWIST
        assert robot.deadman_delay() == DEADMAN_MAX_SLEEP  # both deadlines farther than that
        now[0] += 0.25
        assert robot.deadman_delay() == pytest.approx(0.05)  # the command times out first (0.3 s)
        robot.drive(0.2)  # a new command: now the pose (0.5 s) goes stale first
        assert robot.deadman_delay() == pytest.approx(DEADMAN_MAX_SLEEP)
        now[0] += 0.2
        assert robot.deadman_delay() == pytest.approx(0.05)
        now[0] += 0.049
        assert robot.deadman_delay() == 0.02  # never sooner than deadman_period_s
        now[0] += 0.01
        assert robot.check_deadman() == "stale pose" and robot.deadman_delay() == DEADMAN_MAX_SLEEP
        await robot.close()
    finally:
        adapter.close()


async def test_pose_now_carries_the_pose_forward_by_the_measured_velocity() -> None:
    """SLAM_POSE at heading pi/2 and MBOT_VEL (0.4, 0.1, 0.5) in the body frame: 0.1 s after it arrived the robot
    is 0.1 s x the world velocity (-0.1, 0.4) farther and has turned 0.05 rad; never more than
    pose_extrapolation_s (0.3 s) ahead; with extrapolation off, the pose as it came (known answers, fake clock)."""
    now = [50.0]
    for limit in (0.3, 0.0):
        adapter = LcmAdapter("memq://")
        try:
            robot = await MBotInterface(adapter, RobotConfig(pose_extrapolation_s=limit), clock=lambda: now[0]).start()
            pose = pose2D_t()
            pose.utime, pose.x, pose.y, pose.theta = 1, 1.0, 2.0, math.pi / 2
            adapter.publish(SLAM_POSE, pose)
            adapter.drain()
            assert robot.pose_now() == robot.pose()  # no measured velocity yet
            vel = twist2D_t()
            vel.vx, vel.vy, vel.wz = 0.4, 0.1, 0.5
            adapter.publish(MBOT_VEL, vel)
            adapter.drain()
            now[0] += 0.1
            p = robot.pose_now()
            if limit == 0.0:
                assert p == robot.pose()
            else:
                assert (p.x, p.y, p.theta) == pytest.approx((1.0 - 0.01, 2.0 + 0.04, math.pi / 2 + 0.05))
                now[0] += 1.0  # 1.1 s old: carried forward 0.3 s at most
                p = robot.pose_now()
                assert (p.x, p.y) == pytest.approx((1.0 - 0.03, 2.0 + 0.12))
            await robot.close()
        finally:
            adapter.close()


def test_pose_extrapolation_is_checked() -> None:
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ConfigError, match="pose_extrapolation_s"):
            RobotConfig(pose_extrapolation_s=bad)
