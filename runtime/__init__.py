"""The numerical core of steinswarm: factor graphs, PBP messages, SVBP and baselines. Pure torch, no I/O.

    from runtime import FactorGraph, infer
    g = FactorGraph()
    g.add_node(name, dim, log_unary)          # log_unary(x: (..., dim)) -> (...)
    g.add_edge(a, b, log_pairwise)            # log_pairwise(x_a, x_b) -> (...), broadcasting
    beliefs = infer(g, method="svbp", num_particles=50, iterations=100, seed=0)
    beliefs.particles[name], beliefs.log_weights[name], beliefs.estimate(name)

This package imports none of agent/bridge/hw/sim_hw and does no I/O (no asyncio, sockets, LCM, files).
"""

from runtime.beliefs import Beliefs
from runtime.errors import GraphError
from runtime.factors import DistancePairwise, GaussianMixture, GaussianPairwise, Potential, gaussian
from runtime.graph import FactorGraph
from runtime.infer import infer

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
