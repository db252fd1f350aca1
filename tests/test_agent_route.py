"""The route round obstacles (`agent.route.Router`): known answers on small grids."""

from __future__ import annotations

import math

import numpy as np
import pytest

from agent.config import AgentConfig, CommSettings, Neighbour, PlannerSettings
from agent.core import AgentCore
from agent.route import Router
from runtime.problem import Obstacles

NONE = Obstacles.make()
WALL = Obstacles.make(rectangles=[((0.0, 0.0), (0.2, 1.6))], dtype=np.float64)  # x -0.1..0.1, y -0.8..0.8


def test_an_empty_grids_distances_are_octile_distances_to_the_goal():
    """Known answer: with nothing in the way the shortest 8-connected path between cell centres is the octile
    distance (sqrt 2 per diagonal step, 1 per straight one, in cells)."""
    r = Router((0.0, 1.0, 0.0, 0.6), clearance=0.1, cell=0.1)  # 6 rows, 10 columns
    r.path(NONE, (0.05, 0.05), (0.85, 0.35))
    gi, gj = 3, 8
    i, j = np.indices(r.shape)
    di, dj = np.abs(i - gi), np.abs(j - gj)
    want = 0.1 * (np.maximum(di, dj) - np.minimum(di, dj) + math.sqrt(2) * np.minimum(di, dj))
    np.testing.assert_allclose(r.dist, want, atol=1e-12)
    assert r.waypoint(NONE, (0.05, 0.05), (0.85, 0.35), reach=0.3) == (0.85, 0.35)  # in plain sight


def test_a_wall_between_robot_and_goal_gives_a_waypoint_round_its_end():
    """The wall x in [-0.1, 0.1], y in [-0.8, 0.8] between (-1, 0.3) and (1, 0.3): cells within the clearance of it
    are blocked, the path goes round an end of the wall (the shorter, nearer y = 0.8), its length is at least the
    straight-line distance round that end and within the 8-connected grid's 8 % of it; the waypoint is on the
    path, in sight of the robot, and past the wall's end."""
    r = Router((-1.5, 1.5, -1.5, 1.5), clearance=0.15, cell=0.05)
    start, goal = (-1.0, 0.3), (1.0, 0.3)
    path = r.path(WALL, start, goal)
    sd = WALL.signed_distance(path[1:-1])[:, 0]
    assert (sd >= 0.15 - 0.05).all()  # cell centres off the grown wall (to a cell)
    assert path[:, 1].max() > 0.8 + 0.15 - 0.05  # over the upper end
    corner = np.array([0.0, 0.8 + 0.15])
    round_end = np.hypot(*(corner - start)) + np.hypot(*(goal - corner))
    length = np.hypot(*np.diff(path, axis=0).T).sum()
    assert round_end - 0.1 < length < 1.08 * round_end + 0.1
    w = np.array(r.waypoint(WALL, start, goal, reach=1.0))
    assert not np.allclose(w, goal) and w[1] > 0.8 and np.min(np.hypot(*(path - w).T)) < 1e-9
    assert r._clear(np.array(start), w) and not r._clear(np.array(start), np.array(goal))
    assert np.hypot(*(w - start)) <= 1.0 + 1e-9


def test_the_distance_field_is_kept_while_goal_and_obstacles_stay():
    r = Router((-1.5, 1.5, -1.5, 1.5), clearance=0.15)
    r.path(WALL, (-1.0, 0.3), (1.0, 0.3))
    kept = r.dist
    r.waypoint(WALL, (-0.9, 0.4), (1.0, 0.3), reach=1.0)
    assert r.dist is kept
    r.waypoint(WALL, (-0.9, 0.4), (1.0, 0.2), reach=1.0)
    assert r.dist is not kept


def test_a_walled_in_goal_or_start():
    """A goal no path reaches is planned at directly (the planner's own cost keeps the robot off the walls); a
    start inside the grown obstacles leaves by the nearest free cell."""
    box = Obstacles.make(
        rectangles=[
            ((0.0, 0.6), (1.4, 0.2)),
            ((0.0, -0.6), (1.4, 0.2)),
            ((0.6, 0.0), (0.2, 1.4)),
            ((-0.6, 0.0), (0.2, 1.4)),
        ],
        dtype=np.float64,
    )  # a closed square round the origin
    r = Router((-1.5, 1.5, -1.5, 1.5), clearance=0.15)
    assert r.waypoint(box, (1.2, 1.2), (0.0, 0.0), reach=1.0) == (0.0, 0.0)
    assert len(r.path(box, (1.2, 1.2), (0.0, 0.0))) == 0
    path = r.path(WALL, (0.0, 0.0), (1.0, 0.3))  # starts on the wall
    assert len(path) > 2 and WALL.signed_distance(path[:1])[0, 0] >= 0.15 - 0.05


