"""The agent's pure core (agent/core.py) driven with chosen times and poses: no bridge, no LCM, no event loop."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from agent import summary as sm
from agent.config import AgentConfig, CommSettings, Neighbour, PlannerSettings, TrackerSettings
from agent.core import JOIN_TIMEOUT, AgentCore, Link
from agent.errors import AgentError
from agent.metrics import ROBOT_RADIUS

N, T, DT = 8, 5, 0.25


def make_core(**comm) -> AgentCore:
    cfg = AgentConfig(
        robot_id=0,
        goal=(1.0, 0.0),
        neighbours=(Neighbour(1, "ws://127.0.0.1:1"), Neighbour(2, "ws://127.0.0.1:2")),
        planner=PlannerSettings(particles=N, horizon=T, dt=DT, init_iterations=2, iterations=1),
        comm=CommSettings(**comm),
        tracker=TrackerSettings(goal_tolerance=0.1, max_accel=0.0),  # the tracker's commands as they are
    )
    return AgentCore(cfg)


def summary_msg(
    robot: int,
    t0: float,
    at: tuple[float, float],
    seq: int = 1,
    ids=(0,),
    held=(),
    stalled: bool = False,
    chosen=(),
) -> dict:
    """An encoded summary of a neighbour whose particles all sit still at `at` (holding `held` as standing; saying
    it is `stalled`; having chosen `chosen` as its neighbourhood)."""
    pos = np.zeros((N, T + 1, 2), np.float32) + np.asarray(at, np.float32)
    s = sm.BeliefSummary(
        robot,
        seq,
        t0,
        DT,
        pos,
        np.zeros(N, np.float32),
        np.zeros((len(ids), N), np.float32),
        np.array(ids),
        frozenset(held),
        stalled,
        frozenset(chosen),
    )
    return sm.encode(s)


def test_mode_follows_goal_enable_plan_and_arrival():
    """stopped / no goal / initializing / running / arrived, and a new goal clears the arrival."""
    core = AgentCore(AgentConfig(robot_id=0, autostart=False, planner=PlannerSettings(particles=N, horizon=T)))
    assert core.mode == "stopped"
    core.resume()
    assert core.mode == "no goal"
    with pytest.raises(AgentError, match="without a goal"):
        core.initialize(0.0, (0.0, 0.0))
    core.set_goal(0.05, 0.0)
    assert core.mode == "initializing"
    core.initialize(0.0, (0.0, 0.0))
    core.iterate(0.0, (0.0, 0.0))
    core.finish_step(1.0, 0.1, (0.0, 0.0))  # 5 cm from the goal: within the 0.1 m tolerance
    assert core.mode == "arrived" and core.arrived_at == 0.1
    core.finish_step(1.0, 0.2, (-0.1, 0.0))  # 0.15 m: between tolerance and twice it, still arrived
    assert core.mode == "arrived" and core.arrived_at == 0.1
    core.finish_step(1.0, 0.3, (-0.2, 0.0))  # 0.25 m: left
    assert core.mode == "running"
    core.finish_step(1.0, 0.4, (0.0, 0.0))
    core.set_goal(2.0, 0.0)
    assert core.mode == "running" and core.arrived_at is None
    core.stop()
    assert core.mode == "stopped"


def test_accept_keeps_the_newest_valid_summary_and_counts_bad_ones():
    """A bad message or a wrong robot id is counted with its reason; an older summary does not replace a newer."""
    core = make_core()
    link = core.links[0]
    assert not core.accept(link, "garbage", 5.0) and link.invalid == 1
    assert not core.accept(link, summary_msg(2, 1.0, (0, 0)), 5.0) and "claims robot id 2" in link.last_error
    assert core.accept(link, summary_msg(1, 2.0, (0, 0), seq=4), 5.0)
    assert link.received == 1 and link.received_at == 5.0 and link.latest.seq == 4
    assert not core.accept(link, summary_msg(1, 1.5, (0, 0), seq=5), 6.0)  # older first state
    assert link.latest.seq == 4 and link.invalid == 2 and link.received == 1


def test_neighbour_selection_staleness_radius_and_nearest():
    """Age counts from the neighbour's first state in our clock; stale ones are absent or predicted; the comm
    radius and max_neighbours keep the nearest."""
    core = make_core(max_summary_age=1.0, radius=3.0, stale_policy="absent")
    a, b = core.links
    core.accept(a, summary_msg(1, 10.0, (2.0, 0.0)), 10.0)
    core.accept(b, summary_msg(2, 10.0, (1.0, 0.0)), 10.0)
    assert core.select_neighbours(10.5, (0.0, 0.0))[0] == []  # no neighbourhood yet
    assert core.update_neighbourhood(10.5, (0.0, 0.0)) == ([1, 2], [])
    sums, _, stale = core.select_neighbours(10.5, (0.0, 0.0))
    assert [s.robot_id for s in sums] == [2, 1] and stale == [False, False]  # nearest first
    assert core.update_neighbourhood(10.5, (4.5, 0.0)) == ([], [])  # robot 2 is 3.5 m away: within the hysteresis
    assert core.update_neighbourhood(10.5, (4.8, 0.0)) == ([], [2])  # 3.8 m: it left
    assert [s.robot_id for s in core.select_neighbours(10.5, (4.8, 0.0))[0]] == [1]
    assert core.near == {1} and (b.joined, b.left, a.joined, a.left) == (1, 1, 1, 0)
    assert core.update_neighbourhood(10.5, (3.4, 0.0)) == ([2], [])  # 2.4 m: back in
    assert core.update_neighbourhood(10.5, (0.0, 0.0)) == ([], [])
    assert core.select_neighbours(11.2, (0.0, 0.0))[0] == []  # 1.2 s old: stale, absent
    a.offset = 0.5  # the neighbour's clock runs 0.5 s ahead: its t0 = 10.0 is 9.5 in ours
    b.offset = -0.5
    sums, offsets, _ = core.select_neighbours(10.8, (0.0, 0.0))
    assert [s.robot_id for s in sums] == [2] and offsets == [-0.5] and b.used and not a.used

    core = make_core(max_summary_age=1.0, stale_policy="predict", max_neighbours=1)
    a, b = core.links
    core.accept(a, summary_msg(1, 10.0, (2.0, 0.0)), 10.0)
    core.accept(b, summary_msg(2, 10.0, (1.0, 0.0)), 10.0)
    core.update_neighbourhood(11.2, (0.0, 0.0))
    sums, _, stale = core.select_neighbours(11.2, (0.0, 0.0))
    assert [s.robot_id for s in sums] == [2] and stale == [True]  # predicted, and only the nearest
    core.update_neighbourhood(10.0 + 3 * 1.0 + DT * T + 0.01, (0.0, 0.0))  # too old to predict: no member
    assert core.near == set() and core.select_neighbours(10.0 + 3 * 1.0 + DT * T + 0.01, (0.0, 0.0))[0] == []


def test_control_step_shifts_by_the_elapsed_steps():
    """The warm start shifts by round(elapsed / dt) steps, at most the horizon, and restarts the time grid."""
    core = make_core()
    core.initialize(100.0, (0.0, 0.0))
    u = core.state.controls.copy()
    assert core.control_step(100.6, (0.1, 0.0)) == 2  # 0.6 s = 2.4 dt
    assert core.t0 == 100.6
    np.testing.assert_array_equal(core.state.controls[..., : 2 * (T - 2)], u[..., 4:])
    assert core.state.start.tolist() == [[pytest.approx(0.1), 0.0]]
    assert core.control_step(110.0, (0.1, 0.0)) == T
    assert core.control_step(109.0, (0.1, 0.0)) == 0  # a clock step backwards shifts nothing


def test_iterate_uses_the_selected_neighbours_and_publishes_their_ids():
    """Each iteration returns a new summary (seq + 1) whose log_in rows are the neighbours planned with."""
    core = make_core()
    core.initialize(10.0, (0.0, 0.0))
    first = core.iterate(10.0, (0.0, 0.0))
    assert first.seq == 1 and first.neighbour_ids.tolist() == [] and first.log_in.shape == (0, N)
    core.accept(core.links[1], summary_msg(2, 10.0, (0.3, 0.0)), 10.0)  # within the collision radius
    assert core.iterate(10.1, (0.0, 0.0)).neighbour_ids.tolist() == []  # not in the neighbourhood until ...
    core.update_neighbourhood(10.1, (0.0, 0.0))  # ... the next control step's update
    s = core.iterate(10.1, (0.0, 0.0))
    assert s.seq == 3 and s.neighbour_ids.tolist() == [2] and s.log_in.shape == (1, N)
    assert (s.log_in < 0).any()  # the neighbour is close: its message is not flat
    assert s.positions.shape == (N, T + 1, 2) and core.iterations == 3


def test_finish_step_counts_missed_deadlines_and_updates_the_plan():
    """A step longer than dt is a missed deadline; the plan is the planner's estimate at the state's t0."""
    core = make_core()
    core.initialize(3.0, (0.0, 0.0))
    core.iterate(3.0, (0.0, 0.0))
    core.finish_step(DT * 1000 - 1, 3.2, (0.0, 0.0))
    core.finish_step(DT * 1000 + 1, 3.4, (0.0, 0.0))
    assert core.steps == 2 and core.missed_deadlines == 1 and list(core.step_ms) == [249.0, 251.0]
    plan, t0 = core.plan
    np.testing.assert_array_equal(plan, core.planner.trajectory(core.state)[0])
    assert t0 == 3.0
    st = core.status(3.5, (0.0, 0.0))
    assert st["loop"]["missed_deadlines"] == 1 and st["distance_to_goal"] == 1.0 and st["initialized"]


@pytest.mark.parametrize("shed_after", [0.5, 0.0])
def test_a_slow_step_makes_the_next_one_run_one_iteration(shed_after):
    """After a step longer than `planner.shed_after` x dt (125 ms at 0.5) the next runs 1 SVBP iteration, then
    `planner.iterations` again once a step is quick; with 0 never."""
    cfg = AgentConfig(
        robot_id=0,
        goal=(1.0, 0.0),
        planner=PlannerSettings(particles=N, horizon=T, dt=DT, init_iterations=2, iterations=3, shed_after=shed_after),
    )
    core = AgentCore(cfg)
    core.initialize(0.0, (0.0, 0.0))
    assert core.step_iterations() == 3  # no step yet
    taken = []
    for ms in (20.0, 124.0, 126.0, 300.0, 30.0):
        core.finish_step(ms, 0.0, (0.0, 0.0))
        taken.append(core.step_iterations())
    if shed_after:
        assert taken == [3, 3, 1, 1, 3] and core.shed_steps == 2
    else:
        assert taken == [3, 3, 3, 3, 3] and core.shed_steps == 0
    assert core.status(0.0, (0.0, 0.0))["loop"]["shed_steps"] == core.shed_steps


def test_command_tracks_the_plan_or_stands_still():
    """No command when stopped or without a plan; otherwise the tracker's velocity, within the speed limit."""
    core = make_core(require_neighbours=False)
    assert core.command(0.0, (0.0, 0.0)) is None  # no plan yet
    core.initialize(0.0, (0.0, 0.0))
    plan = np.stack([np.linspace(0, 0.5, T + 1), np.zeros(T + 1)], -1)  # 0.4 m/s along x
    core.plan = (plan, 0.0)
    v = core.command(0.0, (0.0, 0.0))
    np.testing.assert_allclose(v, [0.4, 0.0], atol=1e-9)  # on the plan: the feed-forward velocity
    v = core.command(0.0, (0.0, -1.0))  # 1 m off: feedback, clamped to max_speed
    assert np.linalg.norm(v) == pytest.approx(core.config.max_speed)
    core.stop()
    assert core.command(0.0, (0.0, 0.0)) is None
    assert core.command(0.0, None) is None


