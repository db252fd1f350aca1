"""The simulated MBot and world on real memq:// LCM, stepped synchronously (deterministic known answers)."""

from __future__ import annotations

import asyncio
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hw.channels import MBOT_ODOMETRY, MBOT_ODOMETRY_RESET, MBOT_TIMESYNC, MBOT_VEL, MBOT_VEL_CMD, SLAM_POSE
from hw.lcm_adapter import LcmAdapter
from hw.mbot_lcm_msgs import pose2D_t, timestamp_t, twist2D_t
from sim_hw.errors import SimConfigError
from sim_hw.mbot import NoiseConfig, SimConfig, SimMBot
from sim_hw.truth import TruthFeed, truth_samples
from sim_hw.world import Circle, Rect, World
from tests.hwtest_util import UNIT


class Bus:
    """A memq adapter with a recording of what the simulated board publishes."""

    def __init__(self) -> None:
        self.adapter = LcmAdapter("memq://")
        self.msgs: dict[str, list] = {MBOT_ODOMETRY: [], SLAM_POSE: [], MBOT_VEL: [], MBOT_TIMESYNC: []}
        for ch, typ in (
            (MBOT_ODOMETRY, pose2D_t),
            (SLAM_POSE, pose2D_t),
            (MBOT_VEL, twist2D_t),
            (MBOT_TIMESYNC, timestamp_t),
        ):
            self.adapter.subscribe(ch, typ, lambda msg, c: self.msgs[c].append(msg))

    def command(self, vx: float, vy: float = 0.0, wz: float = 0.0) -> None:
        t = twist2D_t()
        t.vx, t.vy, t.wz = vx, vy, wz
        self.adapter.publish(MBOT_VEL_CMD, t)
        self.adapter.drain()

    def step(self, sim: SimMBot, n: int) -> None:
        sim.step(n)
        self.adapter.drain()


@pytest.fixture
def bus():
    b = Bus()
    yield b
    b.adapter.close()


def test_drive_0_2_for_one_second(bus: Bus) -> None:
    """vx = 0.2 m/s for 1 s (25 ticks at 25 Hz) puts odometry, SLAM and the true pose at x = 0.2 m."""
    sim = SimMBot(bus.adapter)
    bus.command(0.2)
    bus.step(sim, 25)
    odo, slam = bus.msgs[MBOT_ODOMETRY][-1], bus.msgs[SLAM_POSE][-1]
    assert (odo.x, odo.y, odo.theta) == pytest.approx((0.2, 0.0, 0.0), abs=1e-6)
    assert (slam.x, slam.y) == pytest.approx((0.2, 0.0), abs=1e-6)
    assert sim.true_pose == pytest.approx((0.2, 0.0, 0.0), abs=1e-6)
    assert bus.msgs[MBOT_VEL][-1].vx == pytest.approx(0.2)


def test_commands_are_latched(bus: Bus) -> None:
    """One command keeps the robot moving for as long as no other arrives; a zero twist stops it."""
    sim = SimMBot(bus.adapter)
    bus.command(0.25, 0.0, 0.0)
    bus.step(sim, 50)  # 2 s, no further commands
    assert sim.true_pose[0] == pytest.approx(0.5)
    bus.command(0.0)
    bus.step(sim, 25)
    assert sim.true_pose[0] == pytest.approx(0.5)


def test_rates_in_simulated_time(bus: Bus) -> None:
    """Over 10 simulated s: odometry and MBOT_VEL at 25 Hz, SLAM at 10 Hz, timesync at 1 Hz."""
    sim = SimMBot(bus.adapter)
    bus.step(sim, 250)
    assert len(bus.msgs[MBOT_ODOMETRY]) == 250 and len(bus.msgs[MBOT_VEL]) == 250
    assert len(bus.msgs[SLAM_POSE]) in (100, 101)
    assert len(bus.msgs[MBOT_TIMESYNC]) in (10, 11)
    dt = np.diff([m.utime for m in bus.msgs[SLAM_POSE]]) * 1e-6
    assert dt.mean() == pytest.approx(0.1, rel=0.02)