def test_a_goal_next_to_a_held_robot_is_reached_round_it():
    """A dead robot held along a row of circles (x = 0, y -0.2..0.2, radius 0.105: the agent's held radius) and a
    goal 0.24 m beyond it, inside the row's grown cells: the path from the near side leads round the row to the
    goal, no cell of it but the last few near the goal comes within the clearance of the row, and from the far
    side the goal is in sight (before, its own cell was blocked and it never was: the robot followed waypoints)."""
    row = Obstacles.make(circles=[((0.0, y), 0.105) for y in (-0.2, -0.1, 0.0, 0.1, 0.2)], dtype=np.float64)
    clearance = 0.1525
    r = Router((-1.5, 1.5, -1.5, 1.5), clearance=clearance, cell=0.05)
    start, goal = (0.5, 0.0), (-0.24, 0.0)
    path = r.path(row, start, goal)
    assert len(path) > 2 and np.allclose(path[-1], goal)
    sd = row.signed_distance(path).min(-1)
    far = np.hypot(*(path - goal).T) > clearance - 0.135 + 0.05 + 0.05  # beyond the opened disc (to a cell)
    assert (sd[far] >= clearance - 0.05).all() and sd.min() > 0.0
    assert np.abs(path[:, 1]).max() > 0.2 + 0.105 + clearance - 0.05  # round an end of the row
    w = r.waypoint(row, start, goal, reach=1.0)
    assert w != goal and abs(w[1]) > 0.2
    assert r.waypoint(row, (-0.6, 0.0), goal, reach=1.0) == goal  # in sight from the far side


def test_bad_router_bounds_are_refused():
    with pytest.raises(ValueError, match="x0 < x1"):
        Router((1.0, 0.0, 0.0, 1.0), clearance=0.1)


def _core(route: bool) -> AgentCore:
    cfg = AgentConfig(
        robot_id=0,
        goal=(1.0, 0.0),
        arena=(-1.5, 1.5, -1.5, 1.5),
        neighbours=(Neighbour(1, "ws://127.0.0.1:1"),),
        planner=PlannerSettings(particles=8, horizon=5, route=route),
        comm=CommSettings(require_neighbours=False),
    )
    return AgentCore(cfg)


def test_the_core_plans_towards_a_waypoint_while_a_standing_robot_hides_the_goal():
    """A robot standing right in front of the goal: the planner's goal (the state's) is a waypoint beside it, shown
    in the status; with `planner.route` off it is the goal."""
    from agent import summary as sm

    for route in (True, False):
        core = _core(route)
        n, t = core.config.planner.particles, core.config.planner.horizon
        still = np.zeros((n, t + 1, 2), np.float32) + np.array([0.0, 0.0], np.float32)
        s = sm.BeliefSummary(1, 1, 0.0, 0.25, still, np.zeros(n, np.float32), np.zeros((0, n), np.float32), np.zeros(0))
        core.accept(core.links[0], sm.encode(s), 0.0)
        core.set_lost(core.links[0], True, 0.0)
        core.initialize(0.0, (-1.0, 0.0))
        core.control_step(0.25, (-1.0, 0.0))
        waypoint = core.status(0.25, (-1.0, 0.0))["waypoint"]
        if route:
            assert waypoint is not None and abs(waypoint[1]) > 0.2
            np.testing.assert_allclose(core.state.goal[0], waypoint)
        else:
            assert waypoint is None
            np.testing.assert_allclose(core.state.goal[0], (1.0, 0.0))


def test_the_route_goes_round_a_slow_neighbour_but_not_a_moving_one():
    """A standing robot at (0, 0) hides the goal (1, 0) from (-1, 0). With a live neighbour parked at (0, 0.45),
    above the gap, the waypoint goes below the standing robot; with that neighbour driving past (its plan spans
    over 0.3 m), the route ignores it (the collision factor handles moving robots)."""
    from agent import summary as sm

    sides = {}
    for moving in (False, True):
        cfg = AgentConfig(
            robot_id=0,
            goal=(1.0, 0.0),
            arena=(-1.5, 1.5, -1.5, 1.5),
            neighbours=(Neighbour(1, "ws://127.0.0.1:1"), Neighbour(2, "ws://127.0.0.1:2")),
            planner=PlannerSettings(particles=8, horizon=5, route=True),
            comm=CommSettings(require_neighbours=False),
        )
        core = AgentCore(cfg)
        n, t = 8, 5
        dead = np.zeros((n, t + 1, 2), np.float32)
        parked = np.zeros((n, t + 1, 2), np.float32) + np.array([0.0, 0.45], np.float32)
        if moving:
            parked[:, :, 0] = np.linspace(-0.3, 0.3, t + 1)
        for ln, pos in zip(core.links, (dead, parked), strict=True):
            s = sm.BeliefSummary(
                ln.id, 1, 0.0, 0.25, pos, np.zeros(n, np.float32), np.zeros((0, n), np.float32), np.zeros(0)
            )
            core.accept(ln, sm.encode(s), 0.0)
        core.set_lost(core.links[0], True, 0.0)
        core.initialize(0.0, (-1.0, 0.0))
        core.control_step(0.1, (-1.0, 0.0))
        assert core.links[1].near and core.waypoint != core.goal
        sides[moving] = core.waypoint[1]
    assert sides[False] < -0.2, sides  # below: the parked robot closes the gap above
    assert abs(sides[True]) > 0.2, sides
