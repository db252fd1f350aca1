"""RBF kernel, median-heuristic bandwidth and the Stein variational direction (paper Eq. 6).

All functions are batched over leading dimensions: particles are `(..., N, D)` with one independent particle set per
leading index (one per node of a graph, or one per robot). Pure tensor functions, no state.
"""

from __future__ import annotations

import math

import numpy as np
import torch


def sq_dists(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Squared Euclidean distances between every row of a and every row of b: `(..., N, D), (..., M, D) -> (..., N, M)`.

    Small D sums per coordinate (torch reduces a tiny last axis slowly); large D uses |a|^2 + |b|^2 - 2 a.b,
    which never materializes the `(N, M, D)` differences.
    """
    if a.shape[-1] <= 4:
        out = None
        for ca, cb in zip(a.unbind(-1), b.unbind(-1), strict=True):
            diff = ca.unsqueeze(-1) - cb.unsqueeze(-2)
            term = diff * diff
            out = term if out is None else out + term
        return out
    na = a.square().sum(-1)
    nb = b.square().sum(-1)
    return (na.unsqueeze(-1) + nb.unsqueeze(-2) - 2.0 * (a @ b.transpose(-1, -2))).clamp_min(0.0)


def pairwise_sq_dists(x: torch.Tensor) -> torch.Tensor:
    """Squared Euclidean distances between the particles of each set: `(..., N, D) -> (..., N, N)`."""
    return sq_dists(x, x)


def median_bandwidth(sq: torch.Tensor, floor: float = 1e-6, scale: float | np.ndarray = 1.0) -> torch.Tensor:
    """The standard median heuristic h = median(d^2) / log N (times `scale`: one number, or one per set of shape
    `...`), one per set: `(..., N, N) -> (..., 1, 1)`.

    This is the bandwidth of k(x, y) = exp(-||x - y||^2 / h) (Liu & Wang 2016), not the
    gamma = 1 / sqrt(0.5 median d^2) of the authors' public code (docs/architecture.md). `floor` keeps h positive when
    all particles of a set coincide.
    """
    n = sq.shape[-1]
    flat = sq.detach().cpu().numpy().reshape(*sq.shape[:-2], n * n)  # ... N*N
    # numpy's partition finds the median several times faster than torch.median on CPU; the little arithmetic
    # left is done in numpy too (each torch op costs more than these tiny arrays).
    k = flat.shape[-1] // 2
    h = np.maximum(scale * np.partition(flat, k, axis=-1)[..., k] / math.log(max(n, 2)), floor)  # ...
    return torch.from_numpy(np.ascontiguousarray(h[..., None, None])).to(device=sq.device, dtype=sq.dtype)


def rbf_kernel(
    x: torch.Tensor, h: torch.Tensor | float | None = None, scale: float | np.ndarray = 1.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """k(x_j, x_i) = exp(-||x_j - x_i||^2 / h) for every pair of each set.

    Returns `(K, h)` with K `(..., N, N)` and h `(..., 1, 1)`; `h=None` uses the median heuristic (times `scale`).
    """
    sq = pairwise_sq_dists(x)  # ... N N
    if h is None:
        h_t = median_bandwidth(sq, scale=scale)
    else:
        h_t = torch.as_tensor(h, dtype=x.dtype, device=x.device)
        while h_t.dim() < sq.dim():
            h_t = h_t.unsqueeze(-1)
    return torch.exp(sq * (-1.0 / h_t)), h_t


def svgd_direction(
    x: torch.Tensor, score: torch.Tensor, h: torch.Tensor | float | None = None, scale: float | np.ndarray = 1.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """The Stein variational direction gamma(x_i) of every particle (paper Eq. 6).

    gamma(x_i) = 1/N sum_j [ k(x_j, x_i) score(x_j) + grad_{x_j} k(x_j, x_i) ]
    with score = grad log p, and for the RBF kernel grad_{x_j} k(x_j, x_i) = 2/h (x_i - x_j) k(x_j, x_i).

    x, score: `(..., N, D)`; h None: the median heuristic times `scale`. Returns `(gamma (..., N, D), h (..., 1, 1))`.
    """
    n = x.shape[-2]
    k, h_t = rbf_kernel(x, h, scale)  # ... N N (symmetric)
    two_over_h = 2.0 / h_t  # ... 1 1
    # drive + repulse = K score + 2/h (x sum_j k - K x), with one matrix product
    out = k @ (score - two_over_h * x) + (two_over_h * x) * k.sum(-1, keepdim=True)  # ... N D
    return out / n, h_t