def test_the_guard_keeps_the_tracker_from_closing_on_a_robot_ahead():
    """A plan at 0.4 m/s along x and a neighbour standing 0.3 m ahead on it (its fresh summary): the command
    closes on it at (0.3 - 0.25) / 0.5 = 0.1 m/s instead of 0.44, and the tick is counted; with the neighbour
    to the side, or with guard_clearance 0, the command is the tracker's."""
    tracked = [0.4 + 2.0 * 0.02, 0.0]  # at t = 0.05 the reference is 0.02 m ahead: feedback gain 2
    for clearance, at, expect in (
        (0.25, (0.3, 0.0), [0.1, 0.0]),
        (0.25, (0.0, 1.0), tracked),
        (0.0, (0.3, 0.0), tracked),
    ):
        core = make_core(require_neighbours=False)
        core = AgentCore(replace(core.config, tracker=replace(core.config.tracker, guard_clearance=clearance)))
        core.initialize(0.0, (0.0, 0.0))
        core.accept(core.links[0], summary_msg(1, 0.0, at), 0.0)
        core.update_neighbourhood(0.0, (0.0, 0.0))
        core.plan = (np.stack([np.linspace(0, 0.5, T + 1), np.zeros(T + 1)], -1), 0.0)
        np.testing.assert_allclose(core.command(0.05, (0.0, 0.0)), expect, atol=1e-6)  # float32 summary
        assert core.status(0.05, (0.0, 0.0))["loop"]["guarded"] == (expect == [0.1, 0.0])


def test_the_guard_brakes_for_where_a_neighbour_will_drive_its_plan_not_its_particles_mean():
    """The plan and neighbour of the test above, with the neighbour's summary carrying the trajectory it tracks
    (`plan`) away from its particles: with the particles to the side and the plan 0.3 m ahead the guard brakes
    (0.1 m/s), with the particles ahead and the plan to the side it does not."""
    tracked = [0.4 + 2.0 * 0.02, 0.0]
    for particles, plan, expect in (((0.0, 1.0), (0.3, 0.0), [0.1, 0.0]), ((0.3, 0.0), (0.0, 1.0), tracked)):
        core = make_core(require_neighbours=False)
        core.initialize(0.0, (0.0, 0.0))
        msg = summary_msg(1, 0.0, particles)
        msg["plan"] = np.zeros((T + 1, 2), np.float32) + np.asarray(plan, np.float32)
        assert core.accept(core.links[0], msg, 0.0)
        core.update_neighbourhood(0.0, (0.0, 0.0))
        assert core.links[0].distance == pytest.approx(math.hypot(*plan), abs=1e-6)
        core.plan = (np.stack([np.linspace(0, 0.5, T + 1), np.zeros(T + 1)], -1), 0.0)
        np.testing.assert_allclose(core.command(0.05, (0.0, 0.0)), expect, atol=1e-6)