def test_omni_and_differential_kinematics() -> None:
    """Omni moves sideways on vy; the differential Classic ignores vy; wz = pi/2 for 1 s turns 90 degrees."""
    for kin, expected_y in (("omni", 0.1), ("differential", 0.0)):
        b = Bus()
        sim = SimMBot(b.adapter, SimConfig(kinematics=kin))
        b.command(0.0, 0.1, 0.0)
        b.step(sim, 25)
        assert sim.true_pose[1] == pytest.approx(expected_y, abs=1e-6)
        b.command(0.0, 0.0, math.pi / 2)
        b.step(sim, 25)
        assert sim.true_pose[2] == pytest.approx(math.pi / 2, abs=1e-5)
        b.adapter.close()


def test_body_velocity_follows_heading(bus: Bus) -> None:
    """Facing +y (theta = pi/2), body vx = 0.2 for 1 s moves the robot 0.2 m along world +y."""
    sim = SimMBot(bus.adapter, start=(1.0, 2.0, math.pi / 2))
    bus.command(0.2)
    bus.step(sim, 25)
    assert sim.true_pose == pytest.approx((1.0, 2.2, math.pi / 2), abs=1e-6)
    slam = bus.msgs[SLAM_POSE][-1]
    assert (slam.x, slam.y) == pytest.approx((1.0, 2.2), abs=1e-6)
    odo = bus.msgs[MBOT_ODOMETRY][-1]  # odometry starts at zero like the board
    assert (odo.x, odo.y) == pytest.approx((0.2, 0.0), abs=1e-6)


def test_odometry_reset(bus: Bus) -> None:
    """MBOT_ODOMETRY_RESET sets the odometry pose; integration continues from there."""
    sim = SimMBot(bus.adapter)
    reset = pose2D_t()
    reset.x, reset.y, reset.theta = 5.0, -1.0, math.pi / 2
    bus.adapter.publish(MBOT_ODOMETRY_RESET, reset)
    bus.command(0.1)
    bus.step(sim, 25)
    odo = bus.msgs[MBOT_ODOMETRY][-1]
    assert (odo.x, odo.y, odo.theta) == pytest.approx((5.0, -0.9, math.pi / 2), abs=1e-5)


def test_non_finite_command_latches_zero(bus: Bus) -> None:
    """A NaN command is rejected and stops the robot instead of being obeyed."""
    sim = SimMBot(bus.adapter)
    bus.command(0.2)
    bus.step(sim, 5)
    bus.command(float("nan"), 0.0, 0.0)
    x = sim.true_pose[0]
    bus.step(sim, 10)
    assert sim.true_pose[0] == x and sim.rejected_commands == 1


def test_command_latency(bus: Bus) -> None:
    """With 0.2 s command latency the robot starts moving 0.2 s after the command arrives."""
    sim = SimMBot(bus.adapter, SimConfig(noise=NoiseConfig(command_latency_s=0.2)))
    bus.command(0.2)
    bus.step(sim, 5)  # 0.2 s: the command takes effect in the tick starting at t = 0.2
    assert sim.true_pose[0] == 0.0
    bus.step(sim, 25)
    assert sim.true_pose[0] == pytest.approx(0.2, abs=1e-6)


def test_slam_latency_reports_past_pose(bus: Bus) -> None:
    """With slam_latency 0.2 s, SLAM_POSE shows where the robot was 0.2 s earlier, stamped with that time."""
    sim = SimMBot(bus.adapter, SimConfig(noise=NoiseConfig(slam_latency_s=0.2)))
    bus.command(0.5)
    bus.step(sim, 50)
    last = bus.msgs[SLAM_POSE][-1]
    assert last.x == pytest.approx(0.5 * (2.0 - 0.2), abs=1e-6)
    assert (bus.msgs[MBOT_ODOMETRY][-1].utime - last.utime) == pytest.approx(200_000, abs=1)


