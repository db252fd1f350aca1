"""The options generic SVBP (`runtime.svbp`) and the SVBP-MPC planner (`runtime.mpc`) share, checked in one place.

Both move particle sets along the Stein direction (paper Eq. 6) with messages weighted one of a few ways:
`SteinOptions` holds what they share (the message weighting, the optimizer with its step size and Adam constants,
the kernel bandwidth); `SVBPOptions` and `MPCConfig` extend it with their own settings and say which weightings
and optimizers they implement (the planner's fused kernels implement Adam only).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

from runtime.errors import GraphError


def _finite(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


@dataclass(frozen=True)
class SteinOptions:
    WEIGHTINGS: ClassVar[tuple[str, ...]] = ("belief", "uniform", "density")
    OPTIMIZERS: ClassVar[tuple[str, ...]] = ("adam", "sgd")

    weighting: str = "belief"  # sender coefficients of the messages (docs/runtime.md, "Message weightings")
    optimizer: str = "adam"
    step_size: float = 0.05  # plain step, or Adam's learning rate
    betas: tuple[float, float] = (0.9, 0.999)  # Adam's moment decays
    eps: float = 1e-8  # Adam's denominator floor
    bandwidth: str | float = "median"  # RBF kernel h: "median" (median(d^2) / log N) or a fixed number > 0
    # the median heuristic's h times this (< 1: a narrower kernel, each particle driven more by its own score and
    # less repelled by the others; the planning experiments' 0.7 from docs/planning.md); ignored for a fixed h
    bandwidth_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.weighting not in self.WEIGHTINGS:
            raise GraphError(f"weighting must be one of {self.WEIGHTINGS}, got {self.weighting!r}")
        if self.optimizer not in self.OPTIMIZERS:
            raise GraphError(f"optimizer must be one of {self.OPTIMIZERS}, got {self.optimizer!r}")
        if not (_finite(self.step_size) and self.step_size > 0):
            raise GraphError(f"step_size must be a finite number > 0, got {self.step_size!r}")
        b = self.betas
        if not (isinstance(b, tuple | list) and len(b) == 2 and all(_finite(x) and 0 <= x < 1 for x in b)):
            raise GraphError(f"betas must be two numbers in [0, 1), got {b!r}")
        if not (_finite(self.eps) and self.eps > 0):
            raise GraphError(f"eps must be a finite number > 0, got {self.eps!r}")
        bw = self.bandwidth
        # the fused kernels read a bandwidth <= 0 as "median": a numeric 0 must not silently become the heuristic
        if (isinstance(bw, str) and bw != "median") or (not isinstance(bw, str) and not (_finite(bw) and bw > 0)):
            raise GraphError(f"bandwidth must be 'median' or a number > 0 (finite), got {bw!r}")
        if not (_finite(self.bandwidth_scale) and self.bandwidth_scale > 0):
            raise GraphError(f"bandwidth_scale must be a finite number > 0, got {self.bandwidth_scale!r}")
        object.__setattr__(self, "betas", (float(b[0]), float(b[1])))

    @property
    def fixed_bandwidth(self) -> float | None:
        """The fixed bandwidth, or None for the median heuristic."""
        return None if self.bandwidth == "median" else float(self.bandwidth)
