"""Seeded multi-robot localization instances (paper section V) and the factor graph they define.

An instance is N robots at random positions in a square map, connected by range edges, each observing its own
position as an equal-weight Gaussian mixture: one component at the true position plus clutter components with
uniform means, assigned at random across robots. Edges carry the measured (true) range.

Graph shapes (`ProblemSettings.shape`):
- "range" (default): placement follows the reference generator's idea (a random walk: each new robot lands 1 to
  `radius` metres from a robot already placed, at least `min_dist` from every other, no robot with more than
  `max_neighbours` neighbours); edges = all pairs closer than `radius`, so the graph usually has loops.
- fixed topologies, edges = exactly those of the shape (`shape_edges`), whatever the distances of other pairs:
  "chain" (0-1-2-...), "tree" (binary: the parent of i is (i-1)//2), "spider" (hub 0 with three legs, node i on
  leg (i-1) % 3; the paper's 7-node anchor graph), "loop" (a cycle), "grid" (2 rows x nodes/2 columns, with loops).
  Trees (chain, tree, spider) are placed by a random walk along the shape's edges (each child 1 to `radius` metres
  from its parent, at least `min_dist` from every robot); loops on a jittered circle, grids on a jittered rotated
  lattice, each edge shorter than `radius` and every pair at least `min_dist` apart.
The graph is connected by construction; `validate` checks it anyway. The robot positions depend on the seed (and
shape) only; the clutter on the seed and the number of clutter components, so a sweep over clutter keeps the same
robots.

Pure numpy/torch: no I/O.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass

import numpy as np
import torch

from experiments.errors import ExperimentError


class PerceptionError(ExperimentError):
    """Base of every error raised by the perception experiment (bad settings, bad instances, bad files)."""


SHAPES = ("range", "chain", "tree", "spider", "loop", "grid")
_MIN_NODES = {"range": 2, "chain": 2, "tree": 2, "spider": 4, "loop": 3, "grid": 4}


@dataclass(frozen=True)
class ProblemSettings:
    """Everything that, with a seed, fixes an instance."""

    nodes: int = 8
    clutter: int = 0  # total clutter components, spread at random over the robots
    map_size: float = 8.0
    radius: float = 2.0  # communication radius: "range" links robots closer than this; other shapes: edges < it
    min_dist: float = 1.0
    max_neighbours: int = 4
    variance: float = 0.1  # every mixture component is N(mu, variance I)
    alpha: float = 1.0  # log psi = -alpha (||x_s - x_t|| - L_st)^2
    shape: str = "range"  # one of SHAPES (module docstring)

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise PerceptionError(f"shape must be one of {', '.join(SHAPES)}, got {self.shape!r}")
        if isinstance(self.nodes, bool) or not isinstance(self.nodes, int) or self.nodes < 2:
            raise PerceptionError(f"nodes must be an int >= 2, got {self.nodes!r}")
        if self.nodes < _MIN_NODES[self.shape]:
            raise PerceptionError(f"a {self.shape} needs nodes >= {_MIN_NODES[self.shape]}, got {self.nodes}")
        if self.shape == "grid" and self.nodes % 2:
            raise PerceptionError(f"a grid (2 rows) needs an even number of nodes, got {self.nodes}")
        if isinstance(self.clutter, bool) or not isinstance(self.clutter, int) or self.clutter < 0:
            raise PerceptionError(f"clutter must be an int >= 0, got {self.clutter!r}")
        for name in ("map_size", "radius", "variance", "alpha"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise PerceptionError(f"{name} must be a finite number > 0, got {value!r}")
        if not (0 <= self.min_dist < self.radius):
            raise PerceptionError(f"min_dist must be in [0, radius={self.radius}), got {self.min_dist!r}")
        if self.max_neighbours < 1:
            raise PerceptionError(f"max_neighbours must be >= 1, got {self.max_neighbours!r}")

    def key_dict(self) -> dict:
        """The settings as hashed into keys; the default shape is left out, so keys made before shapes existed
        (cached ground truths, sweep records) stay valid."""
        d = asdict(self)
        if d["shape"] == "range":
            del d["shape"]
        return d

    def key(self, seed: int) -> str:
        """A short stable hash of these settings and the seed: the cache key of an instance."""
        blob = json.dumps({"settings": self.key_dict(), "seed": int(seed)}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Instance:
    """One localization problem. positions `(V, 2)`, edges `(E, 2)` (a < b), lengths `(E,)`,
    means: one `(K_v, 2)` array per robot (row 0 is the true position)."""

    settings: ProblemSettings
    seed: int
    positions: np.ndarray
    edges: np.ndarray
    lengths: np.ndarray
    means: tuple[np.ndarray, ...]

    @property
    def num_nodes(self) -> int:
        return self.positions.shape[0]

    def key(self) -> str:
        return self.settings.key(self.seed)

    def padded_means(self) -> tuple[np.ndarray, np.ndarray]:
        """Mixture means padded to the largest K: `(V, K, 2)` and log weights `(V, K)` (-inf on padding)."""
        kmax = max(m.shape[0] for m in self.means)
        v = self.num_nodes
        mu = np.zeros((v, kmax, 2))
        logw = np.full((v, kmax), -np.inf)
        for i, m in enumerate(self.means):
            mu[i, : m.shape[0]] = m
            logw[i, : m.shape[0]] = -math.log(m.shape[0])
        return mu, logw


def _range_edges(pos: np.ndarray, radius: float) -> np.ndarray:
    d = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)  # V V
    a, b = np.nonzero(np.triu(d < radius, k=1))
    return np.stack([a, b], axis=1).astype(np.int64)


def _place(settings: ProblemSettings, rng: np.random.Generator) -> np.ndarray | None:
    s = settings
    pos = [rng.uniform(0.0, s.map_size, size=2)]
    degree = [0]
    for _ in range(s.nodes - 1):
        for _attempt in range(200):
            open_ids = [i for i, d in enumerate(degree) if d < s.max_neighbours]
            if not open_ids:
                return None
            parent = open_ids[int(rng.integers(len(open_ids)))]
            angle = rng.uniform(0.0, 2 * math.pi)
            r = rng.uniform(max(s.min_dist, 1e-3), s.radius)
            cand = pos[parent] + r * np.array([math.cos(angle), math.sin(angle)])
            if not bool(np.all((cand >= 0) & (cand <= s.map_size))):
                continue
            d = np.linalg.norm(np.asarray(pos) - cand, axis=1)
            if bool((d < s.min_dist).any()):
                continue
            near = np.nonzero(d < s.radius)[0]
            if len(near) > s.max_neighbours or any(degree[i] >= s.max_neighbours for i in near):
                continue
            for i in near:
                degree[i] += 1
            pos.append(cand)
            degree.append(len(near))
            break
        else:
            return None
    return np.asarray(pos)


def shape_edges(shape: str, nodes: int) -> np.ndarray:
    """The edges `(E, 2)` (a < b, sorted) of a fixed topology with `nodes` nodes (not "range": that one depends
    on the positions)."""
    n = nodes
    if shape == "chain":
        pairs = [(i, i + 1) for i in range(n - 1)]
    elif shape == "tree":
        pairs = [((i - 1) // 2, i) for i in range(1, n)]
    elif shape == "spider":
        pairs = [(0 if i <= 3 else i - 3, i) for i in range(1, n)]
    elif shape == "loop":
        pairs = [(i, i + 1) for i in range(n - 1)] + [(0, n - 1)]
    elif shape == "grid":
        cols = n // 2
        pairs = [(r * cols + c, r * cols + c + 1) for r in range(2) for c in range(cols - 1)]
        pairs += [(c, cols + c) for c in range(cols)]
    else:
        raise PerceptionError(f"shape_edges needs one of {', '.join(SHAPES[1:])}, got {shape!r}")
    ProblemSettings(nodes=n, shape=shape)  # the node-count checks, with their messages
    return np.asarray(sorted(pairs), dtype=np.int64).reshape(-1, 2)


def _spaced(pos: np.ndarray, settings: ProblemSettings) -> bool:
    """Inside the map and every pair at least min_dist apart."""
    s = settings
    if not bool(np.all((pos >= 0) & (pos <= s.map_size))):
        return False
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(len(pos)) * 1e9
    return float(d.min()) >= s.min_dist


def _place_tree(settings: ProblemSettings, edges: np.ndarray, rng: np.random.Generator) -> np.ndarray | None:
    """A random walk along a tree's edges (parents have lower indices): child 1 to radius m from its parent."""
    s = settings
    parent = {int(b): int(a) for a, b in edges}
    margin = min(2.0, s.map_size / 4)
    pos = [rng.uniform(margin, s.map_size - margin, size=2)]
    for i in range(1, s.nodes):
        for _attempt in range(200):
            angle = rng.uniform(0.0, 2 * math.pi)
            r = rng.uniform(max(s.min_dist, 1e-3), s.radius)
            cand = pos[parent[i]] + r * np.array([math.cos(angle), math.sin(angle)])
            if not bool(np.all((cand >= 0) & (cand <= s.map_size))):
                continue
            if bool((np.linalg.norm(np.asarray(pos) - cand, axis=1) < s.min_dist).any()):
                continue
            pos.append(cand)
            break
        else:
            return None
    return np.asarray(pos)