def test_the_guard_brakes_for_where_a_late_neighbour_may_stand():
    """A neighbourhood robot's summary from t0 = 0 plans it away along x from 0.3 m at 0.4 m/s. At 0.55 s the
    summary is late (more than `LATE_SUMMARY` steps old: its process may have stalled, its robot standing short
    of the plan), so the guard also brakes for the states its plan passed since it began, (0.4, 0), (0.5, 0) and
    (0.6, 0): the command closes on the nearest at (0.4 - 0.25) / 0.5 = 0.3 m/s. By its plan alone (0.54 m ahead
    at 0.6 s) the command is the tracker's 0.44 m/s, as it is for the same summary from a robot outside the
    neighbourhood (whose throttled summaries are old by design), and when this robot has heard nobody since
    (robot 2, far away, is not heard at 0.5 s): a robot cut off from all the others brakes for no trails."""
    path = np.stack([0.3 + 0.1 * np.arange(T + 1), np.zeros(T + 1)], -1)  # T+1 2
    pos = np.broadcast_to(path, (N, T + 1, 2)).astype(np.float32)
    zeros = np.zeros(N, np.float32)
    msg = sm.encode(sm.BeliefSummary(1, 1, 0.0, DT, pos, zeros, zeros[None], np.array([0])))
    tracked = [0.4 + 2.0 * 0.02, 0.0]
    for radius, heard, expect in ((3.0, True, [0.3, 0.0]), (0.1, True, tracked), (3.0, False, tracked)):
        core = make_core(require_neighbours=False, radius=radius)
        core = AgentCore(replace(core.config, tracker=replace(core.config.tracker, guard_clearance=0.25)))
        core.initialize(0.0, (0.0, 0.0))
        core.accept(core.links[0], msg, 0.0)
        core.update_neighbourhood(0.3, (0.0, 0.0))  # in time: it joins (or not)
        assert core.links[0].near == (radius == 3.0)
        if heard:
            core.accept(core.links[1], summary_msg(2, 0.5, (0.0, 5.0)), 0.5)
        core.update_neighbourhood(0.55, (0.0, 0.0))
        still = {tuple(np.round(p, 3)) for p in core._others.still.tolist()}
        assert ({(0.4, 0.0), (0.5, 0.0), (0.6, 0.0)} <= still) == (expect == [0.3, 0.0]), still
        core.plan = (np.stack([np.linspace(0, 0.5, T + 1), np.zeros(T + 1)], -1), 0.55)
        np.testing.assert_allclose(core.command(0.6, (0.0, 0.0)), expect, atol=1e-6)


def test_the_command_changes_at_most_at_max_accel_and_stops_at_once():
    """tracker.max_accel 1 m/s^2, ticks 0.05 s apart: from standing, a plan at 0.4 m/s along x gives 0.05, 0.1,
    0.15 m/s ... (the tick after a long pause counts as two ticks at most); a stopped robot starts from rest
    again; a stop is not ramped."""
    core = make_core(require_neighbours=False)
    tracker = replace(core.config.tracker, max_accel=1.0, gain=0.0, rate_hz=20.0)
    core = AgentCore(replace(core.config, tracker=tracker))
    core.initialize(0.0, (0.0, 0.0))
    core.plan = (np.stack([np.linspace(0, 0.5, T + 1), np.zeros(T + 1)], -1), 0.0)
    speeds = [float(core.command(0.05 * k, (0.02 * k, 0.0))[0]) for k in range(1, 5)]
    assert speeds == pytest.approx([0.1, 0.15, 0.2, 0.25])  # the first: 2 ticks' worth after "never"
    assert core.command(0.6, (0.1, 0.0))[0] == pytest.approx(0.35)  # 0.4 s later: two ticks' worth
    core.enabled = False
    assert core.command(0.65, (0.1, 0.0)) is None
    core.enabled = True
    assert core.command(0.7, (0.1, 0.0))[0] == pytest.approx(0.05)


def test_clock_offset_keeps_the_lowest_rtt_sample():
    """Of the last 8 clock samples the one with the lowest round trip sets offset and rtt."""
    link = Link(1, "ws://x")
    for rtt, off in ((0.05, 1.0), (0.01, 2.0), (0.03, 3.0)):
        link.add_clock_sample(rtt, off)
    assert (link.rtt, link.offset) == (0.01, 2.0)
    for _ in range(8):
        link.add_clock_sample(0.02, 4.0)  # the 0.01 sample falls out of the window
    assert (link.rtt, link.offset) == (0.02, 4.0)


def test_command_stats_known_answers():
    """RMS acceleration and jerk of the commands: a constant-acceleration ramp has its acceleration and no jerk; a
    command that alternates has the jerk of its finite differences; standing still counts nothing."""
    from agent.core import CommandStats

    ramp = CommandStats(0.05)
    for k in range(21):
        ramp.add(np.array([0.3 * 0.05 * k, 0.0]))  # 0.3 m/s^2
    rep = ramp.report()
    assert rep["command_accel_rms"] == pytest.approx(0.3) and rep["command_jerk_rms"] == pytest.approx(0.0, abs=1e-9)
    flip = CommandStats(0.05)
    for k in range(10):
        flip.add(np.array([0.1 * (k % 2), 0.0]))  # 0 / 0.1 m/s every tick
    rep = flip.report()
    assert rep["command_accel_rms"] == pytest.approx(2.0) and rep["command_jerk_rms"] == pytest.approx(80.0)
    still = CommandStats(0.05)
    for _ in range(5):
        still.add(np.zeros(2))
    assert still.report() == {"command_accel_rms": None, "command_jerk_rms": None}


def test_neighbourhood_distance_is_the_closest_approach_over_the_horizon():
    """A robot 2.5 m away heading straight for us is near (it comes within 1 m over the horizon); one 1.2 m away
    driving alongside at our speed is not (radius 1 m); with no plan of ours yet, our position is held."""
    core = make_core(radius=1.0, hysteresis=0.0)
    a, b = core.links
    k = np.arange(T + 1, dtype=np.float32)[:, None]  # T+1 1
    towards = np.array([2.5, 0.0], np.float32) + k * np.array([-0.4, 0.0], np.float32)  # 2.5 m -> 0.5 m
    alongside = np.array([0.0, 1.2], np.float32) + k * np.array([0.1, 0.0], np.float32)
    for link, path in ((a, towards), (b, alongside)):
        msg = summary_msg(link.id, 10.0, (0.0, 0.0))
        msg["positions"] = np.broadcast_to(path, (N, T + 1, 2)).copy()
        assert core.accept(link, msg, 10.0)
    assert core.update_neighbourhood(10.0, (0.0, 0.0)) == ([1], [])  # our position held: robot 2 stays 1.2 m off
    assert a.distance == pytest.approx(0.5) and b.distance == pytest.approx(1.2)
    ours = np.zeros((T + 1, 2)) + k * np.array([0.1, 0.0])  # our plan: alongside robot 2, away from robot 1
    core.plan = (ours, 10.0)
    core.update_neighbourhood(10.0, (0.0, 0.0))
    assert b.distance == pytest.approx(1.2) and a.distance == pytest.approx(np.hypot(*(towards[-1] - ours[-1])))


def test_goal_checks_known_answers():
    """check_goal: inside the arena by at least the robot's radius, not within a radius of a rectangle or circle,
    finite; a config whose own goal breaks them is refused at start."""
    from agent.config import ObstacleSpec
    from agent.errors import AgentError

    obstacles = (
        ObstacleSpec("rectangle", (1.0, 0.0), size=(0.4, 0.4)),
        ObstacleSpec("circle", (-1.0, 0.0), radius=0.2),
    )
    core = AgentCore(AgentConfig(robot_id=0, arena=(-1.5, 1.5, -1.5, 1.5), obstacles=obstacles))
    for ok in [(0.0, 0.0), (1.39, 1.39), (1.0, 0.31), (1.31, 0.0), (-1.0, 0.31), (0.0, -1.39)]:
        core.check_goal(*ok)
    for bad, why in [
        ((1.41, 0.0), "outside the arena"),
        ((0.0, -1.45), "outside the arena"),
        ((1.0, 0.29), "rectangle at"),  # 0.09 m from the box's face
        ((1.0, 0.0), "rectangle at"),  # inside it
        ((1.22, 0.22), "rectangle at"),  # 0.028 m from its corner
        ((-1.0, 0.29), "circle at"),
        ((float("inf"), 0.0), "not finite"),
    ]:
        with pytest.raises(AgentError, match=why):
            core.check_goal(*bad)
    assert AgentCore(AgentConfig(robot_id=0, goal=(5.0, 5.0))).goal == (5.0, 5.0)  # no arena: no bound
    with pytest.raises(AgentError, match="outside the arena"):
        AgentCore(AgentConfig(robot_id=0, goal=(5.0, 5.0), arena=(-1.5, 1.5, -1.5, 1.5)))