def slam_times(n: int) -> np.ndarray:
    """Simulated instants of the first n SLAM_POSE messages at 10 Hz on a 25 Hz tick: first tick, then due."""
    ticks = np.ceil(np.arange(n) * 0.1 / 0.04 - 1e-6).clip(min=1)  # n
    return ticks * 0.04


def test_noise_is_seeded_and_has_configured_size() -> None:
    """Same seed gives identical runs, another seed differs; SLAM noise std matches the configured 2 cm."""
    noise = NoiseConfig(
        actuation_scale=0.1,
        actuation_additive=0.01,
        odometry_drift=0.02,
        slam_xy_std=0.02,
        slam_theta_std=0.01,
    )

    def run(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        b = Bus()
        sim = SimMBot(b.adapter, SimConfig(seed=seed, noise=noise))
        b.command(0.2, 0.0, 0.1)
        b.step(sim, 250)
        slam = np.array([(m.x, m.y) for m in b.msgs[SLAM_POSE]])  # K 2
        odo = np.array([(m.x, m.y) for m in b.msgs[MBOT_ODOMETRY]])  # K 2
        truth = sim.world.trajectory(0)  # K 4
        b.adapter.close()
        return slam, odo, truth

    s1, o1, t1 = run(3)
    s2, o2, t2 = run(3)
    s3, _, _ = run(4)
    assert np.array_equal(s1, s2) and np.array_equal(o1, o2) and np.array_equal(t1, t2)
    assert not np.array_equal(s1, s3)
    ts = np.array([m_t for m_t in slam_times(len(s1))])  # SLAM instants in simulated time
    truth_xy = np.stack([np.interp(ts, t1[:, 0], t1[:, 1]), np.interp(ts, t1[:, 0], t1[:, 2])], -1)  # K 2
    err = s1 - truth_xy  # K 2
    assert err.std() == pytest.approx(0.02, rel=0.2)
    # Odometry drifted away from the truth; the true path differs from the noise-free one by actuation noise.
    assert np.abs(o1[-1] - (t1[-1, 1:3] - t1[0, 1:3])).max() > 1e-3
    assert t1[-1, 1] != pytest.approx(0.2 * 10, abs=1e-6)


def test_config_validation() -> None:
    """Out-of-range sim settings raise SimConfigError naming the field."""
    with pytest.raises(SimConfigError, match="kinematics"):
        SimConfig(kinematics="tank")
    with pytest.raises(SimConfigError, match="control_hz"):
        SimConfig(control_hz=0)
    with pytest.raises(SimConfigError, match="slam_xy_std"):
        NoiseConfig(slam_xy_std=-1.0)
    with pytest.raises(SimConfigError, match="start pose"):
        World().add_body(0, (0.0, float("nan"), 0.0))


def test_obstacle_signed_distances() -> None:
    """Rect and circle signed distances are exact at inside, edge, face and corner points."""
    r = Rect(0.0, 0.0, 2.0, 1.0)
    pts = np.array([[1.0, 0.5], [3.0, 0.5], [3.0, 2.0], [2.0, 0.5], [1.0, 0.9]])
    assert r.signed_distance(pts) == pytest.approx([-0.5, 1.0, math.sqrt(2.0), 0.0, -0.1])
    c = Circle(1.0, 1.0, 0.5)
    assert c.signed_distance(np.array([[1.0, 1.0], [2.0, 1.0]])) == pytest.approx([-0.5, 0.5])
    with pytest.raises(SimConfigError):
        Rect(1.0, 0.0, 0.0, 1.0)


def test_world_detects_robot_collision_at_the_right_time() -> None:
    """Two robots 1 m apart closing at 0.25 m/s each touch when the gap 1 - 2r closes: t = (1 - 2r) / 0.5."""
    world = World(dt=0.01)
    buses = [Bus(), Bus()]
    a = SimMBot(buses[0].adapter, robot_id=0, start=(0.0, 0.0, 0.0), world=world)
    b = SimMBot(buses[1].adapter, robot_id=1, start=(1.0, 0.0, math.pi), world=world)
    buses[0].command(0.25)
    buses[1].command(0.25)
    world.step(200)
    r = a.config.radius
    contacts = [c for c in world.contacts if c.kind == "robot"]
    assert len(contacts) == 1
    assert contacts[0].t == pytest.approx((1.0 - 2 * r) / 0.5, abs=0.011)
    assert world.summary()["robot_contacts"] == 1
    assert world.min_separation[(0, 1)] < 0
    assert b.true_pose[0] == pytest.approx(0.5, abs=1e-6)  # contacts are recorded, not resolved
    traj = world.trajectory(1)
    assert traj.shape == (201, 4) and traj[-1, 0] == pytest.approx(2.0)
    for bb in buses:
        bb.adapter.close()


def test_a_world_without_recording_keeps_no_trajectory() -> None:
    """`record_every=None` (the agent's in-process simulator, a long soak): only the start pose is kept, while
    stepping and contacts work as before; a bad value is refused naming what is expected."""
    world = World(dt=0.01, record_every=None)
    bus = Bus()
    sim = SimMBot(bus.adapter, robot_id=0, start=(0.0, 0.0, 0.0), world=world)
    bus.command(0.25)
    world.step(200)
    assert world.trajectory(0).shape == (1, 4) and sim.true_pose[0] > 0.3
    bus.adapter.close()
    with pytest.raises(SimConfigError, match="record_every must be an int >= 1 or None"):
        World(record_every=0)


def test_truth_feed_sends_every_tick_in_batches() -> None:
    """`TruthFeed` keeps the true pose of every tick, stamped with the world's utime, and publishes every 5 ticks
    (a robot at 0.25 m/s: x = 0.25 t); `flush` sends the rest; `truth_samples` reads a batch back and refuses
    anything else."""
    world = World(dt=0.04, epoch_utime=1_000_000_000)
    bus = Bus()
    SimMBot(bus.adapter, robot_id=3, start=(0.0, 1.0, 0.0), world=world)
    sent: list[dict] = []
    feed = TruthFeed(world, 3, sent.append)
    bus.command(0.25)
    world.step(12)
    assert [len(m["t"]) for m in sent] == [5, 5]
    samples = [s for m in sent for s in truth_samples(m)]
    t = np.array([s[0] for s in samples]) - 1000.0
    np.testing.assert_allclose(t, 0.04 * np.arange(1, 11), atol=1e-9)
    np.testing.assert_allclose([s[1] for s in samples], 0.25 * t, atol=1e-9)
    assert {s[2] for s in samples} == {1.0}
    feed.flush()
    assert len(sent) == 3 and len(sent[2]["t"]) == 2
    feed.flush()
    assert len(sent) == 3  # nothing kept: nothing sent
    for bad in (
        None,
        {"t": [1.0], "x": [0.0], "y": [0.0]},
        {"t": [1.0], "x": [0.0, 1.0], "y": [0.0], "theta": [0]},
        {"t": [1.0], "x": ["a"], "y": [0.0], "theta": [0.0]},
        {"t": 1.0, "x": 0.0, "y": 0.0, "theta": 0.0},
    ):
        assert truth_samples(bad) is None
    with pytest.raises(SimConfigError, match="robot 9 is not in the world"):
        TruthFeed(world, 9, sent.append)
    with pytest.raises(SimConfigError, match="every must be an int >= 1"):
        TruthFeed(world, 3, sent.append, every=0)
    bus.adapter.close()


def test_world_obstacle_penetration_depth() -> None:
    """Driving into a wall and through a pillar records contact onsets and the deepest penetration exactly."""
    world = World(dt=0.02, obstacles=[Rect(1.0, -1.0, 2.0, 1.0), Circle(0.0, 3.0, 0.2)])
    buses = [Bus(), Bus()]
    sim = SimMBot(buses[0].adapter, world=world, start=(0.0, 0.0, 0.0))
    SimMBot(buses[1].adapter, robot_id=1, world=world, start=(0.0, 2.5, math.pi / 2))
    r = sim.config.radius
    buses[0].command(0.5)
    world.step(20)  # 0.4 s: nobody touches anything yet
    assert world.contacts == []
    buses[1].command(0.5)  # robot 1 heads +y through the pillar from t = 0.4 s
    world.step(80)  # until t = 2 s: robot 0's centre at x = 1.0, overlapping the wall by r
    wall = [c for c in world.contacts if c.robot_id == 0]
    pillar = [c for c in world.contacts if c.robot_id == 1]
    assert len(wall) == 1 and wall[0].kind == "obstacle" and wall[0].other == 0
    assert wall[0].t == pytest.approx((1.0 - r) / 0.5, abs=0.021)  # front reaches x = 1 within one tick
    assert world.max_penetration[(0, 0)] == pytest.approx(r, abs=1e-6)
    assert len(pillar) == 1 and pillar[0].other == 1
    assert pillar[0].t == pytest.approx(0.4 + (0.3 - r) / 0.5, abs=0.021)
    assert world.max_penetration[(1, 1)] == pytest.approx(0.2 + r, abs=1e-6)  # centre passes the pillar's
    assert world.summary()["obstacle_contacts"] == 2
    for bb in buses:
        bb.adapter.close()


async def test_realtime_rates_within_ten_percent() -> None:
    """Run in real time: measured odometry rate 25 Hz and SLAM rate 10 Hz, both within 10 %."""
    adapter = LcmAdapter("memq://", rate_window_s=10.0)
    try:
        odo: list[float] = []
        slam: list[float] = []
        loop = asyncio.get_running_loop()
        adapter.subscribe(MBOT_ODOMETRY, pose2D_t, lambda m, c: odo.append(loop.time()))
        adapter.subscribe(SLAM_POSE, pose2D_t, lambda m, c: slam.append(loop.time()))
        sim = SimMBot(adapter)
        await sim.run(duration=1.5 * UNIT)
        await asyncio.sleep(0.02)
        odo_rate = (len(odo) - 1) / (odo[-1] - odo[0])
        slam_rate = (len(slam) - 1) / (slam[-1] - slam[0])
        assert odo_rate == pytest.approx(25.0, rel=0.1)
        assert slam_rate == pytest.approx(10.0, rel=0.1)
        assert adapter.stats(MBOT_ODOMETRY).rate_hz == pytest.approx(25.0, rel=0.1)
    finally:
        adapter.close()


def test_robot_built_outside_a_loop_obeys_commands_in_real_time() -> None:
    """A SimMBot built synchronously still receives MBOT_VEL_CMD once its world runs on an event loop."""
    adapter = LcmAdapter("memq://")
    try:
        sim = SimMBot(adapter)
        assert not adapter.attached

        async def main() -> None:
            t = twist2D_t()
            t.vx = 0.5
            adapter.publish(MBOT_VEL_CMD, t)
            await sim.run(duration=0.4 * UNIT)

        asyncio.run(main())
        assert sim.commands_received == 1 and sim.true_pose[0] > 0.1 * UNIT
    finally:
        adapter.close()


def test_the_sim_cli_writes_its_true_trajectory_when_asked(tmp_path):
    """`steinswarm sim --trajectory-out CSV` keeps and writes the true trajectory (t, x, y, theta) at its rate;
    without the flag it keeps none."""
    out = tmp_path / "truth.csv"
    cmd = [sys.executable, "-m", "steinswarm", "sim", "--lcm", "memq://", "--duration", "0.4", "--status-every", "0"]
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([*cmd, "--trajectory-out", str(out)], cwd=root, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    rows = np.loadtxt(out, delimiter=",", skiprows=1)
    assert out.read_text().startswith("t,x,y,theta") and rows.shape[1] == 4 and len(rows) >= 5
    assert np.all(np.diff(rows[:, 0]) == pytest.approx(1 / 25))