def _place_lattice(settings: ProblemSettings, rng: np.random.Generator) -> np.ndarray:
    """Loop: a jittered circle whose chords are ~(min_dist + radius) / 2; grid: a jittered rotated 2-row lattice
    of that spacing. Centred at a random point that keeps the shape inside the map (checked by the caller)."""
    s = settings
    n = s.nodes
    side = 0.5 * (max(s.min_dist, 1e-3) + s.radius)
    if s.shape == "loop":
        big = side / (2 * math.sin(math.pi / n))
        angles = 2 * math.pi * (np.arange(n) + rng.uniform(-0.1, 0.1, size=n)) / n + rng.uniform(0, 2 * math.pi)
        radii = big * rng.uniform(0.93, 1.07, size=n)
        local = np.stack([radii * np.cos(angles), radii * np.sin(angles)], axis=1)
    else:
        cols = n // 2
        grid = np.array([[c - (cols - 1) / 2, r - 0.5] for r in range(2) for c in range(cols)]) * side
        local = grid + rng.uniform(-0.1, 0.1, size=grid.shape) * side
        a = rng.uniform(0, 2 * math.pi)
        local = local @ np.array([[math.cos(a), math.sin(a)], [-math.sin(a), math.cos(a)]])
    reach = float(np.abs(local).max())
    lo, hi = min(reach, s.map_size / 2), max(s.map_size - reach, s.map_size / 2)
    return local + rng.uniform(lo, hi, size=2)