def test_require_neighbours_holds_the_robot_until_every_expected_neighbour_was_heard():
    """With comm.require_neighbours (the default) a robot whose configured neighbours were never heard from stands
    still in mode "waiting", and says which are missing; once each was heard it drives, and a discovered robot is
    never waited for."""
    core = make_core()
    core.initialize(0.0, (0.0, 0.0))
    core.plan = (np.stack([np.linspace(0, 0.5, T + 1), np.zeros(T + 1)], -1), 0.0)
    core.add_link(7, "ws://127.0.0.1:7")  # discovered: not expected
    assert core.mode == "waiting" and core.missing_neighbours() == [1, 2]
    assert core.command(0.0, (0.0, 0.0)) is None
    assert core.stand_reason().startswith("waiting for neighbour(s) 1, 2")
    assert core.status(0.0, (0.0, 0.0))["missing_neighbours"] == [1, 2]
    assert core.accept(core.links[0], summary_msg(1, 0.0, (2.0, 2.0)), 0.0)
    assert core.missing_neighbours() == [2] and core.command(0.0, (0.0, 0.0)) is None
    core.links[1].add_clock_sample(0.01, 0.0)  # it answered the `time` service: present, if idle (no goal)
    assert core.mode == "running" and core.missing_neighbours() == []
    np.testing.assert_allclose(core.command(0.0, (0.0, 0.0)), [0.4, 0.0], atol=1e-9)
    assert make_core(require_neighbours=False).missing_neighbours() == []


def track_msg(t0: float, at: tuple[float, float], held=(), seq: int = 1) -> dict:
    """An encoded `plan` message of a neighbour standing at `at` that holds the robots `held` as standing."""
    pos = np.zeros((T + 1, 2), np.float32) + np.asarray(at, np.float32)
    return {"t0": t0, "dt": DT, "positions": pos, "seq": seq, "held": list(held)}


def test_a_restarted_robot_stands_while_a_neighbour_still_holds_it():
    """A starting robot (a restarted one) stands in mode "waiting" while a neighbour whose connection is open
    still holds it as standing (the `held` of its newest fresh summary or `plan` message), and says which; it
    drives once let go, or after JOIN_TIMEOUT s at most. A neighbour whose connection closed, or whose plan is
    stale, is not waited for; robots that start together hold nobody."""
    core = make_core(require_neighbours=False)
    a, b = core.links
    assert core.accept_track(a, track_msg(10.0, (1.0, 0.5), held=[0, 2]))
    assert core.accept_track(b, track_msg(10.0, (3.0, 0.5), held=[]))
    core.initialize(10.0, (0.0, 0.0))
    core.update_plan()
    assert core.joining == [1] and core.mode == "waiting" and core.command(10.1, (0.0, 0.0)) is None
    assert core.stand_reason().startswith("joining: neighbour(s) 1 still hold this robot")
    assert core.status(10.1, (0.0, 0.0))["joining_neighbours"] == [1]
    core.accept_track(a, track_msg(10.2, (1.0, 0.5), held=[2], seq=2))  # it has this robot's summaries now
    core.control_step(10.25, (0.0, 0.0))
    assert core.joining == [] and core.mode == "running" and core.command(10.3, (0.0, 0.0)) is not None

    core = make_core(require_neighbours=False)  # a neighbour that never lets go
    a = core.links[0]
    core.accept_track(a, track_msg(10.0, (1.0, 0.5), held=[0]))
    core.initialize(10.0, (0.0, 0.0))
    core.update_plan()
    end = 10.0 + JOIN_TIMEOUT
    core.accept_track(a, track_msg(end - 0.3, (1.0, 0.5), held=[0], seq=2))
    core.control_step(end - 0.25, (0.0, 0.0))
    assert core.joining == [1] and core.command(end - 0.2, (0.0, 0.0)) is None
    core.accept_track(a, track_msg(end - 0.05, (1.0, 0.5), held=[0], seq=3))
    core.control_step(end, (0.0, 0.0))
    assert core.joining == [] and core.command(end + 0.05, (0.0, 0.0)) is not None

    core = make_core(require_neighbours=False)
    core.accept_track(core.links[0], track_msg(10.0, (1.0, 0.5), held=[0]))
    core.links[0].lost = True  # its connection closed: not waited for
    # 3.5 s old: beyond max_summary_age (1 s) + plan_period (2 s), the most a far robot's plan may be
    core.accept_track(core.links[1], track_msg(6.5, (3.0, 0.5), held=[0]))
    core.initialize(10.0, (0.0, 0.0))
    assert core.joining == []

    core = make_core(require_neighbours=False)  # a neighbourhood robot says it in every summary
    a, b = core.links
    core.accept(a, summary_msg(1, 10.0, (1.0, 0.5), held=[0]), 10.0)
    core.accept_track(b, track_msg(8.5, (3.0, 0.5), held=[0]))  # a far one's throttled plan, 1.5 s old
    core.initialize(10.0, (0.0, 0.0))
    assert core.joining == [1, 2]
    core.accept_track(a, track_msg(9.9, (1.0, 0.5), held=[0]))  # older than its summary: the summary counts
    core.accept(a, summary_msg(1, 10.2, (1.0, 0.5), seq=2), 10.2)  # let go
    core.accept(b, summary_msg(2, 10.2, (3.0, 0.5)), 10.2)  # newer than its plan, which still held it
    core.control_step(10.25, (0.0, 0.0))
    assert core.joining == []


def test_the_robots_a_core_holds_go_out_with_its_plan():
    """`held_ids`, sent in the `plan` message, are the neighbourhood robots held as standing this step."""
    core = make_core(max_summary_age=1.0)
    a, b = core.links
    core.accept(a, summary_msg(1, 10.0, (1.0, 0.5)), 10.0)
    core.accept(b, summary_msg(2, 10.0, (-1.0, 0.0)), 10.0)
    core.initialize(10.0, (0.0, 0.0))
    assert core.held_ids == []
    a.lost = True
    core.control_step(10.25, (0.0, 0.0))
    assert core.held_ids == [1]
    tr = sm.decode_track(track_msg(10.0, (0.0, 0.0), held=core.held_ids), 0)
    assert tr.held == frozenset({1})
    assert sm.decode_track({k: v for k, v in track_msg(10.0, (0.0, 0.0)).items() if k != "held"}, 0).held == set()
    with pytest.raises(sm.SummaryError, match="held must be a list of robot ids"):
        sm.decode_track({**track_msg(10.0, (0.0, 0.0)), "held": ["x"]}, 0)


