"""SVBP and PBP against closed-form marginals of Gaussian MRFs (BP is exact on trees), and multi-modality."""

import numpy as np
import pytest
import torch

from runtime import GaussianMixture, infer
from tests.gaussian_mrf import CHAIN, TREE, gaussian_mrf

GRAPHS = {"chain": (CHAIN, 5), "tree": (TREE, 6)}


def _moments(beliefs, num_nodes, weighted=False):
    means = np.stack([beliefs.mean(s, weighted=weighted).numpy() for s in range(num_nodes)])
    stds = np.stack([beliefs.particles[s].std(0).numpy() for s in range(num_nodes)])
    return means, stds


@pytest.mark.parametrize("weighting", ["belief", "density"])
@pytest.mark.parametrize("name", sorted(GRAPHS))
def test_svbp_corrected_weighting_matches_exact_marginals(name, weighting):
    """With importance-corrected messages, SVBP means are within 0.1 std and stds within 25 % of exact BP."""
    edges, n = GRAPHS[name]
    g, mean, std = gaussian_mrf(edges, n, dim=2, seed=3)
    b = infer(g, "svbp", num_particles=50, iterations=300, seed=0, weighting=weighting, dtype=torch.float64)
    m, s = _moments(b, n)
    assert np.abs(m - mean).max() / std.min() < 0.1
    ratio = s / std
    assert ratio.min() > 0.75 and ratio.max() < 1.25, ratio


@pytest.mark.parametrize("name", sorted(GRAPHS))
def test_pbp_means_match_exact_marginals(name):
    """PBP's weighted means are within 0.35 std of exact BP; resampling narrows its particle spread."""
    edges, n = GRAPHS[name]
    g, mean, std = gaussian_mrf(edges, n, dim=2, seed=3)
    b = infer(g, "pbp", num_particles=100, iterations=60, seed=0, dtype=torch.float64)
    m, s = _moments(b, n, weighted=True)
    assert (np.abs(m - mean) / std).max() < 0.35
    # The known weakness of resampling PBP (recorded in docs/runtime.md): the particle cloud is too narrow.
    assert (s / std).mean() < 0.75


@pytest.mark.parametrize("name", sorted(GRAPHS))
def test_uniform_weighting_is_over_confident_on_the_exact_graphs(name):
    """On the same chain and tree as the exact-marginal tests, equal-weight messages give narrower particle
    clouds than the exact marginals and than the importance-corrected weighting (measured: 0.83 vs 0.91)."""
    edges, n = GRAPHS[name]
    g, _, std = gaussian_mrf(edges, n, dim=2, seed=3)
    ratio = {}
    for w in ("belief", "uniform"):
        b = infer(g, "svbp", num_particles=50, iterations=300, seed=0, weighting=w, dtype=torch.float64)
        ratio[w] = (_moments(b, n)[1] / std).mean()
    assert ratio["uniform"] < 0.87
    assert ratio["uniform"] < ratio["belief"] - 0.05, ratio


def test_uniform_weighting_is_over_confident():
    """The paper's equal-weight messages count each neighbour's belief twice: stds shrink below the exact ones
    and below those of the importance-corrected weighting on the same graph and particles."""
    g, _, std = gaussian_mrf(TREE, 6, dim=2, seed=3, coupling=(1.5, 3.0))
    ratios = {}
    for w in ("belief", "uniform"):
        b = infer(g, "svbp", num_particles=50, iterations=300, seed=0, weighting=w, dtype=torch.float64)
        ratios[w] = (_moments(b, 6)[1] / std).mean()
    assert ratios["uniform"] < 0.85
    assert ratios["uniform"] < ratios["belief"] - 0.08, ratios


def test_bimodal_unary_keeps_both_modes():
    """A node with a two-mode unary (and a neighbour) keeps SVBP particles in both modes."""
    from runtime import FactorGraph, GaussianPairwise, gaussian

    g = FactorGraph()
    g.add_node("x", 2, GaussianMixture([[-3.0, 0.0], [3.0, 0.0]], cov=0.25), init=(-1.0, 1.0))
    g.add_node("y", 2, gaussian([0.0, 2.0], 25.0))
    g.add_edge("x", "y", GaussianPairwise(2, [0.0, 2.0], 0.1))
    b = infer(g, "svbp", num_particles=50, iterations=300, seed=1)
    xs = b.particles["x"][:, 0]
    left, right = int((xs < -1.5).sum()), int((xs > 1.5).sum())
    assert left >= 12 and right >= 12, (left, right)
    # Both modes are also where the particles sit: near -3 and +3, not smeared between.
    assert abs(float(xs[xs < 0].mean()) + 3.0) < 0.3 and abs(float(xs[xs > 0].mean()) - 3.0) < 0.3


def test_density_weighting_picks_good_estimates_under_clutter():
    """On a cluttered localization chain, density-corrected weights find the robots where belief weights of
    not-yet-converged particles do not (the 1/m correction assumes the particles already follow the belief).
    Without resets (the setting this was measured in; resets, on by default now, rescue belief weighting here)."""
    from runtime import DistancePairwise, FactorGraph

    gen = torch.Generator().manual_seed(3)
    pos = torch.tensor([[2.0, 2.0], [3.0, 2.5], [3.5, 3.4], [4.4, 3.8], [5.0, 4.6], [5.8, 5.2]])
    g = FactorGraph()
    for s in range(6):
        means = torch.cat([pos[s : s + 1], torch.rand(2, 2, generator=gen) * 8.0])
        g.add_node(s, 2, GaussianMixture(means, cov=0.1), init=(0.0, 8.0))
    for s in range(5):
        g.add_edge(s, s + 1, DistancePairwise(float((pos[s] - pos[s + 1]).norm())))
    err = {}
    for w in ("belief", "density"):
        b = infer(g, "svbp", num_particles=50, iterations=100, seed=0, weighting=w, step_size=0.1, reset_every=0)
        err[w] = float(torch.stack([(b.estimate(s) - pos[s]).norm() for s in range(6)]).mean())
    assert err["density"] < 0.3
    assert err["density"] < err["belief"], err
