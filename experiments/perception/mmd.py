"""Unbiased MMD^2 (Gretton et al. 2012) with the RBF kernel k(x, y) = exp(-||x - y||^2 / h).

h is the median of the pairwise squared distances of the ground-truth samples (no / log N, unlike the Stein
kernel's median heuristic). Particle sets are compared unweighted after dropping particles below 1 % of the
highest weight, as the paper does. Pure torch, no I/O.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from experiments.perception.problem import PerceptionError


def _sq(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared distances `(..., N, D), (..., M, D) -> (..., N, M)`, summed per coordinate (small D)."""
    out = None
    for ca, cb in zip(a.unbind(-1), b.unbind(-1), strict=True):
        diff = ca.unsqueeze(-1) - cb.unsqueeze(-2)
        out = diff * diff if out is None else out + diff * diff
    return out


def median_sq_bandwidth(y: torch.Tensor) -> torch.Tensor:
    """Median of the pairwise squared distances between distinct rows of `y (M, D)`: a 0-d tensor."""
    m = y.shape[0]
    if m < 2:
        raise PerceptionError(f"bandwidth needs at least 2 samples, got {m}")
    iu = np.triu_indices(m, k=1)
    d2 = _sq(y, y).numpy()[iu]
    return torch.tensor(max(float(np.median(d2)), 1e-12), dtype=y.dtype)


def mmd2_unbiased(x: torch.Tensor, y: torch.Tensor, h: torch.Tensor | float) -> float:
    """Unbiased MMD^2 between samples `x (N, D)` and `y (M, D)`; its expectation is 0 when both come from one law.

    With fewer than 2 rows in `x` its within-set term is undefined; the diagonal (k(x, x) = 1) is used then, which
    makes the estimate biased upwards for that case only.
    """
    if x.dim() != 2 or y.dim() != 2 or x.shape[1] != y.shape[1]:
        raise PerceptionError(f"mmd needs (N, D) and (M, D) samples, got {tuple(x.shape)} and {tuple(y.shape)}")
    n, m = x.shape[0], y.shape[0]
    if n < 1 or m < 2:
        raise PerceptionError(f"mmd needs at least 1 and 2 samples, got {n} and {m}")
    h = float(h)
    x = x.to(torch.float64)
    y = y.to(torch.float64)
    kxx = torch.exp(-_sq(x, x) / h)
    kyy = torch.exp(-_sq(y, y) / h)
    kxy = torch.exp(-_sq(x, y) / h)
    txx = 1.0 if n < 2 else float((kxx.sum() - n) / (n * (n - 1)))
    tyy = float((kyy.sum() - m) / (m * (m - 1)))
    return txx + tyy - 2.0 * float(kxy.mean())


def keep_mask(log_weights: torch.Tensor, threshold: float = 0.01) -> torch.Tensor:
    """Particles whose weight is at least `threshold` times the highest weight: `(N,) -> (N,)` bool."""
    lw = log_weights.to(torch.float64)
    return lw >= lw.max() + math.log(threshold)


class GroundTruthKernel:
    """MMD^2 against one fixed ground-truth set, with its within-set term computed once."""

    def __init__(self, y: torch.Tensor, h: torch.Tensor | float | None = None):
        self.y = y.to(torch.float64)
        self.h = float(median_sq_bandwidth(self.y) if h is None else h)
        m = self.y.shape[0]
        self.tyy = float((torch.exp(-_sq(self.y, self.y) / self.h).sum() - m) / (m * (m - 1)))

    def mmd2(self, x: torch.Tensor) -> float:
        x = x.to(torch.float64)
        n = x.shape[0]
        kxx = torch.exp(-_sq(x, x) / self.h)
        txx = 1.0 if n < 2 else float((kxx.sum() - n) / (n * (n - 1)))
        return txx + self.tyy - 2.0 * float(torch.exp(-_sq(x, self.y) / self.h).mean())