def _head_on(seed: int, swirl: float, late_steps: int) -> tuple[float, float]:
    """Two cores drive at each other from 4 m apart (the agent's default planner), each planning on the other's
    summary `late_steps` control steps old; point robots follow the tracker's commands at 20 Hz. Returns (the
    smallest centre distance, the larger final distance to goal)."""
    goals = [np.array([0.0, -2.0]), np.array([0.0, 2.0])]
    cores = [
        AgentCore(
            AgentConfig(
                robot_id=i,
                goal=tuple(goals[i]),
                neighbours=(Neighbour(1 - i, "ws://127.0.0.1:1"),),
                planner=PlannerSettings(seed=seed, swirl=swirl),
                comm=CommSettings(require_neighbours=False),
            )
        )
        for i in range(2)
    ]
    pos = [-goals[0], -goals[1]]
    inbox: list[list] = [[], []]  # per receiver: (deliver at step, encoded summary)
    now, dt, sub, closest = 0.0, 0.25, 5, np.inf
    for i, c in enumerate(cores):
        c.initialize(now, tuple(pos[i]))
        for _ in range(15):
            c.iterate(now, tuple(pos[i]))
        c.update_plan()
        inbox[1 - i].append((0, sm.encode(c.summary)))
    for step in range(60):
        for i, c in enumerate(cores):
            for _, msg in [m for m in inbox[i] if m[0] <= step]:
                c.accept(c.links[0], msg, now)
            inbox[i] = [m for m in inbox[i] if m[0] > step]
        for i, c in enumerate(cores):
            c.control_step(now, tuple(pos[i]))
            for _ in range(3):
                c.iterate(now, tuple(pos[i]))
            c.finish_step(1.0, now, tuple(pos[i]))
            inbox[1 - i].append((step + late_steps, sm.encode(c.summary)))
        for k in range(sub):
            for i, c in enumerate(cores):
                v = c.command(now + k * dt / sub, tuple(pos[i]))
                pos[i] = pos[i] + (0 if v is None else np.asarray(v) * dt / sub)
            closest = min(closest, float(np.hypot(*(pos[0] - pos[1]))))
        now += dt
    return closest, max(float(np.hypot(*(pos[i] - goals[i]))) for i in range(2))


def test_late_summaries_make_head_on_robots_dodge_the_same_way_without_the_swirl():
    """The failure the swirl is for: planning on each other's belief of two steps ago, two robots that begin to
    dodge the same way each see the other's older plan on the far side and keep dodging together, into each
    other (in some of 20 seeds)."""
    closest = [_head_on(seed, 0.0, 2)[0] for seed in range(20)]
    assert min(closest) < 0.2, closest


@pytest.mark.parametrize("late_steps", [1, 2, 3])
def test_with_the_default_swirl_head_on_robots_pass_and_arrive(late_steps):
    """With the default `planner.swirl` both robots veer to their right: no collision in 10 seeds, at any summary
    delay up to three control steps, and both reach their goals."""
    assert PlannerSettings().swirl > 0
    for seed in range(10):
        closest, left = _head_on(seed, PlannerSettings().swirl, late_steps)
        assert closest > 0.35 and left < 0.15, (seed, closest, left)


def test_a_silent_or_lost_neighbour_is_held_as_a_standing_robot():
    """stale_policy "hold" (the default): a neighbourhood robot whose summary went stale, or whose connection
    closed, leaves the collision factor and becomes an obstacle of twice the robot radius where its last summary
    began; the planner's obstacles follow (added, then removed once it is heard again). "absent" forgets it."""
    assert CommSettings().stale_policy == "hold"
    core = make_core(max_summary_age=1.0)
    a, b = core.links
    core.accept(a, summary_msg(1, 10.0, (1.0, 0.5)), 10.0)
    core.accept(b, summary_msg(2, 10.0, (-1.0, 0.0)), 10.0)
    core.initialize(10.0, (0.0, 0.0))
    core.control_step(10.2, (0.0, 0.0))
    assert len(core.planner.obstacles) == 0 and core.held_obstacles(10.2) == []
    a.lost = True  # its socket closed: held at once, though its summary is 0.2 s old
    assert [s.robot_id for s in core.select_neighbours(10.2, (0.0, 0.0))[0]] == [2]
    core.control_step(10.25, (0.0, 0.0))
    assert core.held_obstacles(10.25) == [((1.0, 0.5), core.held_radius)]
    np.testing.assert_allclose(core.planner.obstacles.center, [[1.0, 0.5]])
    np.testing.assert_allclose(core.planner.obstacles.radius, [core.held_radius], rtol=1e-6)
    st = core.status(10.25, (0.0, 0.0))
    assert [nb["held"] for nb in st["neighbours"]] == [True, False] and st["held_obstacles"] == [
        [1.0, 0.5, core.held_radius]
    ]
    core.control_step(11.5, (0.0, 0.0))  # robot 2 silent for 1.5 s too: both held
    assert sorted(c for c, _ in core.held_obstacles(11.5)) == [(-1.0, 0.0), (1.0, 0.5)]
    assert core.select_neighbours(11.5, (0.0, 0.0))[0] == []
    a.lost = False
    core.accept(a, summary_msg(1, 11.5, (1.0, 0.5), seq=2), 11.5)
    core.accept(b, summary_msg(2, 11.5, (-1.0, 0.0), seq=2), 11.5)
    core.control_step(11.6, (0.0, 0.0))  # heard again: planned with, no obstacle
    assert len(core.planner.obstacles) == 0 and len(core.select_neighbours(11.6, (0.0, 0.0))[0]) == 2

    core = make_core(max_summary_age=1.0, stale_policy="absent")
    core.accept(core.links[0], summary_msg(1, 10.0, (1.0, 0.5)), 10.0)
    core.initialize(10.0, (0.0, 0.0))
    core.links[0].lost = True
    core.control_step(11.5, (0.0, 0.0))
    assert core.held_obstacles(11.5) == [] and core.select_neighbours(11.5, (0.0, 0.0))[0] == []


def test_a_held_robot_takes_no_place_of_the_nearest_k():
    """With comm.max_neighbours = 1, a dead neighbour (connection closed, held as standing, an obstacle) that is
    nearer than a living one does not push the living one out of the collision factor."""
    core = make_core(max_summary_age=1.0, max_neighbours=1)
    a, b = core.links
    core.accept(a, summary_msg(1, 10.0, (0.5, 0.0)), 10.0)
    core.accept(b, summary_msg(2, 10.0, (1.5, 0.0)), 10.0)
    core.update_neighbourhood(10.1, (0.0, 0.0))
    assert core.near == {1}  # the nearest one alone
    a.lost = True
    core.update_neighbourhood(10.2, (0.0, 0.0))
    assert core.near == {1, 2}
    assert [s.robot_id for s in core.select_neighbours(10.2, (0.0, 0.0))[0]] == [2]
    assert core.held_obstacles(10.2) == [((0.5, 0.0), core.held_radius)]


def test_with_mutual_a_robot_takes_in_the_robots_that_chose_it_outside_the_k():
    """comm.max_neighbours = 1: robot 2 (1.5 m) is not among our 1 nearest, robot 1 (0.5 m) is. When robot 2's
    summary says it chose us, `comm.mutual` takes it in as well, outside the k; our own choice stays robot 1 (our
    summaries say so), so the two never hold each other in by the rule alone: when robot 2 no longer chooses us,
    it leaves. Without `mutual` it never joins; beyond the radius it does not either."""
    for mutual, radius, want in ((True, 3.0, {1, 2}), (False, 3.0, {1}), (True, 1.0, {1})):
        core = make_core(max_summary_age=1.0, max_neighbours=1, mutual=mutual, radius=radius, hysteresis=0.0)
        a, b = core.links
        core.accept(a, summary_msg(1, 10.0, (0.5, 0.0)), 10.0)
        core.accept(b, summary_msg(2, 10.0, (1.5, 0.0), chosen=(0, 3)), 10.0)
        core.update_neighbourhood(10.1, (0.0, 0.0))
        assert core.near == want and core.chosen == {1}, (mutual, radius)
        core.initialize(10.1, (0.0, 0.0))
        assert sm.decode(sm.encode(core.make_summary())).chosen == {1}
        core.accept(b, summary_msg(2, 10.2, (1.5, 0.0), seq=2, chosen=(3,)), 10.2)
        core.update_neighbourhood(10.3, (0.0, 0.0))
        assert core.near == {1}, (mutual, radius)


