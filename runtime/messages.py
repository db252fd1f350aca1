"""Particle BP messages in log space (paper Eq. 4), batched over every directed message of a graph.

With the neighbour t's current particles x_t^j as samples, the message into s at its particle x_s^i is

    log m_{t->s}(x_s^i) = logsumexp_j [ c_{t->s}^j + log psi_ts(x_t^j, x_s^i) ]

and the two weightings differ only in the coefficients c (detached: they are not a function of x_s):
- "uniform" (the paper): equal proposal weights, c^j = log phi_t(x_t^j) + sum_{u in rho(t)\\s} log m_{u->t}(x_t^j)
  - log M (normalized over j: constants grow without bound on loopy graphs otherwise). Because x_t^j
  already follow t's belief, this counts that belief twice (over-confident).
- "belief" (importance-corrected): the belief of t is the proposal, so phi_t prod_{u != s} m_{u->t} / W_t reduces
  to 1 / m_{s->t}(x_t^j): c^j = log_softmax_j(-log m_{s->t}(x_t^j)). Exact in the limit on trees, once the
  particles follow the belief.
- "density" (our extension): the proposal W_t is the particles' own kernel density estimate q_t, so
  c^j = log_softmax_j(log phi_t + sum_{u != s} log m_{u->t} - log q_t). It equals "uniform" for uniformly spread
  particles and tends to "belief" as they converge, so it stays right while particles are still far from the belief
  (early iterations, particles stuck in clutter modes).

Shapes: V nodes, E edges (2E directed messages), N particles. Message values live at the receiver's particles.
"""

from __future__ import annotations

import math

import torch

from runtime.errors import GraphError
from runtime.graph import CompiledGraph

WEIGHTINGS = ("belief", "uniform", "density")


def eval_unary(cg: CompiledGraph, xs: list[torch.Tensor]) -> torch.Tensor:
    """log phi at every particle of every node: `(V, N)`."""
    outs = [ug.fn(xs[ug.dim_group][ug.slots]) for ug in cg.unary_groups]  # each U N
    return torch.cat(outs)[cg.unary_perm]


def eval_pairwise(cg: CompiledGraph, xs: list[torch.Tensor], detach: str | None = None) -> list[torch.Tensor]:
    """log psi between every particle pair of every edge, one `(E_g, N_a, N_b)` tensor per edge group.

    `detach="a"` stops gradients into the first node of each edge (for messages a -> b), `"b"` into the second.
    """
    out = []
    for g in cg.edge_groups:
        xa = xs[g.a_group][g.a_slots]  # E N Da
        xb = xs[g.b_group][g.b_slots]  # E N Db
        if detach == "a":
            xa = xa.detach()
        elif detach == "b":
            xb = xb.detach()
        out.append(g.fn(xa.unsqueeze(2), xb.unsqueeze(1)))  # E N N   [e, j over a, i over b]
    return out


def incoming(cg: CompiledGraph, log_msgs: torch.Tensor) -> torch.Tensor:
    """Sum of log messages into each node at its particles: `(2E, N) -> (V, N)`."""
    total = log_msgs.new_zeros((cg.num_nodes, log_msgs.shape[-1]))
    return total.index_add(0, cg.dst, log_msgs)


def coefficients(
    cg: CompiledGraph,
    log_phi: torch.Tensor,
    log_msgs: torch.Tensor,
    weighting: str,
    log_density: torch.Tensor | None = None,
) -> torch.Tensor:
    """Log weight of each sender particle in each directed message: `(2E, N)` at the sender's particles.

    `log_density` `(V, N)`: the particles' own density estimate, needed by the "density" weighting.
    """
    if cg.num_messages == 0:
        return log_msgs
    back = log_msgs[cg.rev]  # 2E N: m_{s->t} at t's particles
    if weighting == "belief":
        return torch.log_softmax(-back, dim=-1)
    if weighting in ("uniform", "density"):
        s = incoming(cg, log_msgs)  # V N
        c = log_phi[cg.src] + s[cg.src] - back
        if weighting == "uniform":
            # Normalized over the sender's particles (instead of - log M): a message is defined up to a constant,
            # and on loopy graphs unnormalized constants grow every iteration until log m overflows.
            return torch.log_softmax(c, dim=-1)
        if log_density is None:
            raise GraphError("the 'density' weighting needs the particles' log density")
        return torch.log_softmax(c - log_density[cg.src], dim=-1)
    raise GraphError(f"weighting must be one of {WEIGHTINGS}, got {weighting!r}")


