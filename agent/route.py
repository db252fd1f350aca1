"""A route round the obstacles: the goal the planner is given while its own goal lies behind one.

SVBP-MPC looks `horizon x dt` seconds ahead and is pulled straight at its goal. When an obstacle (a wall, or a
standing robot held along its last plan) lies across that straight line and the way round is longer than the
horizon reaches, every particle's plan that starts round it ends farther from the goal than one that stops in
front of it: the planner stalls there, a local minimum of its cost. The route gives the planner a goal it can
reach: a point on the shortest grid path round the obstacles, as far along as the robot sees straight and the
horizon reaches. Where the goal is in plain sight, the goal itself. Not in the paper (its scenes have no goal
behind a standing obstacle); the common pairing of a local planner with a global path (docs/agent.md, "Routes").

Pure numpy and two numba kernels (Dijkstra on the grid and the walk down it, well under a millisecond; `warm_up`
compiles or loads them), no I/O. Shapes: the grid `(H, W)` of cells `cell` m wide over the bounds; rows are y,
columns x.
"""

from __future__ import annotations

import heapq
import math

import numpy as np
from numba import njit

from runtime.problem import Obstacles

Point = tuple[float, float]


@njit(cache=True, nogil=True)
def distance_field(free: np.ndarray, gi: int, gj: int, cell: float) -> np.ndarray:
    """Shortest 8-connected path length (m) from every free cell to cell (gi, gj), inf where none leads: Dijkstra
    with a binary heap, `(H, W) bool -> (H, W)`."""
    h, w = free.shape
    d = np.full((h, w), np.inf)
    d[gi, gj] = 0.0
    heap = [(0.0, gi, gj)]
    while heap:
        dist, i, j = heapq.heappop(heap)
        if dist > d[i, j]:
            continue
        for dy in range(-1, 2):
            for dx in range(-1, 2):
                a, b = i + dy, j + dx
                if (dy or dx) and 0 <= a < h and 0 <= b < w and free[a, b]:
                    nd = dist + cell * (math.sqrt(2.0) if dy and dx else 1.0)
                    if nd < d[a, b]:
                        d[a, b] = nd
                        heapq.heappush(heap, (nd, a, b))
    return d


@njit(cache=True, nogil=True)
def descend(dist: np.ndarray, i: int, j: int) -> np.ndarray:
    """The cells `(P, 2)` (row, column) from (i, j) down `dist` to its minimum: each step to the lowest of the 8
    neighbours, while that is lower."""
    h, w = dist.shape
    cells = [(i, j)]
    while True:
        best_a, best_b, here = -1, -1, dist[i, j]
        for dy in range(-1, 2):
            for dx in range(-1, 2):
                a, b = i + dy, j + dx
                if (dy or dx) and 0 <= a < h and 0 <= b < w and dist[a, b] < here:
                    best_a, best_b, here = a, b, dist[a, b]
        if best_a < 0:
            break
        i, j = best_a, best_b
        cells.append((i, j))
    out = np.empty((len(cells), 2), np.int64)
    for k in range(len(cells)):
        out[k, 0], out[k, 1] = cells[k]
    return out


def warm_up() -> None:
    """Compile (first run after an install) or load from numba's cache the route's kernels."""
    free = np.ones((2, 2), np.bool_)
    descend(distance_field(free, 0, 0, 0.1), 1, 1)