def test_a_goal_that_a_held_robot_may_stand_on_is_reported_blocked():
    """goal_blocked_by: the held robots that may stand nearer the goal (1, 0) than where their obstacle cost
    begins (touching, 2 robot radii, plus 0.15 m); cleared when the robot is heard again or the goal moves."""
    core = make_core(max_summary_age=1.0)
    a, b = core.links
    core.accept(a, summary_msg(1, 10.0, (1.3, 0.0)), 10.0)  # 0.30 m from the goal: within 0.355 m
    core.accept(b, summary_msg(2, 10.0, (1.0, 0.4)), 10.0)  # 0.40 m: outside
    core.initialize(10.0, (0.0, 0.0))
    core.control_step(10.2, (0.0, 0.0))
    assert core.goal_blocked_by == []  # both heard: nobody is held
    a.lost = b.lost = True
    core.control_step(10.25, (0.0, 0.0))
    assert core.goal_blocked_by == [1] and core.status(10.25, (0.0, 0.0))["goal_blocked_by"] == [1]
    core.set_goal(-1.0, 0.0)
    core.control_step(10.5, (0.0, 0.0))
    assert core.goal_blocked_by == []


def test_a_just_joined_robots_throttled_summary_is_predicted_not_held():
    """A robot that joins the neighbourhood arrives with a throttled summary (up to comm.far_period old): for
    max_summary_age after joining its plan is extrapolated while the full-rate summaries come, not held."""
    core = make_core(max_summary_age=1.0, radius=3.0)
    a = core.links[0]
    core.accept(a, summary_msg(1, 10.0, (2.0, 0.0)), 10.0)
    core.update_neighbourhood(11.5, (0.0, 0.0))  # joins with a 1.5 s old summary
    sums, _, predicted = core.select_neighbours(11.6, (0.0, 0.0))
    assert [s.robot_id for s in sums] == [1] and predicted == [True] and core.held_obstacles(11.6) == []
    assert core.held_obstacles(12.6) == [((2.0, 0.0), core.held_radius)]  # nothing came in a second: held


def test_a_far_robots_throttled_summary_is_not_held():
    """Outside the neighbourhood a robot's summaries come every comm.far_period, so an old one is expected: its
    plan, not a standing position, places it (it can still join)."""
    core = make_core(max_summary_age=1.0, radius=1.0, hysteresis=0.0)
    a = core.links[0]
    pos = np.zeros((N, T + 1, 2), np.float32)
    pos[:, :, 0] = np.linspace(3.0, 1.8, T + 1)  # driving towards us from 3 m
    s = sm.BeliefSummary(1, 1, 10.0, DT, pos, np.zeros(N, np.float32), np.zeros((0, N), np.float32), np.zeros(0))
    core.accept(a, sm.encode(s), 10.0)
    core.update_neighbourhood(11.5, (0.0, 0.0))  # 1.5 s old, far
    assert not a.near and core.held_obstacles(11.5) == []
    assert a.distance is not None and a.distance < 2.0  # from its plan (held, it would be 3 m away)


def test_with_stale_policy_absent_a_robot_stands_while_a_near_neighbour_is_silent():
    """ "absent": the robot does not drive on blind next to a robot it no longer hears; it stands (mode waiting, the
    stop reason names the neighbour) from the control step that finds the summary stale, and drives again once it
    is heard again."""
    core = make_core(max_summary_age=1.0, stale_policy="absent")
    a = core.links[0]
    core.accept(a, summary_msg(1, 10.0, (1.0, 0.5)), 10.0)
    core.accept(core.links[1], summary_msg(2, 10.0, (9.0, 9.0)), 10.0)  # far: never in the neighbourhood
    core.initialize(10.0, (0.0, 0.0))
    core.update_plan()
    core.control_step(10.5, (0.0, 0.0))
    assert core.mode == "running" and core.command(10.5, (0.0, 0.0)) is not None
    core.control_step(11.25, (0.0, 0.0))  # 1.25 s old
    assert core.lost_near == [1] and core.mode == "waiting" and core.command(11.3, (0.0, 0.0)) is None
    assert "neighbour(s) 1 nearby went silent" in core.stand_reason()
    assert core.status(11.3, (0.0, 0.0))["lost_neighbours"] == [1]
    core.accept(a, summary_msg(1, 11.3, (1.0, 0.5), seq=2), 11.3)
    core.control_step(11.5, (0.0, 0.0))
    assert core.lost_near == [] and core.mode == "running" and core.command(11.5, (0.0, 0.0)) is not None


def test_a_robot_lost_while_far_is_held_along_its_plan_until_it_may_have_stopped():
    """A far robot's last (throttled) summary can be seconds older than its death, and a dead agent's robot coasts
    until its watchdog stops it. When its connection closes it is held as a row of circles HELD_SPACING apart
    along that summary's mean plan until HELD_COAST s after the close: from HELD_LEAD s before the close when that
    came while the robot was still talking (before its next plan was HELD_PROMPT s late: a crashed agent), else
    from where the summary began (a close after a silence); each circle's cost begins HELD_CLEARANCE beyond
    touching."""
    from agent.core import HELD_CLEARANCE, HELD_COAST, HELD_LEAD, HELD_PROMPT, HELD_SPACING

    core = make_core(max_summary_age=1.0, radius=1.0, hysteresis=0.0)
    a = core.links[0]
    pos = np.zeros((N, T + 1, 2), np.float32)
    pos[:, :, 0] = np.linspace(3.0, 3.0 - 0.4 * T * DT, T + 1)  # driving towards us at 0.4 m/s
    s = sm.BeliefSummary(1, 1, 10.0, DT, pos, np.zeros(N, np.float32), np.zeros((0, N), np.float32), np.zeros(0))
    core.accept(a, sm.encode(s), 10.0)
    core.initialize(10.0, (0.0, 0.0))
    core.set_lost(a, True, 11.0)  # its socket closed 1 s after that summary began, while it was far
    assert not a.near and core.held_obstacles(11.0) == []  # far: not in the way yet
    core.set_lost(a, True, 11.4)  # still closed: the time it was found lost stays
    assert a.lost_at == 11.0
    core.control_step(11.5, (2.2, 0.0))  # we came near it
    held = core.held_obstacles(11.5)
    centers = np.array([c for c, _ in held])
    assert a.near
    np.testing.assert_allclose(centers[0], [3.0 - 0.4 * (1.0 - HELD_LEAD), 0.0], atol=1e-5)  # before the close
    coasted = min(1.0 + HELD_COAST, T * DT)  # s of its plan it may have driven (its plan ends at T dt)
    np.testing.assert_allclose(centers[-1], [3.0 - 0.4 * coasted, 0.0], atol=1e-5)
    steps = np.diff(centers[:, 0])
    assert np.all(steps < 0) and np.all(-steps <= HELD_SPACING + 0.01) and np.all(centers[:, 1] == 0.0)
    want = 2 * ROBOT_RADIUS + HELD_CLEARANCE - core.config.planner.obstacle_margin
    assert all(r == pytest.approx(want) for _, r in held)
    core.set_lost(a, False, 12.0)  # back (its agent restarted)
    assert not a.lost and a.lost_at == math.inf
    late = 10.0 + core.config.comm.plan_period + HELD_PROMPT + 0.1  # closed after a silence
    core.set_lost(a, True, late)
    centers = np.array([c for c, _ in core.held_obstacles(late)])
    np.testing.assert_allclose(centers[0], [3.0, 0.0], atol=1e-5)  # where its last summary began
    np.testing.assert_allclose(centers[-1], [3.0 - 0.4 * T * DT, 0.0], atol=1e-5)  # to its plan's end


