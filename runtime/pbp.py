"""Particle Belief Propagation baseline (paper section V "Baseline") with the same interface as SVBP.

Each iteration: Gaussian jitter on every particle, synchronous messages from the neighbours' current particles
(Eq. 4), weights w = phi * prod m (paper Eq. 2), then multinomial resampling of every node (not after the
last iteration, so the returned set carries its weights). Resampling permutes particle indices, so the stored
messages into a node are permuted with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

from runtime import messages as msg
from runtime.beliefs import check_finite, normalize_log_weights
from runtime.errors import GraphError
from runtime.graph import CompiledGraph


@dataclass(frozen=True)
class PBPOptions:
    weighting: str = "belief"
    jitter: float = 0.05  # std of the Gaussian noise added at the start of every iteration
    final_sweeps: int = 5
    resample_last: bool = False

    def __post_init__(self) -> None:
        if self.weighting not in msg.WEIGHTINGS:
            raise GraphError(f"weighting must be one of {msg.WEIGHTINGS}, got {self.weighting!r}")
        if not (math.isfinite(self.jitter) and self.jitter >= 0):
            raise GraphError(f"jitter must be a finite number >= 0, got {self.jitter!r}")


class PBPState(NamedTuple):
    xs: list[torch.Tensor]  # per dim group: G N D
    log_msgs: torch.Tensor  # 2E N
    log_weights: torch.Tensor  # V N
    iteration: int
    gen: torch.Generator


class PBP:
    """PBP on a compiled graph: `state = pbp.init(xs, gen)`, `state, info = pbp.step(state, last=False)`."""

    name = "pbp"

    def __init__(self, cg: CompiledGraph, options: PBPOptions):
        self.cg = cg
        self.opt = options

    def init(self, xs: list[torch.Tensor], gen: torch.Generator) -> PBPState:
        log_msgs, lw = msg.initial_messages(self.cg, xs)
        return PBPState([x.detach() for x in xs], log_msgs, lw, 0, gen)

    def step(self, state: PBPState, last: bool = False) -> tuple[PBPState, dict]:
        cg, o = self.cg, self.opt
        with torch.no_grad():
            xs = [x + o.jitter * torch.randn(x.shape, generator=state.gen, dtype=x.dtype) for x in state.xs]
            log_phi = msg.eval_unary(cg, xs)  # V N
            density = msg.log_particle_density(cg, xs) if o.weighting == "density" else None
            coeff = msg.coefficients(cg, log_phi, state.log_msgs, o.weighting, density)
            log_msgs = msg.pass_messages(cg, coeff, msg.eval_pairwise(cg, xs))  # 2E N
            log_belief = log_phi + msg.incoming(cg, log_msgs)  # V N
            check_finite(cg, log_belief)
            lw = normalize_log_weights(log_belief)
            ess = 1.0 / lw.exp().pow(2).sum(-1)  # V
            if not last or o.resample_last:
                xs, log_msgs, lw = self._resample(xs, log_msgs, lw, state.gen)
        state = PBPState(xs, log_msgs, lw, state.iteration + 1, state.gen)
        return state, {"iteration": state.iteration, "ess": ess}

    def _resample(self, xs, log_msgs, lw, gen):
        cg = self.cg
        n = lw.shape[1]
        idx = torch.multinomial(lw.exp(), n, replacement=True, generator=gen)  # V N
        out = []
        for gi, (_, ids) in enumerate(cg.dim_groups):
            gidx = idx[ids]  # G N
            out.append(torch.gather(xs[gi], 1, gidx.unsqueeze(-1).expand_as(xs[gi])))
        log_msgs = torch.gather(log_msgs, 1, idx[cg.dst])
        return out, log_msgs, lw.new_full(lw.shape, -math.log(n))

    def finalize(self, state: PBPState) -> PBPState:
        """Message sweeps at the final particles, then the belief weights w = phi * prod m."""
        log_msgs, log_belief = msg.final_messages(
            self.cg, state.xs, state.log_msgs, self.opt.weighting, self.opt.final_sweeps
        )
        check_finite(self.cg, log_belief)
        return state._replace(log_msgs=log_msgs, log_weights=normalize_log_weights(log_belief))
