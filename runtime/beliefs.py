"""What inference returns, and what every inference method shares: particle initialization and input checks."""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping
from dataclasses import dataclass, field

import torch

from runtime.errors import GraphError
from runtime.graph import CompiledGraph, FactorGraph


@dataclass
class Beliefs:
    """Particle beliefs of every node.

    particles[name]: `(N, dim)`; log_weights[name]: `(N,)` normalized log weights w = phi * prod m (paper Eq. 2);
    `estimate(name)`: the highest-weight particle `(dim,)`.
    """

    particles: dict[Hashable, torch.Tensor]
    log_weights: dict[Hashable, torch.Tensor]
    method: str
    iterations: int
    converged: bool = False
    info: dict = field(default_factory=dict)

    def estimate(self, name: Hashable) -> torch.Tensor:
        if name not in self.particles:
            raise GraphError(f"no node {name!r} in these beliefs")
        return self.particles[name][int(torch.argmax(self.log_weights[name]))]

    def weights(self, name: Hashable) -> torch.Tensor:
        return self.log_weights[name].exp()

    def mean(self, name: Hashable, weighted: bool = False) -> torch.Tensor:
        """Particle mean `(dim,)`; `weighted=True` uses the belief weights instead of equal weights."""
        x = self.particles[name]
        if weighted:
            return (self.weights(name).unsqueeze(-1) * x).sum(0)
        return x.mean(0)


def _sample_init(node, n: int, gen: torch.Generator, dtype: torch.dtype) -> torch.Tensor:
    spec = node.init
    if spec is None:
        return torch.randn(n, node.dim, generator=gen, dtype=dtype)
    if callable(spec):
        return torch.as_tensor(spec(n, gen, dtype), dtype=dtype)
    if isinstance(spec, tuple) and len(spec) == 3 and spec[0] == "normal":
        mean = torch.as_tensor(spec[1], dtype=dtype)
        std = torch.as_tensor(spec[2], dtype=dtype)
        return mean + std * torch.randn(n, node.dim, generator=gen, dtype=dtype)
    if isinstance(spec, tuple) and len(spec) == 2:
        low = torch.as_tensor(spec[0], dtype=dtype)
        high = torch.as_tensor(spec[1], dtype=dtype)
        return low + (high - low) * torch.rand(n, node.dim, generator=gen, dtype=dtype)
    raise GraphError(
        f"node {node.name!r}: init must be (low, high), ('normal', mean, std), a callable or None, got {spec!r}"
    )


def initial_particles(
    graph: FactorGraph,
    cg: CompiledGraph,
    n: int,
    init: Mapping | None,
    gen: torch.Generator,
    dtype: torch.dtype,
) -> list[torch.Tensor]:
    """One `(G, N, dim)` particle tensor per dimension group, from `init` or each node's init spec."""
    init = dict(init or {})
    unknown = [k for k in init if k not in graph.nodes]
    if unknown:
        raise GraphError(f"init has particles for unknown node(s) {unknown!r}")
    per_node = []
    for name in cg.names:
        node = graph.nodes[name]
        if name in init:
            x = torch.as_tensor(init[name])
            if x.shape != (n, node.dim):
                raise GraphError(
                    f"init[{name!r}] has shape {tuple(x.shape)}, expected ({n}, {node.dim}) (num_particles, dim)"
                )
            x = x.to(dtype).clone()
        else:
            x = _sample_init(node, n, gen, dtype)
            if x.shape != (n, node.dim):
                raise GraphError(f"init of node {name!r} gave shape {tuple(x.shape)}, expected ({n}, {node.dim})")
        if not bool(torch.isfinite(x).all()):
            raise GraphError(f"initial particles of node {name!r} contain NaN or inf")
        per_node.append(x)
    return [torch.stack([per_node[i] for i in ids.tolist()]) for _, ids in cg.dim_groups]


def check_potentials(graph: FactorGraph, cg: CompiledGraph, xs: list[torch.Tensor]) -> None:
    """Evaluate every potential once, unbatched, and say which one returns a wrong shape or NaN."""
    n = xs[0].shape[1]

    def particles(name):
        g, slot = cg.node_slot[cg.names.index(name)]
        return xs[g][slot].detach()

    for name, node in graph.nodes.items():
        try:
            out = node.log_unary(particles(name))
        except Exception as exc:
            raise GraphError(f"log_unary of node {name!r} failed on input of shape ({n}, {node.dim}): {exc}") from exc
        if not isinstance(out, torch.Tensor) or out.shape != (n,):
            shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
            raise GraphError(f"log_unary of node {name!r} returned {shape}, expected shape ({n},)")
        if bool(torch.isnan(out).any()):
            raise GraphError(f"log_unary of node {name!r} returned NaN")
    for e in graph.edges:
        xa, xb = particles(e.a), particles(e.b)
        try:
            out = e.log_pairwise(xa.unsqueeze(1), xb.unsqueeze(0))
        except Exception as exc:
            raise GraphError(f"log_pairwise of edge ({e.a!r}, {e.b!r}) failed: {exc}") from exc
        if not isinstance(out, torch.Tensor) or out.shape != (n, n):
            shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
            raise GraphError(
                f"log_pairwise of edge ({e.a!r}, {e.b!r}) returned {shape} for inputs ({n}, 1, {xa.shape[-1]}) "
                f"and (1, {n}, {xb.shape[-1]}), expected shape ({n}, {n})"
            )
        if bool(torch.isnan(out).any()):
            raise GraphError(f"log_pairwise of edge ({e.a!r}, {e.b!r}) returned NaN")


def check_finite(cg: CompiledGraph, log_belief: torch.Tensor, what: str = "log belief") -> None:
    """Raise naming the first node whose log belief became NaN (a potential or its gradient misbehaved)."""
    if not bool(torch.isnan(log_belief).any()):
        return
    name = cg.names[int(torch.nonzero(torch.isnan(log_belief).any(-1))[0])]
    raise GraphError(f"{what} of node {name!r} is NaN: a potential returned NaN or -inf everywhere")


def normalize_log_weights(log_belief: torch.Tensor) -> torch.Tensor:
    """log_softmax over particles; a node whose particles all have log belief -inf gets equal weights."""
    lw = torch.log_softmax(log_belief, dim=-1)
    if bool(torch.isnan(lw).any()):
        lw = torch.where(torch.isnan(lw), torch.full_like(lw, -math.log(lw.shape[-1])), lw)
    return lw


def to_beliefs(cg: CompiledGraph, xs: list[torch.Tensor], log_weights: torch.Tensor, method: str, **kw) -> Beliefs:
    particles = {}
    weights = {}
    for v, name in enumerate(cg.names):
        g, slot = cg.node_slot[v]
        particles[name] = xs[g][slot].detach().clone()
        weights[name] = log_weights[v].detach().clone()
    return Beliefs(particles, weights, method, **kw)