def pass_messages(
    cg: CompiledGraph,
    coeff: torch.Tensor,
    fwd: list[torch.Tensor],
    bwd: list[torch.Tensor] | None = None,
) -> torch.Tensor:
    """New log messages `(2E, N)` from sender coefficients and the pairwise log potentials of each group.

    `fwd` feeds the a -> b messages and `bwd` the b -> a messages (the same tensors when no gradient is needed).
    """
    bwd = fwd if bwd is None else bwd
    parts = []
    for g, pf, pb in zip(cg.edge_groups, fwd, bwd, strict=True):
        c_ab = coeff[g.offset : g.offset + g.size]  # E Na
        c_ba = coeff[g.offset + g.size : g.offset + 2 * g.size]  # E Nb
        parts.append(torch.logsumexp(c_ab.unsqueeze(2) + pf, dim=1))  # E Nb: into b
        parts.append(torch.logsumexp(c_ba.unsqueeze(1) + pb, dim=2))  # E Na: into a
    if not parts:
        return coeff
    return torch.cat(parts)


def sweep(
    cg: CompiledGraph,
    log_phi: torch.Tensor,
    log_msgs: torch.Tensor,
    pairwise: list[torch.Tensor],
    weighting: str,
    sweeps: int,
    tol: float = 1e-6,
    log_density: torch.Tensor | None = None,
) -> torch.Tensor:
    """Synchronous message sweeps on a fixed particle set (no gradients), until the messages stop changing."""
    for _ in range(sweeps):
        new = pass_messages(cg, coefficients(cg, log_phi, log_msgs, weighting, log_density), pairwise)
        # Messages are defined up to a constant: compare after centring.
        delta = (new - new.mean(-1, keepdim=True)) - (log_msgs - log_msgs.mean(-1, keepdim=True))
        log_msgs = new
        if new.numel() == 0 or float(delta.abs().max()) < tol:
            break
    return log_msgs


def log_particle_density(cg: CompiledGraph, xs: list[torch.Tensor]) -> torch.Tensor:
    """Kernel density estimate of each node's own particles at those particles, `(V, N)` (log, unnormalized).

    Uses the median-heuristic RBF kernel exp(-d^2 / h) of the Stein update; constants cancel in the weights.
    """
    from runtime.kernels import rbf_kernel

    parts = []
    for x in xs:
        k, _ = rbf_kernel(x.detach())  # G N N
        parts.append(torch.log(k.mean(-1)))  # G N
    order = torch.cat([ids for _, ids in cg.dim_groups])
    out = torch.cat(parts)
    return out[torch.argsort(order)]


def initial_messages(cg: CompiledGraph, xs: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Uniform starting messages `(2E, N)` (log 0) and equal log weights `(V, N)`."""
    n = xs[0].shape[1]
    return xs[0].new_zeros((cg.num_messages, n)), xs[0].new_full((cg.num_nodes, n), -math.log(n))


def final_messages(
    cg: CompiledGraph, xs: list[torch.Tensor], log_msgs: torch.Tensor, weighting: str, sweeps: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Message sweeps at a final particle set; returns the messages and the log beliefs `(V, N)`."""
    with torch.no_grad():
        log_phi = eval_unary(cg, xs)
        pairwise = eval_pairwise(cg, xs)
        density = log_particle_density(cg, xs) if weighting == "density" else None
        log_msgs = sweep(cg, log_phi, log_msgs, pairwise, weighting, sweeps, log_density=density)
        return log_msgs, log_phi + incoming(cg, log_msgs)