def _positions(settings: ProblemSettings, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray] | None:
    """One placement try: positions `(V, 2)` and edges `(E, 2)`, or None when it failed."""
    s = settings
    if s.shape == "range":
        pos = _place(s, rng)
        return None if pos is None else (pos, _range_edges(pos, s.radius))
    edges = shape_edges(s.shape, s.nodes)
    pos = _place_lattice(s, rng) if s.shape in ("loop", "grid") else _place_tree(s, edges, rng)
    if pos is None or not _spaced(pos, s):
        return None
    if float(np.linalg.norm(pos[edges[:, 0]] - pos[edges[:, 1]], axis=1).max()) >= s.radius:
        return None
    return pos, edges


def generate(settings: ProblemSettings, seed: int) -> Instance:
    """The instance fixed by `settings` and `seed` (robots from the seed, clutter from the seed and count)."""
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise PerceptionError(f"seed must be an int >= 0, got {seed!r}")
    seed = int(seed)
    # The range shape keeps its original stream (same robots as before shapes existed).
    stream = [seed, 0] if settings.shape == "range" else [seed, 0, SHAPES.index(settings.shape)]
    rng = np.random.default_rng(stream)
    for _ in range(1000):
        placed = _positions(settings, rng)
        if placed is not None:
            pos, edges = placed
            break
    else:
        raise PerceptionError(
            f"could not place {settings.nodes} robots as a {settings.shape} in a {settings.map_size} m map with "
            f"radius {settings.radius}, min distance {settings.min_dist} and at most {settings.max_neighbours} "
            "neighbours"
        )
    lengths = np.linalg.norm(pos[edges[:, 0]] - pos[edges[:, 1]], axis=1)
    crng = np.random.default_rng([seed, 1, settings.clutter])
    clutter = crng.uniform(0.0, settings.map_size, size=(settings.clutter, 2))
    owner = crng.integers(settings.nodes, size=settings.clutter)
    means = tuple(np.concatenate([pos[i : i + 1], clutter[owner == i]]) for i in range(settings.nodes))
    inst = Instance(settings, seed, pos, edges, lengths, means)
    validate(inst)
    return inst


