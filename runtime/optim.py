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
    m = [b1 * mi + (1 - b1) * d for mi, d in zip(state.m, directions, strict=True)]
    v = [b2 * vi + (1 - b2) * d * d for vi, d in zip(state.v, directions, strict=True)]
    c1 = 1 - b1**t
    c2 = 1 - b2**t
    new = [p + lr * (mi / c1) / ((vi / c2).sqrt() + eps) for p, mi, vi in zip(params, m, v, strict=True)]
    return new, AdamState(m, v, t)
