"""Shared test settings: one torch thread (the Raspberry Pi budget, and stable timings on 2-core CI), and the
fused planning kernels compiled once before any test (agents started as subprocesses then load them from numba's
on-disk cache instead of each compiling them for ~30 s)."""

import numpy as np
import pytest
import torch

torch.set_num_threads(1)


@pytest.fixture(scope="session", autouse=True)
def _planning_kernels_compiled():
    """Compile (or load) the fused kernels for both dtypes the tests use."""
    from runtime.mpc import warm_up

    warm_up(np.float32)
    warm_up(np.float64)