def validate(inst: Instance) -> None:
    """Raise unless the instance is connected, inside the map and respects the spacing and degree limits."""
    s = inst.settings
    v = inst.num_nodes
    if inst.positions.shape != (v, 2) or v != s.nodes:
        raise PerceptionError(f"positions have shape {inst.positions.shape}, expected ({s.nodes}, 2)")
    adj = [[] for _ in range(v)]
    for a, b in inst.edges:
        adj[a].append(b)
        adj[b].append(a)
    seen, todo = {0}, [0]
    while todo:
        for j in adj[todo.pop()]:
            if j not in seen:
                seen.add(j)
                todo.append(j)
    if len(seen) != v:
        raise PerceptionError(f"graph is not connected: {len(seen)} of {v} robots reachable from robot 0")
    if max(len(a) for a in adj) > s.max_neighbours:
        raise PerceptionError(f"a robot has {max(len(a) for a in adj)} neighbours, at most {s.max_neighbours} allowed")
    d = np.linalg.norm(inst.positions[:, None] - inst.positions[None], axis=-1) + np.eye(v) * 1e9
    if float(d.min()) < s.min_dist:
        raise PerceptionError(f"two robots are {float(d.min()):.3f} m apart, at least {s.min_dist} m required")
    if sum(m.shape[0] - 1 for m in inst.means) != s.clutter:
        raise PerceptionError("clutter components do not add up to the requested count")
    if s.shape != "range":
        expected = shape_edges(s.shape, v)
        got = np.asarray(sorted(map(tuple, np.asarray(inst.edges).tolist())), dtype=np.int64).reshape(-1, 2)
        if got.shape != expected.shape or not np.array_equal(got, expected):
            raise PerceptionError(f"edges {got.tolist()} are not those of a {v}-node {s.shape}: {expected.tolist()}")


def node_name(i: int) -> str:
    return f"r{i}"


def build_graph(inst: Instance):
    """The runtime factor graph of `inst`: mixture unaries, range factors, uniform init over the map."""
    from runtime import DistancePairwise, FactorGraph, GaussianMixture

    s = inst.settings
    g = FactorGraph()
    for i, m in enumerate(inst.means):
        g.add_node(node_name(i), 2, GaussianMixture(m, cov=s.variance), init=(0.0, s.map_size))
    for (a, b), length in zip(inst.edges, inst.lengths, strict=True):
        g.add_edge(node_name(int(a)), node_name(int(b)), DistancePairwise(float(length), alpha=s.alpha))
    return g


def distance_log_pairwise(lengths: torch.Tensor, alpha: float):
    """Batched range factor over edges: `(..., E, D), (..., E, D) -> (..., E)`, the same formula as the runtime's."""

    def log_psi(xa: torch.Tensor, xb: torch.Tensor) -> torch.Tensor:
        r = torch.linalg.vector_norm(xa - xb, dim=-1) - lengths  # ... E
        return -alpha * r * r

    return log_psi
