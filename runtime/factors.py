"""Ready-made potentials, and the protocol that lets the core batch many edges or nodes into one call.

Any differentiable torch callable is a potential: `log_unary(x: (..., D)) -> (...)` and
`log_pairwise(x_a: (..., D_a), x_b: (..., D_b)) -> (...)` with broadcasting. The core evaluates nodes (edges) that
share the *same callable object* in one batched call.

Potentials with per-node or per-edge parameters (a different mixture per robot, a different measured distance per
edge) subclass `Potential`: instances with equal `batch_key()` are stacked by the class's `stack()` into one callable
whose parameters carry a leading group dimension `G`. The stacked callable receives inputs `(G, *batch, D)` and
returns `(G, *batch)`; `batch` is `(N,)` for unaries and `(N, N)` (broadcast) for pairwise potentials.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Sequence

import torch

from runtime.errors import GraphError
from runtime.kernels import sq_dists


class Potential:
    """Base class of parametrized potentials that the core can batch across nodes or edges."""

    def batch_key(self) -> Hashable:
        """Instances with equal keys can be stacked into one batched callable."""
        return (type(self),)

    @classmethod
    def stack(cls, items: Sequence[Potential]) -> Callable[..., torch.Tensor]:
        """One callable over a leading group dimension, evaluating `items[g]` on slice g."""
        raise NotImplementedError


def _group_view(param: torch.Tensor, x: torch.Tensor, trailing: int) -> torch.Tensor:
    """Reshape a `(G, *event)` parameter to broadcast against `x = (G, *batch, D)`."""
    batch_dims = x.dim() - 2
    g = param.shape[0]
    event = param.shape[1:] if trailing else ()
    return param.to(dtype=x.dtype, device=x.device).reshape(g, *([1] * batch_dims), *event)


def _quad_form(r: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """r^T P r over the last axis, `P` broadcasting as `(..., D, D)`. Small D is unrolled per entry, since
    einsum and a reduction over a tiny last axis are several times slower on CPU for these shapes."""
    d = r.shape[-1]
    if d > 4:
        return ((r.unsqueeze(-2) @ p) @ r.unsqueeze(-1)).squeeze(-1).squeeze(-1)
    comps = r.unbind(-1)
    out = None
    for i in range(d):
        for j in range(i, d):
            coef = p[..., i, j] if i == j else p[..., i, j] + p[..., j, i]
            term = coef * comps[i] * comps[j]
            out = term if out is None else out + term
    return out


class GaussianMixture(Potential):
    """log of a Gaussian mixture density: log sum_k w_k N(x; mu_k, Sigma_k).

    means `(K, D)`, weights `(K,)` (normalized here; default equal), cov: a scalar variance, `(D, D)` shared, or
    `(K, D, D)`. Mixtures with different K stack (padded with zero-weight components).
    """

    def __init__(self, means, weights=None, cov=1.0):
        means = torch.as_tensor(means, dtype=torch.float64)
        if means.dim() != 2 or means.shape[0] < 1:
            raise GraphError(f"mixture means must have shape (K, D), got {tuple(means.shape)}")
        k, d = means.shape
        if weights is None:
            weights = torch.full((k,), 1.0 / k, dtype=torch.float64)
        weights = torch.as_tensor(weights, dtype=torch.float64)
        if weights.shape != (k,) or bool((weights < 0).any()) or float(weights.sum()) <= 0:
            raise GraphError(f"mixture weights must be {k} non-negative numbers, got {tuple(weights.shape)}")
        cov = torch.as_tensor(cov, dtype=torch.float64)
        if cov.dim() == 0:
            cov = cov * torch.eye(d, dtype=torch.float64)
        if cov.dim() == 2:
            cov = cov.expand(k, d, d)
        if cov.shape != (k, d, d):
            raise GraphError(f"mixture cov must be a scalar, ({d}, {d}) or ({k}, {d}, {d}), got {tuple(cov.shape)}")
        try:
            chol = torch.linalg.cholesky(cov)
        except RuntimeError as exc:
            raise GraphError("mixture covariances must be symmetric positive definite") from exc
        self.means = means
        self.log_weights = torch.log(weights / weights.sum())
        self.precision = torch.cholesky_inverse(chol)
        logdet = 2.0 * torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)).sum(-1)
        self.log_norm = -0.5 * (d * math.log(2 * math.pi) + logdet)  # K
        self.dim = d

    def batch_key(self) -> Hashable:
        return (GaussianMixture, self.dim)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return type(self).stack([self])(x.unsqueeze(0)).squeeze(0)

    @classmethod
    def stack(cls, items: Sequence[GaussianMixture]) -> Callable[[torch.Tensor], torch.Tensor]:
        kmax = max(it.means.shape[0] for it in items)
        d = items[0].dim

        def pad(t: torch.Tensor, value: float) -> torch.Tensor:
            extra = kmax - t.shape[0]
            if extra == 0:
                return t
            filler = torch.full((extra, *t.shape[1:]), value, dtype=t.dtype)
            if t.dim() == 3:  # keep padded precisions valid (identity) so no NaN arises
                filler = torch.eye(d, dtype=t.dtype).expand(extra, d, d).clone()
            return torch.cat([t, filler])

        means = torch.stack([pad(it.means, 0.0) for it in items])  # G K D
        prec = torch.stack([pad(it.precision, 0.0) for it in items])  # G K D D
        # Isotropic components (the common case) need only |x - mu|^2 times a scalar precision.
        iso = prec[..., 0, 0]  # G K
        isotropic = bool(torch.allclose(prec, iso[..., None, None] * torch.eye(d, dtype=prec.dtype)))
        logc = torch.stack([pad(it.log_weights + it.log_norm, -math.inf) for it in items])  # G K
        return _StackedMixture(means, prec, logc, iso, isotropic)


class _StackedMixture:
    """G mixtures evaluated together; `value_and_grad` is analytic for isotropic components."""

    def __init__(self, means, prec, logc, iso, isotropic):
        self.params = (means, prec, logc, iso)
        self.isotropic = isotropic
        self.dim = means.shape[-1]
        self._cache: dict[torch.dtype, tuple[torch.Tensor, ...]] = {}

    def _typed(self, dtype):
        if dtype not in self._cache:
            self._cache[dtype] = tuple(t.to(dtype) for t in self.params)
        return self._cache[dtype]

    def _terms(self, x):
        mu, p, c, s = self._typed(x.dtype)
        g = mu.shape[0]
        flat = x.reshape(g, -1, self.dim)  # G B D
        if self.isotropic:
            maha = s.unsqueeze(1) * sq_dists(flat, mu)  # G B K
        else:
            diff = flat.unsqueeze(2) - mu.unsqueeze(1)  # G B K D
            maha = _quad_form(diff, p.unsqueeze(1))  # G B K
        return flat, c.unsqueeze(1) - 0.5 * maha  # G B K

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        _, terms = self._terms(x)
        return torch.logsumexp(terms, dim=-1).reshape(x.shape[:-1])

    def value_and_grad(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if not self.isotropic:
            return autograd_value_and_grad(self, x)
        mu, _, _, s = self._typed(x.dtype)
        flat, terms = self._terms(x)
        value = torch.logsumexp(terms, dim=-1)  # G B
        rs = torch.exp(terms - value.unsqueeze(-1)) * s.unsqueeze(1)  # G B K: responsibility x precision
        # grad = -sum_k r_k s_k (x - mu_k)
        grad = rs @ mu - rs.sum(-1, keepdim=True) * flat  # G B D
        return value.reshape(x.shape[:-1]), grad.reshape(x.shape)


def autograd_value_and_grad(fn: Callable, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """`(fn(x), grad_x sum fn(x))` by autograd: the fallback for potentials without an analytic gradient."""
    with torch.enable_grad():
        leaf = x.detach().requires_grad_(True)
        value = fn(leaf)
        (grad,) = torch.autograd.grad(value.sum(), leaf, allow_unused=True)
    return value.detach(), torch.zeros_like(x) if grad is None else grad


def unary_value_and_grad(fn: Callable, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """log phi `(G, N)` and its gradient `(G, N, D)` at particles `x (G, N, D)`."""
    if hasattr(fn, "value_and_grad"):
        return fn.value_and_grad(x)
    return autograd_value_and_grad(fn, x)


def pairwise_value_and_vjp(fn: Callable, xa: torch.Tensor, xb: torch.Tensor):
    """log psi between all particle pairs `(E, Na, Nb)`, and `vjp(seed_b, seed_a) -> (grad_a, grad_b)`.

    grad_b[e, i] = sum_j seed_b[e, j, i] d psi[e, j, i] / d xb[e, i], and grad_a[e, j] = sum_i seed_a[e, j, i]
    d psi[e, j, i] / d xa[e, j]: the two different contractions SVBP needs (messages a -> b and b -> a).
    xa `(E, Na, Da)`, xb `(E, Nb, Db)`.
    """
    if hasattr(fn, "value_and_vjp"):
        return fn.value_and_vjp(xa, xb)
    with torch.enable_grad():
        a = xa.detach().requires_grad_(True)
        b = xb.detach().requires_grad_(True)
        value = fn(a.unsqueeze(2), b.unsqueeze(1))  # E Na Nb

    def vjp(seed_b: torch.Tensor, seed_a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        gb = torch.autograd.grad(value, b, seed_b, retain_graph=True, allow_unused=True)[0]
        ga = torch.autograd.grad(value, a, seed_a, allow_unused=True)[0]
        return (torch.zeros_like(xa) if ga is None else ga, torch.zeros_like(xb) if gb is None else gb)

    return value.detach(), vjp


def gaussian(mean, cov=1.0) -> GaussianMixture:
    """log N(x; mean, cov) as a one-component mixture (so it batches with other mixtures)."""
    mean = torch.as_tensor(mean, dtype=torch.float64).reshape(1, -1)
    return GaussianMixture(mean, cov=cov)


class GaussianPairwise(Potential):
    """log psi(x_a, x_b) = -1/2 (x_b - x_a - offset)^T Lambda (x_b - x_a - offset): a relative-position factor.

    offset `(D,)` (default 0), precision Lambda: a scalar or `(D, D)`. With Gaussian unaries this makes a Gaussian
    MRF whose marginals are known in closed form.
    """

    def __init__(self, dim: int, offset=None, precision=1.0):
        self.dim = int(dim)
        offset = torch.zeros(self.dim) if offset is None else offset
        self.offset = torch.as_tensor(offset, dtype=torch.float64).reshape(self.dim)
        precision = torch.as_tensor(precision, dtype=torch.float64)
        if precision.dim() == 0:
            precision = precision * torch.eye(self.dim, dtype=torch.float64)
        if precision.shape != (self.dim, self.dim):
            raise GraphError(f"precision must be a scalar or ({dim}, {dim}), got {tuple(precision.shape)}")
        self.precision = precision

    def batch_key(self) -> Hashable:
        return (GaussianPairwise, self.dim)

    def __call__(self, xa: torch.Tensor, xb: torch.Tensor) -> torch.Tensor:
        return type(self).stack([self])(xa.unsqueeze(0), xb.unsqueeze(0)).squeeze(0)

    @classmethod
    def stack(cls, items: Sequence[GaussianPairwise]) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        offset = torch.stack([it.offset for it in items])  # G D
        prec = torch.stack([it.precision for it in items])  # G D D

        def log_psi(xa: torch.Tensor, xb: torch.Tensor) -> torch.Tensor:
            r = xb - xa - _group_view(offset, torch.broadcast_tensors(xa, xb)[0], 1)  # G ... D
            return -0.5 * _quad_form(r, _group_view(prec, r, 1))

        return log_psi


class DistancePairwise(Potential):
    """log psi(x_a, x_b) = -alpha (||x_a - x_b|| - length)^2: a measured range between two robots (paper sec. V)."""

    def __init__(self, length: float, alpha: float = 1.0):
        if not (math.isfinite(length) and length >= 0):
            raise GraphError(f"distance factor length must be a finite number >= 0, got {length!r}")
        if not (math.isfinite(alpha) and alpha > 0):
            raise GraphError(f"distance factor alpha must be a finite number > 0, got {alpha!r}")
        self.length = float(length)
        self.alpha = float(alpha)

    def batch_key(self) -> Hashable:
        return (DistancePairwise,)

    def __call__(self, xa: torch.Tensor, xb: torch.Tensor) -> torch.Tensor:
        return type(self).stack([self])(xa.unsqueeze(0), xb.unsqueeze(0)).squeeze(0)

    @classmethod
    def stack(cls, items: Sequence[DistancePairwise]) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
        length = torch.tensor([it.length for it in items], dtype=torch.float64)  # G
        alpha = torch.tensor([it.alpha for it in items], dtype=torch.float64)  # G
        return _StackedDistance(length, alpha)


class _StackedDistance:
    """G range factors evaluated together, with an analytic vector-Jacobian product."""

    def __init__(self, length: torch.Tensor, alpha: torch.Tensor):
        self.length = length
        self.alpha = alpha
        self._cache: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}

    def _params(self, dtype, shape):
        key = (dtype, shape)
        if key not in self._cache:
            self._cache[key] = (self.length.to(dtype).reshape(shape), self.alpha.to(dtype).reshape(shape))
        return self._cache[key]

    def __call__(self, xa: torch.Tensor, xb: torch.Tensor) -> torch.Tensor:
        # Per-coordinate sum (a tiny last axis reduces slowly); sqrt(. + eps): finite gradient when two
        # particles coincide.
        sq = None
        for ca, cb in zip(xa.unbind(-1), xb.unbind(-1), strict=True):
            diff = ca - cb
            sq = diff * diff if sq is None else sq + diff * diff
        dist = torch.sqrt(sq + 1e-12)  # G ...
        length, alpha = self._params(dist.dtype, (dist.shape[0],) + (1,) * (dist.dim() - 1))
        r = dist - length
        return -alpha * (r * r)

    def value_and_vjp(self, xa: torch.Tensor, xb: torch.Tensor):
        dist = torch.sqrt(sq_dists(xa, xb) + 1e-12)  # E Na Nb
        length, alpha = self._params(dist.dtype, (dist.shape[0], 1, 1))
        r = dist - length
        value = -alpha * (r * r)
        # d value / d xa[j] = -2 alpha r (xa[j] - xb[i]) / dist = -d value / d xb[i]
        coef = (2.0 * alpha) * r / dist  # E Na Nb

        def vjp(seed_b: torch.Tensor, seed_a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
            qb = seed_b * coef  # E Na Nb
            gb = qb.transpose(1, 2) @ xa - qb.sum(1).unsqueeze(-1) * xb  # E Nb D
            qa = seed_a * coef
            ga = qa @ xb - qa.sum(2).unsqueeze(-1) * xa  # E Na D
            return ga, gb

        return value, vjp
