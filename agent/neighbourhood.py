"""Neighbourhoods: which robots one robot exchanges full belief summaries with. Pure: no I/O, no clock.

A robot plans with (and receives every summary of) the robots near it; of the others it keeps a cheap throttled
view (`comm.far_period`) that is enough to see one come near. Membership has hysteresis, so a link does not flap
when a robot hovers at the edge of the radius:

- a robot joins when it is within `radius` (distance <= radius);
- a member stays until it is farther than `radius + hysteresis`;
- with `max_neighbours` = k > 0 the k nearest candidates are kept, where a member counts as `rank_margin` nearer
  than it is, so a newcomer displaces a member only when it is nearer by more than that margin (smaller than
  the radius hysteresis: in a crowd every distance is under a metre, and a robot on a collision course must be
  able to displace one that merely passes close);
- robots in `uncounted` (those taken to stand still: the planner avoids them as obstacles, not through the
  collision factor) join and stay by the radius alone and take none of the k places, so a dead robot does not
  push a living one out of the neighbourhood;
- a robot without a usable summary (none yet, or too old even to predict) has no distance and is no member.

Ties are broken by robot id, so the selection is a function of its inputs alone.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping


def select_neighbourhood(
    distances: Mapping[int, float],
    current: Collection[int],
    radius: float,
    hysteresis: float = 0.0,
    max_neighbours: int = 0,
    rank_margin: float = 0.0,
    uncounted: Collection[int] = (),
) -> frozenset[int]:
    """The new neighbourhood: robot ids out of `distances` (id -> distance in m, only the robots whose position is
    known), given the `current` members; `uncounted` ids take no place of the `max_neighbours`. See the module
    docstring for the rules."""
    if radius <= 0 or hysteresis < 0 or max_neighbours < 0 or rank_margin < 0:
        raise ValueError(
            "radius must be > 0, hysteresis >= 0, max_neighbours >= 0, rank_margin >= 0; got "
            f"{radius}, {hysteresis}, {max_neighbours}, {rank_margin}"
        )
    ranked, extra = [], set()
    for rid, d in distances.items():
        member = rid in current
        if d <= radius or (member and d <= radius + hysteresis):
            if rid in uncounted:
                extra.add(rid)
            else:
                ranked.append((d - rank_margin if member else d, rid))
    ranked.sort()
    if max_neighbours:
        ranked = ranked[:max_neighbours]
    return frozenset(rid for _, rid in ranked) | extra


def changes(old: Collection[int], new: Collection[int]) -> tuple[list[int], list[int]]:
    """(joined, left), each sorted."""
    return sorted(set(new) - set(old)), sorted(set(old) - set(new))


__all__ = ["changes", "select_neighbourhood"]
