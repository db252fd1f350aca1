"""Stein Variational Belief Propagation (paper Algorithm 1, Eqs. 7 and 6) as init/step.

Each iteration, with every node's particles fixed:
1. messages are updated synchronously from the neighbours' current particles (paper Eq. 4, `runtime.messages`);
2. the score grad_{x_s} log p(x_s) = grad log phi_s + sum_t grad log m_{t->s} (paper Eq. 7) is obtained by one
   backward pass: each message is built with the sender's particles detached, so gradients reach receivers only;
3. each node moves its particles along the Stein direction (RBF kernel, median or fixed bandwidth) with a plain
   step or Adam.
Belief weights w = phi * prod m come for free from the same pass; after the last move a few message sweeps at the
final particles give the weights returned.

Tensors: V nodes, E edges, N particles; particle tensors are one `(G, N, D)` per dimension group.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, NamedTuple

import torch

from runtime import messages as msg
from runtime.beliefs import check_finite, normalize_log_weights
from runtime.errors import GraphError
from runtime.factors import pairwise_value_and_vjp, unary_value_and_grad
from runtime.graph import CompiledGraph
from runtime.kernels import svgd_direction
from runtime.optim import OPTIMIZERS, AdamState, ascent_step
from runtime.options import SteinOptions


@dataclass(frozen=True)
class SVBPOptions(SteinOptions):
    """SVBP's options: the shared Stein options (weighting, optimizer and its constants, bandwidth) and these.

    Defaults (chosen from the sweep over cluttered graphs of six shapes in docs/perception.md, "Defaults of
    `infer`"): density-corrected messages, Adam with step 0.1, and every 20 iterations the particles under 5 % of
    the best weight re-seeded next to particles drawn by belief over particle density (so into modes that hold
    fewer particles than their mass). They override the shared `SteinOptions` defaults here only; the planner's
    `MPCConfig` keeps its own (uniform weighting, step 0.05, no resets).
    """

    WEIGHTINGS: ClassVar[tuple[str, ...]] = msg.WEIGHTINGS
    OPTIMIZERS: ClassVar[tuple[str, ...]] = OPTIMIZERS

    weighting: str = "density"
    step_size: float = 0.1  # Adam's learning rate (or the plain step with optimizer="sgd")
    tol: float | None = None  # stop when no particle moved more than tol in an iteration
    final_sweeps: int = 5
    # Re-seed particles whose weight is below reset_threshold x the best weight next to high-weight particles
    # every reset_every iterations (0: never). The paper notes such particles "could be reset in practice".
    reset_every: int = 20
    reset_threshold: float = 0.05
    # where reset particles go: next to particles drawn by their belief weight ("belief"), or by belief weight
    # over the particles' own density ("importance"), i.e. to a mode that holds fewer particles than its mass
    reset_source: str = "importance"
    anneal: int = 0  # iterations over which the score's weight in the Stein direction rises from 1/anneal to 1

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.reset_every < 0 or not (0 < self.reset_threshold < 1):
            raise GraphError("reset_every must be >= 0 and reset_threshold in (0, 1)")
        if self.reset_source not in ("belief", "importance"):
            raise GraphError(f"reset_source must be 'belief' or 'importance', got {self.reset_source!r}")
        if isinstance(self.anneal, bool) or not isinstance(self.anneal, int) or self.anneal < 0:
            raise GraphError(f"anneal must be an integer >= 0 (iterations), got {self.anneal!r}")


class SVBPState(NamedTuple):
    xs: list[torch.Tensor]  # per dim group: G N D
    log_msgs: torch.Tensor  # 2E N, at the receivers' particles
    log_weights: torch.Tensor  # V N, normalized
    opt: AdamState | None
    iteration: int
    gen: torch.Generator


def _softmax_lse(c: torch.Tensor, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """softmax(c) and logsumexp(c) along `dim` with one exp pass (rows of all -inf give zeros and -inf)."""
    # clamp: a row of all -inf keeps a finite shift, so it yields zeros instead of NaN.
    top = c.amax(dim, keepdim=True).clamp_min(torch.finfo(c.dtype).min)
    e = torch.exp(c - top)
    total = e.sum(dim, keepdim=True)
    return e / total.clamp_min(torch.finfo(c.dtype).tiny), (top + torch.log(total)).squeeze(dim)


class SVBP:
    """SVBP on a compiled graph: `state = svbp.init(xs, gen)`, then `state, info = svbp.step(state)`."""

    name = "svbp"

    def __init__(self, cg: CompiledGraph, options: SVBPOptions):
        self.cg = cg
        self.opt = options

    def init(self, xs: list[torch.Tensor], gen: torch.Generator) -> SVBPState:
        log_msgs, lw = msg.initial_messages(self.cg, xs)
        return SVBPState([x.detach() for x in xs], log_msgs, lw, None, 0, gen)

    def scores(self, state: SVBPState) -> tuple[list[torch.Tensor], torch.Tensor, torch.Tensor]:
        """grad log p at every particle (paper Eq. 7), the new messages, and the log beliefs `(V, N)`.

        grad_{x_s} log m_{t->s}(x_s^i) = sum_j softmax_j(c^j + log psi(x_t^j, x_s^i)) grad_{x_s} log psi, so each
        edge group's potential is evaluated once and differentiated twice: with the a -> b softmax weights as the
        vector-Jacobian seed for the b particles, with the b -> a weights for the a particles.
        """
        cg = self.cg
        xs = state.xs
        grads = [torch.zeros_like(x) for x in xs]
        phis = []
        for ug in cg.unary_groups:
            value, grad = unary_value_and_grad(ug.fn, xs[ug.dim_group][ug.slots])  # U N, U N D
            grads[ug.dim_group] = grads[ug.dim_group].index_add(0, ug.slots, grad)
            phis.append(value)
        log_phi = torch.cat(phis)[cg.unary_perm]  # V N
        density = msg.log_particle_density(cg, xs) if self.opt.weighting == "density" else None
        coeff = msg.coefficients(cg, log_phi, state.log_msgs, self.opt.weighting, density)  # 2E N
        parts = []
        for g in cg.edge_groups:
            xa = xs[g.a_group][g.a_slots]  # E Na Da
            xb = xs[g.b_group][g.b_slots]  # E Nb Db
            p, vjp = pairwise_value_and_vjp(g.fn, xa, xb)  # E Na Nb
            c_ab = coeff[g.offset : g.offset + g.size].unsqueeze(2) + p  # E Na Nb
            c_ba = coeff[g.offset + g.size : g.offset + 2 * g.size].unsqueeze(1) + p  # E Na Nb
            w_ab, m_ab = _softmax_lse(c_ab, dim=1)  # over the a particles; E Nb: log message into b
            w_ba, m_ba = _softmax_lse(c_ba, dim=2)  # over the b particles; E Na: log message into a
            ga, gb = vjp(w_ab, w_ba)
            grads[g.b_group] = grads[g.b_group].index_add(0, g.b_slots, gb)
            grads[g.a_group] = grads[g.a_group].index_add(0, g.a_slots, ga)
            parts += [m_ab, m_ba]
        log_msgs = torch.cat(parts) if parts else state.log_msgs  # 2E N
        log_belief = log_phi + msg.incoming(cg, log_msgs)  # V N
        return grads, log_msgs, log_belief

    def step(self, state: SVBPState) -> tuple[SVBPState, dict]:
        o = self.opt
        # resets come before a move, never after the last one: a particle re-seeded at the end would be returned
        # where it was dropped, next to a copy of its source, without a Stein step to spread it
        if o.reset_every and state.iteration and state.iteration % o.reset_every == 0:
            state = self._reset(state)
        grads, log_msgs, log_belief = self.scores(state)
        check_finite(self.cg, log_belief)
        h = None if o.bandwidth == "median" else float(o.bandwidth)
        # annealing: the score's share of the Stein direction rises linearly over the first `anneal` iterations
        # while the kernel's repulsion keeps its full weight, so the particles spread over the modes first
        drive = min(1.0, (state.iteration + 1) / o.anneal) if o.anneal else 1.0
        directions, bandwidths = [], []
        for x, gr in zip(state.xs, grads, strict=True):
            d, hb = svgd_direction(x, gr * drive, h, o.bandwidth_scale)  # G N D (x 1.0 once annealed: exact)
            directions.append(d)
            bandwidths.append(hb.reshape(-1))
        new_xs, opt_state = ascent_step(state.xs, directions, state.opt, o.optimizer, o.step_size, o.betas, o.eps)
        info = {"iteration": state.iteration + 1, "bandwidth": bandwidths}
        if o.tol is not None:
            info["max_move"] = max(float((a - b).abs().max()) for a, b in zip(new_xs, state.xs, strict=True))
        lw = normalize_log_weights(log_belief)
        return SVBPState(new_xs, log_msgs, lw, opt_state, state.iteration + 1, state.gen), info

    def _reset(self, state: SVBPState) -> SVBPState:
        """Move particles far below the best weight next to particles of the same node drawn by their belief weight,
        or (`reset_source="importance"`) by belief weight over the particles' own kernel density estimate."""
        cg = self.cg
        xs = [x.clone() for x in state.xs]
        log_msgs = state.log_msgs.clone()
        lw = state.log_weights
        n = lw.shape[1]
        dead = lw < lw.max(-1, keepdim=True).values + math.log(self.opt.reset_threshold)  # V N
        if not bool(dead.any()):
            return state
        if self.opt.reset_source == "importance":  # belief / particle density: where particles are too few
            lw = lw - msg.log_particle_density(cg, xs)
            lw = lw - lw.logsumexp(-1, keepdim=True)
        src = torch.multinomial(lw.exp(), n, replacement=True, generator=state.gen)  # V N
        idx = torch.where(dead, src, torch.arange(n).expand_as(src))  # V N
        for v in range(cg.num_nodes):
            if not bool(dead[v].any()):
                continue
            g, slot = cg.node_slot[v]
            x = xs[g][slot]
            spread = x.std(0, keepdim=True).clamp_min(1e-3) * 0.1  # 1 D
            noise = torch.randn(x.shape, generator=state.gen, dtype=x.dtype) * spread
            xs[g][slot] = torch.where(dead[v].unsqueeze(-1), x[idx[v]] + noise, x)
        into = idx[cg.dst]  # 2E N
        log_msgs = torch.gather(log_msgs, 1, into)
        opt = state.opt
        if opt is not None:  # the moved particles start with fresh optimizer moments
            m = [mi.clone() for mi in opt.m]
            vv = [vi.clone() for vi in opt.v]
            for v in range(cg.num_nodes):
                g, slot = cg.node_slot[v]
                keep = (~dead[v]).unsqueeze(-1).to(m[g].dtype)
                m[g][slot] *= keep
                vv[g][slot] *= keep
            opt = AdamState(m, vv, opt.t)
        return SVBPState(xs, log_msgs, lw, opt, state.iteration, state.gen)

    def finalize(self, state: SVBPState) -> SVBPState:
        """Message sweeps at the final particles, then the belief weights w = phi * prod m."""
        log_msgs, log_belief = msg.final_messages(
            self.cg, state.xs, state.log_msgs, self.opt.weighting, self.opt.final_sweeps
        )
        check_finite(self.cg, log_belief)
        return state._replace(log_msgs=log_msgs, log_weights=normalize_log_weights(log_belief))