class Router:
    """Shortest 8-connected grid paths to a goal round obstacles grown by `clearance` (cells whose centre has a
    signed distance below it are blocked), over `bounds` = (x0, x1, y0, y1). The distance field from the goal is
    kept until the goal or the obstacles change, so a control step with the same ones costs one path walk."""

    def __init__(self, bounds: tuple[float, float, float, float], clearance: float, cell: float = 0.05) -> None:
        x0, x1, y0, y1 = bounds
        if not (x1 > x0 and y1 > y0 and cell > 0 and clearance >= 0):
            raise ValueError(f"router needs bounds x0 < x1, y0 < y1 and cell > 0, got {bounds}, {cell}")
        self.x0, self.y0, self.cell, self.clearance = x0, y0, cell, clearance
        self.shape = (max(math.ceil((y1 - y0) / cell), 1), max(math.ceil((x1 - x0) / cell), 1))
        ys = y0 + (np.arange(self.shape[0]) + 0.5) * cell
        xs = x0 + (np.arange(self.shape[1]) + 0.5) * cell
        self.centres = np.stack(np.meshgrid(xs, ys), -1)  # H W 2 (x, y)
        self._key: tuple | None = None
        self._masks: dict[tuple, np.ndarray] = {}  # one obstacle's (center, half, radius) -> its blocked cells
        self.blocked = np.zeros(self.shape, bool)  # H W
        self.dist = np.full(self.shape, np.inf)  # H W: path length to the goal in m (inf: unreachable)

    def covers(self, p: Point) -> bool:
        """Whether `p` lies on the grid."""
        h, w = self.shape
        return 0 <= p[0] - self.x0 < w * self.cell and 0 <= p[1] - self.y0 < h * self.cell

    def _cells(self, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The (row, column) of the cell of each point `(n, 2)`, clipped to the grid: two `(n,)` int arrays."""
        i = np.clip(((pts[:, 1] - self.y0) / self.cell).astype(int), 0, self.shape[0] - 1)
        j = np.clip(((pts[:, 0] - self.x0) / self.cell).astype(int), 0, self.shape[1] - 1)
        return i, j

    def _index(self, p: Point) -> tuple[int, int]:
        i, j = self._cells(np.asarray([p], float))
        return int(i[0]), int(j[0])

    def _update(self, obstacles: Obstacles, goal: Point) -> None:
        key = (goal, obstacles.center.tobytes(), obstacles.half.tobytes(), obstacles.radius.tobytes())
        if key == self._key:
            return
        self._key = key
        self.blocked = np.zeros(self.shape, bool)
        if len(self._masks) > 512:  # obstacles come and go (neighbours that creep): forget the old ones
            self._masks.clear()
        obstacles = obstacles.astype(np.float64)
        for c, h, r in zip(*obstacles, strict=True):
            one = (*c.tolist(), *h.tolist(), float(r))
            mask = self._masks.get(one)
            if mask is None:
                single = Obstacles(c[None], h[None], r[None])
                mask = self._masks[one] = single.signed_distance(self.centres)[..., 0] < self.clearance  # H W
            self.blocked |= mask
        gi = self._index(goal)
        if self.blocked[gi] and len(obstacles):
            # a goal in the grown obstacles (next to a held robot or a wall): open the disc round it out to where
            # the cells are free, away from the nearest obstacle (its cells stay off the obstacle itself while the
            # goal lies in the outer half of the clearance), so that the paths lead to it and it can come in sight
            s = float(obstacles.signed_distance(np.asarray(goal, float)).min())
            reach = self.clearance - s + self.cell
            self.blocked &= np.linalg.norm(self.centres - np.asarray(goal, float), axis=-1) > reach  # H W
        free = ~self.blocked
        free[gi] = True  # a goal inside the obstacles themselves is still where the paths lead
        self.dist = distance_field(free, gi[0], gi[1], float(self.cell))

    def _clear(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Whether the straight segment a -> b crosses no blocked cell (sampled at half a cell)."""
        n = max(int(np.hypot(*(b - a)) / (0.5 * self.cell)), 1)
        return not self.blocked[self._cells(a + (b - a) * np.linspace(0.0, 1.0, n + 1)[:, None])].any()

    def path(self, obstacles: Obstacles, start: Point, goal: Point) -> np.ndarray:
        """The grid path from `start` down the distance field to `goal`: cell centres `(P, 2)`, the goal last;
        `(0, 2)` when no path leads there (the start walled in)."""
        self._update(obstacles, goal)
        i, j = self._index(start)
        if not math.isfinite(self.dist[i, j]):
            near = np.argwhere(np.isfinite(self.dist))
            if not self.blocked[i, j] or not len(near):  # a free start no path leaves: the goal is walled in
                return np.zeros((0, 2))
            # a start in a blocked cell (on the grown obstacle): leave by the nearest cell a path leads from
            i, j = near[np.argmin(np.abs(near - (i, j)).sum(-1))]
        cells = descend(self.dist, int(i), int(j))  # P 2: down to the goal's cell (distance 0)
        pts = self.centres[cells[:, 0], cells[:, 1]]  # P 2
        return np.vstack([pts, np.asarray(goal, float)[None]])

    def waypoint(self, obstacles: Obstacles, position: Point, goal: Point, reach: float) -> Point:
        """The planner's goal: `goal` when the straight line to it is clear (or no path leads there); otherwise
        the farthest point of the grid path, at most `reach` m along it, that the robot sees straight."""
        p, g = np.asarray(position, float), np.asarray(goal, float)
        self._update(obstacles, goal)
        if self._clear(p, g):
            return goal
        route = self.path(obstacles, position, goal)
        if len(route) < 2:
            return goal
        along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(route, axis=0).T))])  # P
        for q in route[1 : int(np.searchsorted(along, reach, side="right"))][::-1]:  # the farthest in sight
            if self._clear(p, q):
                return float(q[0]), float(q[1])
        return float(route[0][0]), float(route[0][1])
