"""Gaussian MRFs with closed-form marginals, the known answers the inference tests compare against."""

from __future__ import annotations

import numpy as np

from runtime import FactorGraph, GaussianPairwise, gaussian


def gaussian_mrf(edges, num_nodes: int, dim: int, seed: int = 0, coupling=(0.5, 2.0)):
    """A random Gaussian MRF on `edges` and its exact marginal means and stds `(V, dim)`.

    Unary N(mu_s, var_s I); pairwise -1/2 lambda ||x_b - x_a - o||^2. The joint is Gaussian with precision J and
    potential h; marginals are read off J^-1 (BP on a tree gives exactly these).
    """
    rng = np.random.default_rng(seed)
    g = FactorGraph()
    j = np.zeros((num_nodes * dim, num_nodes * dim))
    h = np.zeros(num_nodes * dim)
    for s in range(num_nodes):
        mu = rng.uniform(-3, 3, dim)
        var = rng.uniform(0.5, 2.0)
        g.add_node(s, dim, gaussian(mu, var), init=(-4.0, 4.0))
        sl = slice(s * dim, (s + 1) * dim)
        j[sl, sl] += np.eye(dim) / var
        h[sl] += mu / var
    for a, b in edges:
        o = rng.uniform(-1, 1, dim)
        lam = rng.uniform(*coupling)
        g.add_edge(a, b, GaussianPairwise(dim, o, lam))
        ia, ib = slice(a * dim, (a + 1) * dim), slice(b * dim, (b + 1) * dim)
        lm = lam * np.eye(dim)
        j[ia, ia] += lm
        j[ib, ib] += lm
        j[ia, ib] -= lm
        j[ib, ia] -= lm
        h[ib] += lm @ o
        h[ia] -= lm @ o
    cov = np.linalg.inv(j)
    mean = cov @ h
    return g, mean.reshape(num_nodes, dim), np.sqrt(np.diag(cov)).reshape(num_nodes, dim)


CHAIN = [(i, i + 1) for i in range(4)]  # 5 nodes
TREE = [(0, 1), (0, 2), (1, 3), (1, 4), (2, 5)]  # 6 nodes, depth 2