def test_a_robot_lost_while_far_is_held_along_its_newer_tracked_plan():
    """A far robot's summaries come throttled, its tracked plan (`plan` topic) every control step. When its
    connection closes, the newer of the two places it: here a tracked plan that began 0.75 s after the summary,
    after the robot had turned off the summary's line. The connection closed 0.25 s after that plan began, within
    HELD_PROMPT steps: the robot had driven on, so the row begins HELD_LEAD s before the close. A bad or an older
    tracked plan is not used."""
    from agent.core import HELD_COAST, HELD_LEAD

    core = make_core(max_summary_age=1.0, radius=1.0, hysteresis=0.0)
    a = core.links[0]
    pos = np.zeros((N, T + 1, 2), np.float32)
    pos[:, :, 0] = np.linspace(3.0, 3.0 - 0.4 * T * DT, T + 1)  # the summary: towards us along y = 0
    s = sm.BeliefSummary(1, 1, 10.0, DT, pos, np.zeros(N, np.float32), np.zeros((0, N), np.float32), np.zeros(0))
    core.accept(a, sm.encode(s), 10.0)
    track = np.stack([np.full(T + 1, 2.7), 0.3 + 0.4 * DT * np.arange(T + 1)], -1)  # then along +y from (2.7, 0.3)
    bad = {"seq": 3, "t0": 10.75, "dt": DT, "positions": np.full((T + 1, 2), np.nan, np.float32)}
    assert not core.accept_track(a, bad) and a.invalid == 1 and "NaN" in a.last_error and a.track is None
    assert not core.accept_track(a, {"seq": 3, "t0": 10.75}) and "lacks dt, positions" in a.last_error
    assert core.accept_track(a, {"seq": 3, "t0": 10.75, "dt": DT, "positions": track.astype(np.float32)})
    assert not core.accept_track(a, {"seq": 2, "t0": 10.5, "dt": DT, "positions": pos[0]})  # older: ignored
    core.initialize(10.0, (0.0, 0.0))
    core.set_lost(a, True, 11.0)
    core.control_step(11.1, (2.2, 0.5))
    centers = np.array([c for c, _ in core.held_obstacles(11.1)])
    np.testing.assert_allclose(centers[0], [2.7, 0.3 + 0.4 * (11.0 - HELD_LEAD - 10.75)], atol=1e-5)  # before the close
    np.testing.assert_allclose(centers[-1], [2.7, 0.3 + 0.4 * (11.0 + HELD_COAST - 10.75)], atol=1e-5)
    np.testing.assert_allclose(centers[:, 0], 2.7, atol=1e-5)  # none on the summary's older line


def _past_a_standing_robot(seed: int, behind: float, **planner) -> tuple[float, float, float]:
    """`benchmarks/standing_robot.py`'s run: a core drives from (-2, 0) to (2, 0) with a lost neighbour standing on
    its line `behind` m before the goal, for up to 15 s. Returns (the time it arrived, or inf; its closest approach
    to the standing robot's centre; its y as it passed that x)."""
    from benchmarks.standing_robot import run

    return run(seed, (-2.0, 0.0), (2.0 - behind, 0.0), 15.0, planner)


def test_the_default_obstacle_power_lets_a_robot_reach_a_goal_next_to_a_standing_robot():
    """A goal 0.4 m beyond a standing robot, on the line to it. With the paper's obstacle cost (power 1.3, weight
    15000) SVGD's kernel spreads the obstacle's huge score over the whole particle cloud, which stays beyond the
    goal: it never arrives. With the default power 4 (weight 100000), gentle where the cost begins, the robot goes
    round and arrives in all 4 seeds, never touching it (docs/architecture.md, "Standing robots and the obstacle
    cost")."""
    assert (PlannerSettings().obstacle_power, PlannerSettings().obstacle_weight) == (4.0, 100000.0)
    for seed in range(2):
        at, closest, _ = _past_a_standing_robot(seed, 0.4, obstacle_power=1.3, obstacle_weight=15000.0)
        assert at == math.inf and closest > 2 * ROBOT_RADIUS, (seed, at, closest)
    for seed in range(4):
        at, closest, _ = _past_a_standing_robot(seed, 0.4)
        assert at < 14.0 and closest > 2 * ROBOT_RADIUS + 0.1, (seed, at, closest)


def test_a_silent_robot_is_held_along_the_whole_of_its_last_plan():
    """A silent robot (a partition) may still be driving: held as circles HELD_SPACING apart along its last
    summary's mean plan, from where it began to the plan's end."""
    from agent.core import HELD_SPACING

    core = make_core(max_summary_age=1.0)
    a = core.links[0]
    pos = np.zeros((N, T + 1, 2), np.float32)
    pos[:, :, 1] = np.linspace(0.5, 0.5 + 0.4 * T * DT, T + 1)  # driving away along +y at 0.4 m/s
    s = sm.BeliefSummary(1, 1, 10.0, DT, pos, np.zeros(N, np.float32), np.zeros((0, N), np.float32), np.zeros(0))
    core.accept(a, sm.encode(s), 10.0)
    core.initialize(10.0, (0.0, 0.0))
    core.control_step(10.2, (0.0, 0.0))
    assert core.held_obstacles(10.2) == []  # fresh: planned with, not held
    core.control_step(11.5, (0.0, 0.0))  # silent for 1.5 s
    centers = np.array([c for c, _ in core.held_obstacles(11.5)])
    np.testing.assert_allclose(centers[[0, -1]], [[0.0, 0.5], [0.0, 0.5 + 0.4 * T * DT]], atol=1e-5)
    assert np.all(np.diff(centers[:, 1]) <= HELD_SPACING + 0.01) and len(centers) >= 0.4 * T * DT / HELD_SPACING


def _parked(**planner) -> AgentCore:
    """A core that has arrived at its goal (1, 0) at t = 10 (one neighbour link in the neighbourhood radius)."""
    cfg = AgentConfig(
        robot_id=0,
        goal=(1.0, 0.0),
        neighbours=(Neighbour(1, "ws://127.0.0.1:1"),),
        planner=PlannerSettings(particles=N, horizon=T, dt=DT, init_iterations=2, iterations=1, **planner),
        tracker=TrackerSettings(goal_tolerance=0.1),
        arena=(-3.0, 3.0, -3.0, 3.0),
    )
    core = AgentCore(cfg)
    core.initialize(10.0, (1.0, 0.0))
    core.finish_step(5.0, 10.0, (1.0, 0.0))
    assert core.has_arrived
    return core


