"""The swarm's cores on simulated time (`agent.ideal`): the crossing planned with ideal links, the same run from
the same seed, and summaries delivered at the rates the bridge would deliver them."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from agent.config import CommSettings, TrackerSettings
from agent.ideal import Boards, IdealSwarm, Timing, run_ideal
from agent.scene import circle_scene

T20 = TrackerSettings(rate_hz=20.0)  # the tests that count ticks: 5 to a control step


def test_the_crossing_with_ideal_links_reaches_every_goal_apart_and_repeats() -> None:
    """Three robots crossing the room's centre: all at their goals within 10 s, never closer than 0.4 m (the
    collision factor keeps them 0.5 m apart); a second run of the same seed is the same run."""
    scene = circle_scene(3)
    r = run_ideal(scene, seed=0, timeout=20.0)
    assert r["all_reached"] and r["pairs_in_contact"] == [] and r["closest"] > 0.4, r
    assert all(t < 10.0 for t in r["time_to_goal"]), r
    again = run_ideal(scene, seed=0, timeout=20.0)
    assert {k: v for k, v in again.items() if k != "step_ms"} == {k: v for k, v in r.items() if k != "step_ms"}


def test_summaries_reach_a_far_robot_once_per_far_period() -> None:
    """With a comm radius no robot is within, every summary is a far one: after the start and five control
    steps of 0.25 s (t = 0 ... 1.0) each link has received 2 (t = 0 and t = 1.0, far_period 1 s); with the
    robots in each other's neighbourhoods, one per step besides the start's (6)."""
    scene = circle_scene(3)
    for radius, want in ((0.01, 2), (3.0, 6)):
        swarm = IdealSwarm(scene, comm=replace(CommSettings(), radius=radius, far_period=1.0), tracker=T20)
        swarm.start()
        for _ in range(5):
            swarm.step()
        got = {ln.received for core in swarm.cores for ln in core.links}
        assert got == {want}, (radius, got)
        assert swarm.now == 1.25


def test_with_phases_each_robot_steps_at_its_own_tick_and_delivery_waits_for_latency() -> None:
    """`phases`: robot i takes its control steps at the ticks k with k = phase[i] (mod ticks per step), so its
    plan's t0 is such a tick's time, and the phases drawn for 8 robots differ. `latency`: a summary reaches
    the others that many ticks after it was made: one whole step (5 ticks) of latency holds each step's summaries
    back to the next step, against none."""
    scene = circle_scene(8)
    swarm = IdealSwarm(scene, seed=3, tracker=T20, timing=Timing(phases=True))
    swarm.start()
    swarm.step()
    swarm.step()
    assert len(set(swarm.phase.tolist())) > 1, swarm.phase
    for core, phase in zip(swarm.cores, swarm.phase.tolist(), strict=True):
        assert round(core.t0 * swarm.rate) == swarm.ticks + phase, (core.t0, phase)
    for latency, want in ((0, 2), (5, 1)):
        swarm = IdealSwarm(circle_scene(3), tracker=T20, timing=Timing(latency=latency))
        swarm.start()
        swarm.step()
        assert {ln.received for core in swarm.cores for ln in core.links} == {want}, latency
    # `resubscribe`: a robot joins a neighbourhood at the first control step (t = 0), but its sender throttles
    # it (as far: the start's summary was the far one) until the change has reached it 2 ticks later: the step at
    # t = 0 delivers nothing new, the one at 0.25 s does
    for resubscribe, want in ((0, 3), (2, 2)):
        swarm = IdealSwarm(circle_scene(3), tracker=T20, timing=Timing(resubscribe=resubscribe))
        swarm.start()
        swarm.step()
        swarm.step()
        assert {ln.received for core in swarm.cores for ln in core.links} == {want}, resubscribe
    with pytest.raises(ValueError, match="latency and resubscribe"):
        Timing(latency=-1)


def test_a_stalled_robot_coasts_through_a_short_stall_stands_in_a_long_one_and_steps_when_it_wakes() -> None:
    """`stall`: a robot whose process stalls gets no command and takes no control step. In a stall of at most
    `coast` ticks it drives on its latched command (the in-process world catches up), in a longer one it stands
    (the world drops the ticks). A control step that came due meanwhile is taken at the first tick after."""
    rate = 20.0
    for length, coasting in ((3, True), (6, False)):
        swarm = IdealSwarm(circle_scene(3), tracker=T20)
        swarm.start()
        swarm.step()
        swarm.step()  # under way: ticks 0-9
        v, pos0, steps = swarm._latched.copy(), swarm.pos.copy(), [c.steps for c in swarm.cores]
        assert np.abs(v).max() > 0.1 and swarm.last_stall(0) is None
        swarm.stall = (1.0, length)  # every robot stalls at tick 10, and again whenever a stall ends
        _, out = swarm.step()  # ticks 10-14
        expect = pos0 + (np.arange(1, 6)[:, None, None] * v / rate if coasting else 0.0)
        np.testing.assert_allclose(out, np.broadcast_to(expect, out.shape), atol=1e-12)
        assert [c.steps for c in swarm.cores] == steps and swarm.stalls == (6 if coasting else 3)
        # the last stall began at tick 13 (3 ticks) or 10 (6 ticks); the swarm stands at tick 15
        assert swarm.last_stall(0) == pytest.approx((0.1, 0.15) if coasting else (0.25, 0.3))
    swarm.stall = (0.0, 0)  # the stall of ticks 10-15 covers the control step due at tick 15: taken at 16
    swarm.step()
    assert [c.steps for c in swarm.cores] == [s + 1 for s in steps]
    assert {round(c.t0 * rate) for c in swarm.cores} == {16}


def test_at_10_hz_a_control_step_runs_at_the_first_tick_at_or_after_it_is_due() -> None:
    """Tracker ticks 0.1 s apart and control steps due every 0.25 s: the steps run at the grid's ticks 0, 3, 5, 8,
    10 (0.3 s and 0.2 s apart in turn, as an agent's planner loop on its timers' grid does), each robot one
    control step per 0.25 s on average; with phases, each robot from its own tick."""
    for phases in (False, True):
        swarm = IdealSwarm(circle_scene(3), seed=1, tracker=TrackerSettings(rate_hz=10.0), timing=Timing(phases=phases))
        assert swarm.rate == 10.0 and swarm.ticks == 3
        swarm.start()
        first = [c.steps for c in swarm.cores]
        for call in range(4):  # ticks 3 call ... 3 call + 2
            swarm.step()
            last_tick = 3 * call + 2
            for core, before, phase in zip(swarm.cores, first, swarm.phase.tolist(), strict=True):
                ticks = [math.ceil((phase / 10 + 0.25 * k) * 10 - 1e-9) for k in range(6)]
                ran = [t for t in ticks if t <= last_tick]
                assert core.steps - before == len(ran) and round(core.t0 * 10) == ran[-1], (call, phase, ran)
        assert phases or ticks == [0, 3, 5, 8, 10, 13]
        assert not phases or len(set(swarm.phase.tolist())) > 1


def _drive(board: Boards, v: np.ndarray, ticks: int, rate: float = 20.0) -> tuple[np.ndarray, np.ndarray]:
    """Tracker ticks 0..ticks-1 commanding `v` `(1, 2)`: the true positions and the poses seen, `(ticks, 2)` each."""
    truth, seen = [], []
    for k in range(ticks):
        t = k / rate
        seen.append(board.poses(t)[0])
        truth.append(board.truth(v, t)[0])
        board.advance(v, t, np.array([-math.inf]))
    return np.array(truth), np.array(seen)


def test_a_board_moves_by_its_latched_command_and_its_pose_is_seen_as_the_agent_sees_it():
    """A simulated MBot (25 Hz world) commanded 0.5 m/s from a standing start: at every tracker tick it is exactly
    where 0.5 m/s took it (a command acts from the world tick before it). Its agent sees its start until the first
    sample arrives, then the pose carried forward by the measured velocity: exact without the grid (at any SLAM
    rate), and short by 0.5 m/s x the time from the sample's world tick to the grid point it ran at with the grid
    (under 50 ms: under 2.5 cm, more than 0 on most ticks). Without extrapolation the pose is a SLAM sample, at
    most a SLAM period and a world tick old (0.14 s)."""
    v, rate, ticks = np.array([[0.5, 0.0]]), 20.0, 40
    t = np.arange(ticks) / rate
    for slam, grid, extrapolation in ((0.0, False, 0.3), (10.0, False, 0.3), (10.0, True, 0.3), (10.0, False, 0.0)):
        board = Boards(np.zeros((1, 2)), Timing(board_hz=25.0, slam_hz=slam, grid=grid), rate, extrapolation, _rng())
        truth, seen = _drive(board, v, ticks)
        np.testing.assert_allclose(truth[:, 0], 0.5 * t, atol=1e-12)
        np.testing.assert_array_equal(truth[:, 1], 0.0)
        np.testing.assert_array_equal(seen[0], 0.0)
        settled = seen[4:, 0]  # every case has had a sample by 0.2 s
        if extrapolation == 0:
            lag = 0.5 * t[4:] - settled
            assert lag.min() > 0 and lag.max() <= 0.5 * (0.1 + 0.04) + 1e-12, lag
        elif not grid:
            np.testing.assert_allclose(settled, 0.5 * t[4:], atol=1e-12)
        else:
            lag = 0.5 * t[4:] - settled
            assert lag.min() >= -1e-12 and lag.max() < 0.025 and (lag > 1e-6).mean() > 0.5, lag
    # a new command at a tracker tick: the robot moves by it from its world's last tick on
    board = Boards(np.zeros((1, 2)), Timing(board_hz=25.0), rate, 0.3, _rng())
    _drive(board, v, 10)
    before, last = board.wpos.copy(), board.last[0]
    stop = np.zeros((1, 2))
    np.testing.assert_allclose(board.truth(stop, 0.5), before, atol=1e-12)
    assert 0.5 - 0.04 < last <= 0.5
    with pytest.raises(ValueError, match="need a board"):
        Timing(slam_hz=10.0)


def _rng() -> np.random.Generator:
    """The boards' world phases."""
    return np.random.default_rng(5)
