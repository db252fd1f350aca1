"""Seeded multi-robot localization instances (paper section V) and the factor graph they define.

An instance is N robots at random positions in a square map, connected (range edges) for a communication radius,
each observing its own position as an equal-weight Gaussian mixture: one component at the true position plus
clutter components with uniform means, assigned at random across robots. Edges carry the measured (true) range.

Placement follows the reference generator's idea (a random walk: each new robot lands 1 to `radius` metres from a
robot already placed, at least `min_dist` from every other, no robot with more than `max_neighbours` neighbours), so
the graph is connected by construction; `validate` checks it anyway. The robot positions depend on the seed only;
the clutter on the seed and the number of clutter components, so a sweep over clutter keeps the same robots.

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


@dataclass(frozen=True)
class ProblemSettings:
    """Everything that, with a seed, fixes an instance."""

    nodes: int = 8
    clutter: int = 0  # total clutter components, spread at random over the robots
    map_size: float = 8.0
    radius: float = 2.0  # communication radius: robots closer than this share a range edge
    min_dist: float = 1.0
    max_neighbours: int = 4
    variance: float = 0.1  # every mixture component is N(mu, variance I)
    alpha: float = 1.0  # log psi = -alpha (||x_s - x_t|| - L_st)^2

    def __post_init__(self) -> None:
        if isinstance(self.nodes, bool) or not isinstance(self.nodes, int) or self.nodes < 2:
            raise PerceptionError(f"nodes must be an int >= 2, got {self.nodes!r}")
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

    def key(self, seed: int) -> str:
        """A short stable hash of these settings and the seed: the cache key of an instance."""
        blob = json.dumps({"settings": asdict(self), "seed": int(seed)}, sort_keys=True)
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


def generate(settings: ProblemSettings, seed: int) -> Instance:
    """The instance fixed by `settings` and `seed` (robots from the seed, clutter from the seed and count)."""
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise PerceptionError(f"seed must be an int >= 0, got {seed!r}")
    seed = int(seed)
    rng = np.random.default_rng([seed, 0])
    for _ in range(1000):
        pos = _place(settings, rng)
        if pos is not None:
            break
    else:
        raise PerceptionError(
            f"could not place {settings.nodes} robots in a {settings.map_size} m map with radius {settings.radius}, "
            f"min distance {settings.min_dist} and at most {settings.max_neighbours} neighbours"
        )
    edges = _range_edges(pos, settings.radius)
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
