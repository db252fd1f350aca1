"""Neighbourhood selection (agent/neighbourhood.py): comm radius, hysteresis and the k nearest, known answers."""

from __future__ import annotations

import pytest

from agent.neighbourhood import changes, select_neighbourhood


def test_join_within_radius_leave_beyond_radius_plus_hysteresis():
    d = {1: 2.9, 2: 3.2, 3: 3.5, 4: 3.6, 5: 3.0}
    assert select_neighbourhood(d, set(), 3.0, 0.5) == {1, 5}  # newcomers: within the radius (3.0 included)
    assert select_neighbourhood(d, {2, 3, 4}, 3.0, 0.5) == {1, 2, 3, 5}  # members stay up to 3.5 m
    assert select_neighbourhood(d, {2, 3, 4}, 3.0, 0.0) == {1, 5}  # no hysteresis: plain radius
    assert select_neighbourhood({}, {1, 2}, 3.0, 0.5) == set()  # no known position: no member


def test_a_robot_hovering_at_the_edge_does_not_flap():
    """Distances oscillating around the radius: one join, then membership holds until it is truly gone."""
    members: frozenset[int] = frozenset()
    history = []
    for d in (3.4, 3.1, 2.95, 3.2, 2.99, 3.3, 3.45, 3.1, 3.55, 3.2, 3.4):
        members = select_neighbourhood({7: d}, members, 3.0, 0.5)
        history.append(7 in members)
    assert history == [False, False, True, True, True, True, True, True, False, False, False]


def test_k_nearest_with_hysteresis_on_the_ranking():
    d = {1: 1.0, 2: 2.0, 3: 1.8, 4: 0.5}
    assert select_neighbourhood(d, set(), 3.0, 0.5, max_neighbours=2) == {4, 1}
    # members 1 and 2 rank 0.7 and 1.7 (margin 0.3); robot 3 at 1.8 does not displace robot 2 at 2.0 ...
    assert select_neighbourhood({1: 1.0, 2: 2.0, 3: 1.8}, {1, 2}, 3.0, 0.5, 2, rank_margin=0.3) == {1, 2}
    # ... but it does once it is nearer by more than the margin
    assert select_neighbourhood({1: 1.0, 2: 2.0, 3: 1.6}, {1, 2}, 3.0, 0.5, 2, rank_margin=0.3) == {1, 3}
    assert select_neighbourhood({1: 1.0, 2: 2.0, 3: 1.8}, {1, 2}, 3.0, 0.5, 2) == {1, 3}  # no margin: plain nearest
    # equal distances: the lower id wins, every time
    assert select_neighbourhood({5: 1.0, 3: 1.0, 9: 1.0}, set(), 3.0, 0.0, max_neighbours=2) == {3, 5}
    assert select_neighbourhood(d, set(), 3.0, 0.5, max_neighbours=0) == {1, 2, 3, 4}  # 0: no cap


def test_standing_robots_take_no_place_of_the_k():
    d = {1: 1.0, 2: 2.0, 3: 1.8, 4: 0.5}
    # robot 4 (held as standing: an obstacle to the planner) does not push robot 3 out of the two places
    assert select_neighbourhood(d, set(), 3.0, 0.5, max_neighbours=2, uncounted={4}) == {1, 3, 4}
    # it still joins and leaves by the radius with hysteresis
    assert select_neighbourhood({**d, 4: 3.4}, {4}, 3.0, 0.5, 2, uncounted={4}) == {1, 3, 4}
    assert select_neighbourhood({**d, 4: 3.6}, {4}, 3.0, 0.5, 2, uncounted={4}) == {1, 3}
    assert select_neighbourhood({**d, 4: 3.2}, set(), 3.0, 0.5, 2, uncounted={4}) == {1, 3}


def test_changes_and_bad_arguments():
    assert changes({1, 2, 3}, {2, 3, 4, 5}) == ([4, 5], [1])
    for args in ((0.0, 0.5, 0), (3.0, -0.1, 0), (3.0, 0.5, -1), (3.0, 0.5, 1, -0.1)):
        with pytest.raises(ValueError, match="radius must be > 0"):
            select_neighbourhood({1: 1.0}, set(), *args)
