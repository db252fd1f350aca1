"""Functional ascent steps for particle updates: a plain step and Adam, over lists of tensors.

Written out (not torch.optim) so the optimizer state is part of the inference state and can be shifted, copied or
reset per particle, as MPC warm starts and particle resets need.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from runtime.errors import GraphError

OPTIMIZERS = ("adam", "sgd")


class AdamState(NamedTuple):
    m: list[torch.Tensor]
    v: list[torch.Tensor]
    t: int


def adam_init(params: list[torch.Tensor]) -> AdamState:
    return AdamState([torch.zeros_like(p) for p in params], [torch.zeros_like(p) for p in params], 0)


def ascent_step(
    params: list[torch.Tensor],
    directions: list[torch.Tensor],
    state: AdamState | None,
    optimizer: str,
    lr: float,
    betas: tuple[float, float] = (0.9, 0.999),
    eps: float = 1e-8,
) -> tuple[list[torch.Tensor], AdamState | None]:
    """Move every parameter along its ascent direction; returns the new parameters and optimizer state."""
    if optimizer == "sgd":
        return [p + lr * d for p, d in zip(params, directions, strict=True)], state
    if optimizer != "adam":
        raise GraphError(f"optimizer must be one of {OPTIMIZERS}, got {optimizer!r}")
    if state is None:
        state = adam_init(params)
    b1, b2 = betas
    t = state.t + 1
    c1 = 1 - b1**t
    c2 = 1 - b2**t
    m, v, new = [], [], []
    for p, d, mi, vi in zip(params, directions, state.m, state.v, strict=True):
        # Fresh moment tensors (the caller may hold the old state), updated in place after one allocation each.
        mi = torch.lerp(mi, d, 1 - b1)  # b1 m + (1 - b1) d
        vi = (vi * b2).addcmul_(d, d, value=1 - b2)
        denom = (vi / c2).sqrt_().add_(eps)
        new.append(torch.addcdiv(p, mi, denom, value=lr / c1))
        m.append(mi)
        v.append(vi)
    return new, AdamState(m, v, t)
