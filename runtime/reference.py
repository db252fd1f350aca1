"""The readable torch forms of the planning arithmetic: the reference the fused kernels are tested against.

The planner (`runtime.mpc`) runs only the fused numba kernels of `runtime.fused`; this module gathers, under one
name, the plain differentiable torch forms that say what those kernels compute. Tests compare the kernels with
them (and with autograd through them, and with finite differences):

| kernel (`runtime.fused`) | reference here |
|---|---|
| `rollout_unary` (rollout) | `Dynamics.rollout` and `Dynamics.maps` (`runtime.dynamics`) |
| `unary_kernel`, `rollout_unary` (cost, gradient) | `unary_cost`, `signed_distance` (paper Eq. 11) + autograd |
| `swarm_messages`, `robot_messages` (coefficients) | `coefficients` |
| `collision_kernel`, `_collide` (messages, gradients) | `collision_log_psi` (paper Eq. 12), logsumexp + autograd |
| `stein_move` (Stein direction, Adam) | `svgd_direction`, `median_bandwidth` (paper Eq. 6), `ascent_step` |

Nothing here is on the production path; it is written for reading, not speed.
"""

from __future__ import annotations

import torch

from runtime.costs import collision_log_psi, signed_distance, unary_cost
from runtime.dynamics import DoubleIntegrator, SingleIntegrator, make_dynamics
from runtime.errors import GraphError
from runtime.kernels import median_bandwidth, svgd_direction
from runtime.optim import ascent_step


def coefficients(log_total: torch.Tensor, log_from_receiver: torch.Tensor, weighting: str) -> torch.Tensor:
    """Log coefficients c^j of a sender's particles in its message to a receiver: `(..., M), (..., M) -> (..., M)`.

    `log_total` = log phi_t + sum_u log m_{u->t} and `log_from_receiver` = log m_{s->t}, both at t's particles;
    "uniform" (the paper) divides the receiver's own message out of t's belief, "belief" keeps only the importance
    correction 1 / m_{s->t} (docs/architecture.md). Normalized over the sender's particles: a message is defined up to
    a constant, and without this the constants of a loopy, fully connected graph grow without bound (log m would
    overflow in ~50 iterations). Normalized, log m is a log-average of psi in [-sum_k alpha_k, 0], and 0 (to
    rounding) where no pair is near.
    """
    if weighting == "belief":
        return torch.log_softmax(-log_from_receiver, -1)
    if weighting == "uniform":
        return torch.log_softmax(log_total - log_from_receiver, -1)
    raise GraphError(f"weighting must be 'uniform' or 'belief', got {weighting!r}")


__all__ = [
    "DoubleIntegrator",
    "SingleIntegrator",
    "ascent_step",
    "coefficients",
    "collision_log_psi",
    "make_dynamics",
    "median_bandwidth",
    "signed_distance",
    "svgd_direction",
    "unary_cost",
]
