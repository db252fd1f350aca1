"""Linear robot dynamics for planning: double integrator (the paper's simulation) and single integrator (the MBots).

Both are linear, so a rollout over a horizon is a linear map of the flattened control sequence. Each model
exposes three views of the same map:

- `rollout(x0, u)`: the readable one, `(..., S), (..., T, 2) -> (..., T+1, S)` states, differentiable by autograd;
- `maps(T)`: dense matrices such that, with controls flattened to `(..., 2T)` in time-major order (u_0x, u_0y,
  u_1x, ...), positions `(..., 2(T+1)) = x0 @ P0 + u @ PU` and velocities `(..., 2T) = x0 @ V0 + u @ VU`
  (O(T^2); the GaBP baseline and the tests use it);
- the one-step recurrence x' = A x + B u, which the fused planning kernels run forward and backward in O(T)
  (`runtime.fused.rollout_unary`), is `runtime.problem.step_model` (numpy, for the torch-free planner).

Velocities are what the velocity cost and bound see, T of them: the double integrator's v_1..v_T, the single
integrator's commanded u_0..u_{T-1}. Pure torch, no state.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from runtime.errors import GraphError
from runtime.problem import dynamics_kind


class LinearMaps(NamedTuple):
    p0: torch.Tensor  # S 2(T+1)
    pu: torch.Tensor  # 2T 2(T+1)
    v0: torch.Tensor  # S 2Tv
    vu: torch.Tensor  # 2T 2Tv
    vel_offset: int  # time index of the first velocity (1 for the double integrator's v_1, 0 for u_0)


def _check(x0: torch.Tensor, u: torch.Tensor, state_dim: int) -> None:
    if x0.shape[-1] != state_dim:
        raise GraphError(f"start state must end in {state_dim} (got shape {tuple(x0.shape)})")
    if u.dim() < 2 or u.shape[-1] != 2:
        raise GraphError(f"controls must have shape (..., T, 2), got {tuple(u.shape)}")


@dataclass(frozen=True)
class DoubleIntegrator:
    """State [px, py, vx, vy], control = acceleration, exact zero-order hold:
    p' = p + dt v + dt^2/2 u, v' = v + dt u."""

    dt: float = 0.1
    state_dim: int = 4

    def __post_init__(self) -> None:
        if not self.dt > 0:
            raise GraphError(f"dt must be > 0, got {self.dt!r}")

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        p, v = x[..., :2], x[..., 2:]
        return torch.cat([p + self.dt * v + 0.5 * self.dt**2 * u, v + self.dt * u], -1)

    def rollout(self, x0: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        _check(x0, u, 4)
        dt = self.dt
        v = x0[..., None, 2:] + dt * torch.cumsum(u, -2)  # ... T 2: v_1..v_T
        v_all = torch.cat([x0[..., None, 2:].expand_as(v[..., :1, :]), v], -2)  # ... T+1 2
        dp = dt * v_all[..., :-1, :] + 0.5 * dt**2 * u  # ... T 2
        p = torch.cat([x0[..., None, :2], x0[..., None, :2] + torch.cumsum(dp, -2)], -2)  # ... T+1 2
        return torch.cat([p, v_all], -1)

    def position(self, x: torch.Tensor) -> torch.Tensor:
        return x[..., :2]

    def velocity(self, x: torch.Tensor) -> torch.Tensor:
        return x[..., 2:]

    def maps(self, horizon: int, dtype: torch.dtype = torch.float32) -> LinearMaps:
        t, dt = horizon, self.dt
        k = torch.arange(t + 1, dtype=torch.float64)[:, None]  # T+1 1
        j = torch.arange(t, dtype=torch.float64)[None, :]  # 1 T
        # p_k = p_0 + k dt v_0 + sum_{j<k} dt^2 (k - j - 1/2) u_j ;  v_k = v_0 + sum_{j<k} dt u_j
        bp = torch.where(j < k, dt**2 * (k - j - 0.5), torch.zeros((), dtype=torch.float64))  # T+1 T
        bv = torch.where(j < k, torch.full((), dt, dtype=torch.float64), torch.zeros((), dtype=torch.float64))[
            1:
        ]  # T T (v_1..v_T)
        eye = torch.eye(2, dtype=torch.float64)
        pu = torch.kron(bp, eye).T  # 2T 2(T+1)
        vu = torch.kron(bv, eye).T  # 2T 2T
        p0 = torch.zeros(4, 2 * (t + 1), dtype=torch.float64)
        v0 = torch.zeros(4, 2 * t, dtype=torch.float64)
        for c in range(2):
            p0[c, c::2] = 1.0
            p0[2 + c, c::2] = dt * k[:, 0]
            v0[2 + c, c::2] = 1.0
        return LinearMaps(p0.to(dtype), pu.to(dtype), v0.to(dtype), vu.to(dtype), 1)


@dataclass(frozen=True)
class SingleIntegrator:
    """State [px, py], control = velocity (the real MBots): p' = p + dt u."""

    dt: float = 0.25
    state_dim: int = 2

    def __post_init__(self) -> None:
        if not self.dt > 0:
            raise GraphError(f"dt must be > 0, got {self.dt!r}")

    def step(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return x + self.dt * u

    def rollout(self, x0: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        _check(x0, u, 2)
        return torch.cat([x0[..., None, :], x0[..., None, :] + self.dt * torch.cumsum(u, -2)], -2)

    def position(self, x: torch.Tensor) -> torch.Tensor:
        return x

    def velocity(self, x: torch.Tensor) -> torch.Tensor:
        raise GraphError("a single integrator's velocity is its control")

    def maps(self, horizon: int, dtype: torch.dtype = torch.float32) -> LinearMaps:
        t, dt = horizon, self.dt
        k = torch.arange(t + 1, dtype=torch.float64)[:, None]
        j = torch.arange(t, dtype=torch.float64)[None, :]
        bp = torch.where(j < k, torch.full((), dt, dtype=torch.float64), torch.zeros((), dtype=torch.float64))  # T+1 T
        eye = torch.eye(2, dtype=torch.float64)
        pu = torch.kron(bp, eye).T  # 2T 2(T+1)
        vu = torch.eye(2 * t, dtype=torch.float64)  # velocities are the controls
        p0 = torch.zeros(2, 2 * (t + 1), dtype=torch.float64)
        for c in range(2):
            p0[c, c::2] = 1.0
        v0 = torch.zeros(2, 2 * t, dtype=torch.float64)
        return LinearMaps(p0.to(dtype), pu.to(dtype), v0.to(dtype), vu.to(dtype), 0)


Dynamics = DoubleIntegrator | SingleIntegrator


def make_dynamics(name: str, dt: float) -> Dynamics:
    """`"double"` (acceleration control) or `"single"` (velocity control)."""
    return DoubleIntegrator(dt) if dynamics_kind(name) == "double" else SingleIntegrator(dt)
