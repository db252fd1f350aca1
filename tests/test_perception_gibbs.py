"""The Metropolis-within-Gibbs ground truth: known marginals, mode weights, convergence report, disk cache."""

import math

import numpy as np
import torch

from experiments.perception.gibbs import (
    GibbsSettings,
    MixtureMRF,
    cached_ground_truth,
    colour_classes,
    sample,
    sq_norm,
)
from experiments.perception.problem import ProblemSettings, generate


class GaussianFactors:
    """log psi_e = -lam/2 ||x_b - x_a - o_e||^2 (a relative-position factor), for exact Gaussian answers."""

    def __init__(self, offsets, lam):
        self.offsets = torch.as_tensor(offsets, dtype=torch.float64)  # E D
        self.lam = lam

    def __call__(self, xa, xb, idx):
        return -0.5 * self.lam * sq_norm(xb - xa - self.offsets[idx])


MU = torch.tensor([[0.0, 0.0], [1.5, -1.0], [3.0, 0.5], [2.0, 2.0]], dtype=torch.float64)
EDGES = torch.tensor([[0, 1], [1, 2], [2, 3]])
OFFSETS = [[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]


def chain_mrf(var: float, lam: float) -> MixtureMRF:
    return MixtureMRF(
        MU.unsqueeze(1), torch.zeros(4, 1, dtype=torch.float64), var, EDGES, GaussianFactors(OFFSETS, lam)
    )


def test_gaussian_chain_marginals_match_the_exact_ones():
    """On a 4-node Gaussian chain the sample means and variances match the closed-form marginals."""
    mu, edges, offsets = MU, EDGES, OFFSETS
    var, lam = 0.5, 2.0
    mrf = chain_mrf(var, lam)
    ss = sample(mrf, GibbsSettings(chains=2000, sweeps=100), seed=1)
    # Exact: per coordinate, precision J = I/var + lam * L (L the path Laplacian), h = mu/var + lam * B^T o.
    j = np.eye(4) / var
    h = mu.numpy() / var
    for (a, b), o in zip(edges.tolist(), offsets, strict=True):
        j[a, a] += lam
        j[b, b] += lam
        j[a, b] -= lam
        j[b, a] -= lam
        h[b] += lam * np.array(o)
        h[a] -= lam * np.array(o)
    cov = np.linalg.inv(j)
    mean = cov @ h  # 4 2
    x = ss.samples.numpy()  # M 4 2
    se = np.sqrt(np.diag(cov) / x.shape[0])[:, None]
    assert np.all(np.abs(x.mean(0) - mean) < 5 * se), (x.mean(0), mean)
    np.testing.assert_allclose(x.var(0), np.repeat(np.diag(cov)[:, None], 2, 1), rtol=0.1)


def test_convergence_check_flags_chains_that_have_not_mixed():
    """After too few sweeps the uniformly started half still disagrees with the other, and the chains still move
    between half the sweeps and the end (drift); after enough sweeps neither."""
    short = sample(chain_mrf(0.5, 2.0), GibbsSettings(chains=1000, sweeps=15, block_moves=False), seed=4)
    long = sample(chain_mrf(0.5, 2.0), GibbsSettings(chains=1000, sweeps=100), seed=4)
    assert max(short.diagnostics["halves_mmd2"]) > 0.05
    assert max(long.diagnostics["halves_mmd2"]) < 0.01
    assert max(short.diagnostics["drift_mmd2"]) > 0.004
    assert max(long.diagnostics["drift_mmd2"]) < 0.001


def test_mode_weights_of_a_mixture_are_reproduced():
    """A lone node with a 3:1 two-mode unary puts 75 % of its samples in the heavier mode."""
    means = torch.tensor([[[0.0, 0.0], [5.0, 5.0]]], dtype=torch.float64)
    log_w = torch.log(torch.tensor([[0.75, 0.25]], dtype=torch.float64))
    mrf = MixtureMRF(means, log_w, 0.1, torch.zeros(0, 2, dtype=torch.long), GaussianFactors(np.zeros((0, 2)), 1.0))
    ss = sample(mrf, GibbsSettings(chains=4000, sweeps=30), seed=2)
    frac = float((ss.samples[:, 0, 0] < 2.5).double().mean())
    assert abs(frac - 0.75) < 4 * math.sqrt(0.75 * 0.25 / 4000)


def test_colouring_is_proper():
    """No edge joins two nodes of one colour class, and every node has a class."""
    inst = generate(ProblemSettings(), 4)
    edges = torch.as_tensor(inst.edges)
    classes = colour_classes(8, edges)
    colour = {int(v): c for c, nodes in enumerate(classes) for v in nodes}
    assert sorted(colour) == list(range(8))
    assert all(colour[a] != colour[b] for a, b in edges.tolist())


def test_ground_truth_reports_convergence_and_is_cached(tmp_path):
    """A localization instance gets two agreeing halves, and a second call reads the identical cached samples."""
    inst = generate(ProblemSettings(clutter=4), 5)
    settings = GibbsSettings(chains=400, sweeps=100)
    first, cached = cached_ground_truth(inst, settings, tmp_path)
    assert not cached
    assert first.samples.shape == (400, 8, 2)
    assert max(first.diagnostics["halves_mmd2"]) < 0.03
    assert all(0.05 < a < 0.99 for a in first.diagnostics["acceptance"])
    again, cached = cached_ground_truth(inst, settings, tmp_path)
    assert cached
    torch.testing.assert_close(again.samples, first.samples)
    assert again.diagnostics == first.diagnostics
    _, cached = cached_ground_truth(inst, GibbsSettings(chains=400, sweeps=101), tmp_path)
    assert not cached
    assert len(list(tmp_path.glob("*.npz"))) == 2