def test_a_parked_robot_makes_way_for_a_stalled_neighbour_and_returns_after_it_moved_on():
    """planner.make_way: a robot at its goal steps MAKE_WAY_STEP straight away from a neighbour that says it is
    stalled within MAKE_WAY_RANGE, plans and tracks towards that spot, and goes back MAKE_WAY_HOLD s after the last
    stalled summary. A neighbour that is not stalled, or one beyond the range, moves nobody."""
    from agent.core import MAKE_WAY_HOLD, MAKE_WAY_RANGE, MAKE_WAY_STEP

    core = _parked()
    a = core.links[0]
    core.accept(a, summary_msg(1, 10.0, (0.2, 0.0), seq=1), 10.0)  # near, not stalled
    core.control_step(10.25, (1.0, 0.0))
    assert core.aside is None and core.target == core.goal
    far = (1.0 - MAKE_WAY_RANGE - 0.1, 0.0)
    core.accept(a, summary_msg(1, 10.3, far, seq=2, stalled=True), 10.3)  # stalled, but too far from our goal
    core.control_step(10.5, (1.0, 0.0))
    assert core.aside is None
    core.accept(a, summary_msg(1, 10.6, (1.0, -0.8), seq=3, stalled=True), 10.6)  # stalled 0.8 m below our goal
    core.control_step(10.75, (1.0, 0.0))
    np.testing.assert_allclose(core.aside, (1.0, MAKE_WAY_STEP))  # straight away from it
    assert core.target == core.aside and core.waypoint == core.aside  # the planner's goal
    st = core.status(10.75, (1.0, 0.0))
    assert st["making_way_for"] == [1] and st["aside"] == list(core.aside) and st["goal"] == [1.0, 0.0]
    assert st["mode"] == "making way"
    for _ in range(20):
        core.iterate(10.75, (1.0, 0.0))
    core.update_plan()
    core.enabled = True
    v = core.command(10.8, (1.0, 0.0))
    assert v is not None and v[1] > max(0.05, abs(v[0]))  # the tracker drives towards the spot aside
    # it moves on (no longer stalled): the robot stays aside for MAKE_WAY_HOLD s after the last step that saw it
    # stalled (10.75)
    core.accept(a, summary_msg(1, 11.0, (1.0, -0.5), seq=4), 11.0)
    core.control_step(11.0, (1.0, 0.3))
    assert core.aside is not None and core.making_way_for == []
    core.accept(a, summary_msg(1, 10.5 + MAKE_WAY_HOLD, (1.0, -0.3), seq=5), 10.5 + MAKE_WAY_HOLD)
    core.control_step(10.5 + MAKE_WAY_HOLD, (1.0, 0.35))
    assert core.aside is not None
    core.control_step(10.75 + MAKE_WAY_HOLD, (1.0, 0.35))
    assert core.aside is None and core.target == core.goal and core.mode == "arrived"


def test_making_way_needs_arrival_room_and_the_option_and_ends_after_make_way_max():
    """Only a robot that has arrived makes way; not to a spot outside the arena; not with planner.make_way off.
    A neighbour stalled for good gets MAKE_WAY_MAX s: then the robot goes back, and makes way again only after no
    stalled robot was near."""
    from agent.core import MAKE_WAY_MAX

    def stalled_next_to(core: AgentCore, t: float, at=(1.0, -0.8), seq: int = 1) -> None:
        core.accept(core.links[0], summary_msg(1, t, at, seq=seq, stalled=True), t)
        core.control_step(t + 0.1, core.aside or core.goal)

    core = _parked(make_way=False)
    stalled_next_to(core, 10.5)
    assert core.aside is None
    core = _parked()
    core.set_goal(2.0, 0.0)  # a new goal: not arrived there
    stalled_next_to(core, 10.5, at=(2.0, -0.8))
    assert core.aside is None
    core = _parked()
    core.set_goal(1.0, 2.85)  # 0.05 m from the arena's usable edge (2.9): stepping away from (1, 2.05) leaves it
    core.finish_step(5.0, 10.2, (1.0, 2.85))
    stalled_next_to(core, 10.5, at=(1.0, 2.05))
    assert core.aside is None and core.making_way_for == []
    core = _parked()
    t, seq = 10.5, 1
    stalled_next_to(core, t)
    assert core.aside is not None
    while t < 10.5 + MAKE_WAY_MAX + 0.5:
        t, seq = t + 0.25, seq + 1
        stalled_next_to(core, t, seq=seq)
    assert core.aside is None  # gave up: the stalled one found no way through
    stalled_next_to(core, t + 0.25, seq=seq + 1)
    assert core.aside is None  # and not again while it stays stalled near
    core.accept(core.links[0], summary_msg(1, t + 0.5, (1.0, -0.8), seq=seq + 2), t + 0.5)  # it moved
    core.control_step(t + 0.6, core.goal)
    stalled_next_to(core, t + 0.75, seq=seq + 3)  # stalled again: the robot makes way again
    assert core.aside is not None


def test_a_robot_says_it_is_stalled_in_its_summary():
    """A robot far from its goal that stood within the stall radius for the stall time says `stalled` in its
    summary (it travels encoded; a non-boolean value is refused, naming the key); one made to stand does not."""
    core = make_core(require_neighbours=False)
    core.initialize(10.0, (0.0, 0.0))
    t = 10.0
    for _ in range(6):  # 1.5 s standing 1 m from the goal
        t += DT
        core.control_step(t, (0.0, 0.0))
    assert core.stalled and core.make_summary().stalled
    msg = sm.encode(core.summary)
    assert msg["stalled"] is True and sm.decode(msg).stalled
    with pytest.raises(sm.SummaryError, match="stalled must be true or false"):
        sm.decode({**msg, "stalled": 1})
    assert not sm.decode({k: v for k, v in msg.items() if k != "stalled"}).stalled  # an older sender: not stalled
    core.control_step(t + DT, (0.4, 0.0))  # it moved
    assert not core.stalled
    for k in range(2, 8):
        core.control_step(t + k * DT, (0.4, 0.0))
    assert core.stalled
    core.stop()  # told to stand: not stalled
    core.control_step(t + 8 * DT, (0.4, 0.0))
    assert not core.stalled and not core.make_summary().stalled


def _while_stalling(core: AgentCore, read) -> list[float]:
    """`read(core.state)` after each of 10 control steps: 1.5 s standing 1 m from the goal, then moving 0.4 m per
    step (stalled from 1 s of standing until it moved)."""
    core.initialize(10.0, (0.0, 0.0))
    t = 10.0
    values = []
    for k in range(10):
        t += DT
        core.control_step(t, (0.0, 0.0) if k < 6 else (0.4 * (k - 5), 0.0))
        values.append(float(read(core.state)))
    core.stop()
    core.control_step(t + DT, (9.0, 0.0))
    return values


def test_the_score_cap_lifts_while_a_robot_is_stalled_and_for_its_hold_after():
    """`planner.score_clip` / `score_clip_hold` reach the planner; a robot's unary score is capped
    (`PlanState.clip`) while it is on its way, not from its stall on until `score_clip_hold` s after it moved
    off, and a robot made to stand keeps the cap."""
    from dataclasses import replace

    core = make_core(require_neighbours=False)
    cfg = core.config
    core = AgentCore(replace(cfg, planner=replace(cfg.planner, score_clip=50.0, score_clip_hold=2 * DT)))
    assert (core.mpc_config.score_clip, core.mpc_config.score_clip_hold) == (50.0, 2 * DT)
    clips = _while_stalling(core, lambda state: state.clip[0])
    assert clips == [50.0] * 3 + [0.0] * 5 + [50.0] * 2  # stalled at 1 s, capped again 2 steps after it moved
    assert float(core.state.clip[0]) == 50.0  # stopped


def test_a_stalled_robot_plans_with_its_wider_kernel_until_the_hold_ends():
    """`planner.bandwidth_scale` / `stall_bandwidth_scale` reach the planner; the stalled robot's warm start gives
    its plan the wider kernel (`PlanState.scale`) until it moves on (`MPCConfig.stall_hold` 0), and a robot made
    to stand is not widened."""
    from dataclasses import replace

    core = make_core(require_neighbours=False)
    cfg = core.config
    core = AgentCore(replace(cfg, planner=replace(cfg.planner, bandwidth_scale=0.8, stall_bandwidth_scale=3.0)))
    assert (core.mpc_config.bandwidth_scale, core.mpc_config.stall_bandwidth_scale) == (0.8, 3.0)
    scales = _while_stalling(core, lambda state: state.scale[0])
    assert scales == [0.8] * 3 + [3.0] * 3 + [0.8] * 4  # stalled from 1 s of standing until it moved
    assert float(core.state.scale[0]) == 0.8
