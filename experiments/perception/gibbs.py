"""Ground-truth marginals by Metropolis-within-Gibbs on the joint MRF, vectorized over chains and colour classes.

The joint density is p(x) ∝ prod_s phi_s(x_s) prod_(s,t) psi_st(x_s, x_t) with isotropic Gaussian-mixture unaries.
Nodes of one colour of a proper graph colouring are conditionally independent given the rest, so a sweep updates a
whole colour class of every chain in one batched step. Each update is one Metropolis-Hastings move drawn from a
50/50 mixture of two kernels, each of which leaves the conditional invariant on its own:
- an independence proposal from the node's own unary mixture, accepted with the ratio of the pairwise terms only
  (phi cancels against the proposal), which lets a node jump between far-apart modes in one move;
- a Gaussian random walk, accepted with the ratio of the full conditional, which explores inside a mode.
After each sweep one neighbourhood (a node and its neighbours, in turn) is redrawn jointly from its unaries and
accepted on the pairwise terms: that move lets a group of robots leave a consistently misplaced joint mode, which
single-site moves only escape after thousands of sweeps.

Convergence checks, in `SampleSet.diagnostics` per node: the chains are split into two halves started differently
(half A from the unaries, half B uniformly over the map), and `halves_mmd2` is the MMD^2 between the halves;
`drift_mmd2` is the MMD^2 between all chains at half the sweeps and at the end, which catches what the halves
cannot: both halves equally far from a mode that takes long to fill (a group of robots consistently displaced: on
an 8-robot chain at clutter 16, 400 sweeps were 0.059 off 6400 at the worst node while the halves agreed within
0.004). Next to them, the MMD^2 of `floor_n` samples of one half against the other (the noise level a perfect
`floor_n`-particle set would reach).

Pure torch; `cached_ground_truth` is the one function that touches files (an .npz per instance).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from experiments.perception.mmd import median_sq_bandwidth, mmd2_unbiased
from experiments.perception.problem import Instance, PerceptionError


@dataclass(frozen=True)
class GibbsSettings:
    chains: int = 1000  # total; two halves of chains/2 with different starts
    # every sweep updates every node once; the final state of each chain is one sample. 300-400 sweeps left some
    # cluttered 8-robot graphs unmixed (a displaced joint mode under-weighted; drift check below), 3000 do not
    sweeps: int = 3000
    rw_std: float = 0.3
    p_independent: float = 0.5
    floor_n: int = 50
    block_moves: bool = True  # one neighbourhood redraw per sweep (see `_block_move`)

    def __post_init__(self) -> None:
        if self.chains < 4 or self.chains % 2:
            raise PerceptionError(f"gibbs chains must be an even number >= 4, got {self.chains!r}")
        if self.sweeps < 1:
            raise PerceptionError(f"gibbs sweeps must be >= 1, got {self.sweeps!r}")
        if not (self.rw_std > 0 and 0 <= self.p_independent <= 1):
            raise PerceptionError("gibbs rw_std must be > 0 and p_independent in [0, 1]")


def sq_norm(d: torch.Tensor) -> torch.Tensor:
    """||d||^2 over a tiny last axis, summed per coordinate (torch reduces a size-2 axis several times slower)."""
    out = None
    for c in d.unbind(-1):
        out = c * c if out is None else out + c * c
    return out


class DistanceFactors:
    """Range factors log psi_e = -alpha (||x_a - x_b|| - L_e)^2, the same formula as `runtime.DistancePairwise`.

    `__call__(xa, xb, idx)`: xa, xb `(..., E', D)` at the ends of the edges `idx (E',)` -> `(..., E')`.
    """

    def __init__(self, lengths: torch.Tensor, alpha: float):
        self.lengths = lengths
        self.alpha = float(alpha)

    def __call__(self, xa: torch.Tensor, xb: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        r = torch.sqrt(sq_norm(xa - xb)) - self.lengths[idx]  # ... E'
        return -self.alpha * r * r


@dataclass(frozen=True)
class MixtureMRF:
    """A pairwise MRF with isotropic Gaussian-mixture unaries.

    means `(V, K, D)`, log_w `(V, K)` normalized (-inf pads), variance: the shared component variance,
    edges `(E, 2)` long, log_pairwise(xa, xb, idx): `(..., E', D), (..., E', D), (E',) -> (..., E')` for the
    edges `idx` (see `DistanceFactors`).
    """

    means: torch.Tensor
    log_w: torch.Tensor
    variance: float
    edges: torch.Tensor
    log_pairwise: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
    box: tuple[float, float] = (0.0, 8.0)  # where half B of the chains starts (uniform)

    @property
    def num_nodes(self) -> int:
        return self.means.shape[0]

    def log_unary(self, x: torch.Tensor, nodes: torch.Tensor | None = None) -> torch.Tensor:
        """log phi_v(x_v) of the nodes `nodes` (default all): `(C, V', D) -> (C, V')`."""
        mu, lw = (self.means, self.log_w) if nodes is None else (self.means[nodes], self.log_w[nodes])
        d = x.shape[-1]
        sq = sq_norm(x.unsqueeze(-2) - mu)  # C V' K
        norm = -0.5 * d * math.log(2 * math.pi * self.variance)
        return torch.logsumexp(lw - (0.5 / self.variance) * sq, dim=-1) + norm  # C V'

    def log_joint(self, x: torch.Tensor) -> torch.Tensor:
        """Unnormalized log p of full configurations: `(C, V, D) -> (C,)`."""
        a, b = self.edges[:, 0], self.edges[:, 1]
        idx = torch.arange(self.edges.shape[0])
        return self.log_unary(x).sum(-1) + self.log_pairwise(x[:, a], x[:, b], idx).sum(-1)

    def sample_unary(self, c: int, gen: torch.Generator, nodes: torch.Tensor | None = None) -> torch.Tensor:
        """`c` independent draws of the unary mixtures of `nodes` (default all): `(c, V', D)`."""
        mu, lw = (self.means, self.log_w) if nodes is None else (self.means[nodes], self.log_w[nodes])
        v, _, d = mu.shape
        cdf = lw.exp().cumsum(-1)  # V' K
        u = torch.rand(v, c, generator=gen, dtype=cdf.dtype) * cdf[:, -1:]  # V' c
        comp = torch.searchsorted(cdf, u).clamp_max(mu.shape[1] - 1).T  # c V'
        centre = mu[torch.arange(v), comp]  # c V' D
        return centre + math.sqrt(self.variance) * torch.randn(c, v, d, generator=gen, dtype=mu.dtype)


def instance_mrf(inst: Instance) -> MixtureMRF:
    """The MRF of a localization instance, with the same potentials as `problem.build_graph`."""
    mu, logw = inst.padded_means()
    lengths = torch.as_tensor(inst.lengths, dtype=torch.float64)
    s = inst.settings
    return MixtureMRF(
        torch.as_tensor(mu),
        torch.as_tensor(logw),
        s.variance,
        torch.as_tensor(inst.edges, dtype=torch.long).reshape(-1, 2),
        DistanceFactors(lengths, s.alpha),
        (0.0, s.map_size),
    )


def colour_classes(num_nodes: int, edges: torch.Tensor) -> list[torch.Tensor]:
    """A greedy proper colouring, as one index tensor of nodes per colour."""
    adj = [set() for _ in range(num_nodes)]
    for a, b in edges.tolist():
        adj[a].add(b)
        adj[b].add(a)
    colour = [-1] * num_nodes
    for v in sorted(range(num_nodes), key=lambda i: -len(adj[i])):
        used = {colour[u] for u in adj[v]}
        colour[v] = next(c for c in range(num_nodes) if c not in used)
    col = torch.tensor(colour)
    return [torch.nonzero(col == c).flatten() for c in range(int(col.max()) + 1)]


@dataclass(frozen=True)
class _ClassPlan:
    """One colour class: its nodes `(Vc,)`, its incident edges `(Ec,)`, their ends, which end moves, and the
    position of the moving end inside the class."""

    nodes: torch.Tensor
    edges: torch.Tensor
    a: torch.Tensor
    b: torch.Tensor
    a_moves: torch.Tensor  # Ec bool
    local: torch.Tensor  # Ec: index into nodes


def _plans(mrf: MixtureMRF) -> list[_ClassPlan]:
    plans = []
    for nodes in colour_classes(mrf.num_nodes, mrf.edges):
        where = torch.full((mrf.num_nodes,), -1, dtype=torch.long)
        where[nodes] = torch.arange(len(nodes))
        a, b = mrf.edges[:, 0], mrf.edges[:, 1]
        a_in, b_in = where[a] >= 0, where[b] >= 0
        ids = torch.nonzero(a_in | b_in).flatten()
        local = torch.where(a_in[ids], where[a[ids]], where[b[ids]])
        plans.append(_ClassPlan(nodes, ids, a[ids], b[ids], a_in[ids], local))
    return plans


def run_chains(
    mrf: MixtureMRF, x: torch.Tensor, sweeps: int, settings: GibbsSettings, gen: torch.Generator, offset: int = 0
):
    """Advance chains `x (C, V, D)` by `sweeps` sweeps; returns the final states and the acceptance rate `(V,)`.
    `offset`: sweeps already run (where the neighbourhood moves' rotation continues).

    Per colour class: propose for its nodes, evaluate the unary and the incident range factors (neighbours fixed)
    at the current and proposed positions, accept per chain and node.
    """
    plans = _plans(mrf)
    c = x.shape[0]
    accepted = x.new_zeros(mrf.num_nodes)
    x = x.clone()
    blocks = _blocks(mrf)
    for sweep in range(sweeps):
        for p in plans:
            cur = x[:, p.nodes]  # C Vc D
            vc = len(p.nodes)
            indep = torch.rand(c, vc, generator=gen, dtype=x.dtype) < settings.p_independent  # C Vc
            walk = cur + settings.rw_std * torch.randn(cur.shape, generator=gen, dtype=x.dtype)  # C Vc D
            prop = torch.where(indep.unsqueeze(-1), mrf.sample_unary(c, gen, p.nodes), walk)  # C Vc D
            log_ratio = torch.where(indep, 0.0, mrf.log_unary(prop, p.nodes) - mrf.log_unary(cur, p.nodes))  # C Vc
            if len(p.edges):
                xa, xb = x[:, p.a], x[:, p.b]  # C Ec D
                moved = prop[:, p.local]  # C Ec D
                am = p.a_moves.unsqueeze(-1)
                old = mrf.log_pairwise(xa, xb, p.edges)  # C Ec
                new = mrf.log_pairwise(torch.where(am, moved, xa), torch.where(am, xb, moved), p.edges)  # C Ec
                log_ratio = log_ratio.index_add(1, p.local, new - old)
            log_u = torch.log(torch.rand(c, vc, generator=gen, dtype=x.dtype))
            take = log_u < log_ratio  # C Vc
            x[:, p.nodes] = torch.where(take.unsqueeze(-1), prop, cur)
            accepted[p.nodes] += take.sum(0)
        if settings.block_moves:
            x = _block_move(mrf, x, blocks[(offset + sweep) % len(blocks)], gen)
    return x, accepted / (c * sweeps)


def _blocks(mrf: MixtureMRF) -> list[torch.Tensor]:
    """One block per node: the node and its neighbours."""
    nbrs = [{v} for v in range(mrf.num_nodes)]
    for a, b in mrf.edges.tolist():
        nbrs[a].add(b)
        nbrs[b].add(a)
    return [torch.tensor(sorted(n)) for n in nbrs]


def _block_move(mrf: MixtureMRF, x: torch.Tensor, block: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """Redraw a whole neighbourhood from its unaries at once; the unaries cancel, so the pairwise terms of the
    whole graph decide. Single-site moves cannot leave a joint mode in which a group of robots is consistently
    misplaced (each robot alone would break its ranges to the others); this move can."""
    c = x.shape[0]
    prop = x.clone()
    prop[:, block] = mrf.sample_unary(c, gen, block)  # C B D
    a, b = mrf.edges[:, 0], mrf.edges[:, 1]
    idx = torch.arange(mrf.edges.shape[0])
    log_ratio = (mrf.log_pairwise(prop[:, a], prop[:, b], idx) - mrf.log_pairwise(x[:, a], x[:, b], idx)).sum(-1)
    take = torch.log(torch.rand(c, generator=gen, dtype=x.dtype)) < log_ratio  # C
    return torch.where(take[:, None, None], prop, x)


@dataclass
class SampleSet:
    """Ground-truth samples `(M, V, D)` (halves A then B), per-node bandwidths `(V,)` and the diagnostics."""

    samples: torch.Tensor
    bandwidth: torch.Tensor
    diagnostics: dict

    def node(self, v: int) -> torch.Tensor:
        return self.samples[:, v]


def sample(mrf: MixtureMRF, settings: GibbsSettings, seed: int = 0) -> SampleSet:
    """Draw ground-truth samples of every node's marginal, with the two-halves convergence check."""
    gen = torch.Generator().manual_seed(int(seed))
    half = settings.chains // 2
    lo, hi = mrf.box
    start_a = mrf.sample_unary(half, gen)
    start_b = lo + (hi - lo) * torch.rand(start_a.shape, generator=gen, dtype=start_a.dtype)
    first = settings.sweeps // 2
    mid, acc_a = run_chains(mrf, torch.cat([start_a, start_b]), first, settings, gen)  # C V D
    x, acc_b = run_chains(mrf, mid, settings.sweeps - first, settings, gen, offset=first)  # C V D
    acc = (acc_a * first + acc_b * (settings.sweeps - first)) / settings.sweeps
    v = mrf.num_nodes
    bandwidth = torch.stack([median_sq_bandwidth(x[:, i]) for i in range(v)])  # V
    halves = [mmd2_unbiased(x[:half, i], x[half:, i], bandwidth[i]) for i in range(v)]
    drift = [mmd2_unbiased(mid[:, i], x[:, i], bandwidth[i]) for i in range(v)]
    floor = [mmd2_unbiased(x[half : half + settings.floor_n, i], x[:half, i], bandwidth[i]) for i in range(v)]
    diagnostics = {
        "settings": asdict(settings),
        "seed": int(seed),
        "halves_mmd2": halves,
        "drift_mmd2": drift,
        "floor_mmd2": floor,
        "acceptance": acc.tolist(),
    }
    return SampleSet(x, bandwidth, diagnostics)


def cached_ground_truth(
    inst: Instance, settings: GibbsSettings, cache_dir: str | Path | None, seed: int | None = None
) -> tuple[SampleSet, bool]:
    """Ground truth of `inst`, from `cache_dir/<instance key>-<gibbs key>.npz` when present (then `True`).

    The key hashes the generator settings, the instance seed and the Gibbs settings, so any change recomputes.
    Files are written to a temporary name and renamed, so an interrupted sweep never leaves a broken entry.
    """
    seed = inst.seed if seed is None else seed
    gkey = _stable_key({"gibbs": asdict(settings), "seed": int(seed)})
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"{inst.key()}-{gkey}.npz"
        if path.exists():
            try:
                with np.load(path, allow_pickle=False) as f:
                    diag = json.loads(str(f["diagnostics"]))
                    return SampleSet(torch.from_numpy(f["samples"]), torch.from_numpy(f["bandwidth"]), diag), True
            except (OSError, ValueError, KeyError) as exc:
                raise PerceptionError(f"ground-truth cache file {path} is unreadable ({exc}); delete it") from exc
    result = sample(instance_mrf(inst), settings, seed)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".npz.tmp")
        os.close(fd)
        with open(tmp, "wb") as fh:
            np.savez(
                fh,
                samples=result.samples.numpy(),
                bandwidth=result.bandwidth.numpy(),
                diagnostics=np.array(json.dumps(result.diagnostics)),
            )
        os.replace(tmp, path)
    return result, False


def _stable_key(obj: dict) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()[:12]
