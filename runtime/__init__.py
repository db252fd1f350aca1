"""The numerical core of steinswarm: factor graphs, PBP messages, SVBP, baselines and SVBP-MPC. No I/O.

    from runtime import FactorGraph, infer
    g = FactorGraph()
    g.add_node(name, dim, log_unary)          # log_unary(x: (..., dim)) -> (...)
    g.add_edge(a, b, log_pairwise)            # log_pairwise(x_a, x_b) -> (...), broadcasting
    beliefs = infer(g, method="svbp", num_particles=50, iterations=100, seed=0)
    beliefs.particles[name], beliefs.log_weights[name], beliefs.estimate(name)

This package imports none of agent/bridge/hw/sim_hw and does no I/O (no asyncio, sockets, LCM, files). The
generic core is torch; the planning engine (`runtime.mpc`) keeps its state in numpy arrays and runs its
arithmetic in the numba kernels of `runtime.fused` (compiled once, cached on disk by numba) without importing
torch, or in plain torch with autograd (`runtime.mpc_torch`).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

# Public names and the module that defines each. Loaded on first use (PEP 562), so that importing
# `runtime.cli` for `steinswarm --help` does not pay torch's import time.
_EXPORTS = {
    "Beliefs": "runtime.beliefs",
    "GraphError": "runtime.errors",
    "DistancePairwise": "runtime.factors",
    "GaussianMixture": "runtime.factors",
    "GaussianPairwise": "runtime.factors",
    "Potential": "runtime.factors",
    "gaussian": "runtime.factors",
    "FactorGraph": "runtime.graph",
    "infer": "runtime.infer",
}
__all__ = [
    "Beliefs",
    "DistancePairwise",
    "FactorGraph",
    "GaussianMixture",
    "GaussianPairwise",
    "GraphError",
    "Potential",
    "gaussian",
    "infer",
]

if TYPE_CHECKING:
    from runtime.beliefs import Beliefs
    from runtime.errors import GraphError
    from runtime.factors import DistancePairwise, GaussianMixture, GaussianPairwise, Potential, gaussian
    from runtime.graph import FactorGraph
    from runtime.infer import infer


def __getattr__(name: str):
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'runtime' has no attribute {name!r}")
