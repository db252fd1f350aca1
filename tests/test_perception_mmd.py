"""Unbiased MMD^2, the weight filter, and the uniform-message work-around."""

import math

import numpy as np
import pytest
import torch

from experiments.perception.mmd import GroundTruthKernel, keep_mask, median_sq_bandwidth, mmd2_unbiased
from experiments.perception.problem import PerceptionError


def test_mmd_is_zero_in_expectation_for_one_distribution():
    """Over many draws from one law the unbiased MMD^2 averages to 0 within 4 standard errors."""
    gen = torch.Generator().manual_seed(0)
    vals = []
    for _ in range(200):
        x = torch.randn(30, 2, generator=gen, dtype=torch.float64)
        y = torch.randn(60, 2, generator=gen, dtype=torch.float64)
        vals.append(mmd2_unbiased(x, y, 2.0))
    vals = np.array(vals)
    assert abs(vals.mean()) < 4 * vals.std() / math.sqrt(len(vals))
    assert (vals < 0).any()  # unbiased: negative values occur


def test_mmd_is_positive_for_different_distributions_and_grows_with_the_shift():
    """A shifted law gives a clearly positive MMD^2, larger for a larger shift."""
    gen = torch.Generator().manual_seed(1)
    y = torch.randn(500, 2, generator=gen, dtype=torch.float64)
    h = median_sq_bandwidth(y)
    small = mmd2_unbiased(torch.randn(100, 2, generator=gen, dtype=torch.float64) + 0.5, y, h)
    large = mmd2_unbiased(torch.randn(100, 2, generator=gen, dtype=torch.float64) + 2.0, y, h)
    assert 0.02 < small < large


def test_ground_truth_kernel_equals_the_direct_estimate():
    """The cached-term kernel gives the same MMD^2 as the direct formula."""
    gen = torch.Generator().manual_seed(2)
    y = torch.rand(300, 2, generator=gen, dtype=torch.float64)
    x = torch.rand(40, 2, generator=gen, dtype=torch.float64) * 1.2
    k = GroundTruthKernel(y)
    assert k.mmd2(x) == pytest.approx(mmd2_unbiased(x, y, k.h), abs=1e-12)


def test_median_bandwidth_is_the_median_squared_distance():
    """h is the median of the distinct pairwise squared distances (points 0, 1, 2 on a line: 1, 1, 4 -> 1)."""
    y = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]], dtype=torch.float64)
    assert float(median_sq_bandwidth(y)) == pytest.approx(1.0)


def test_keep_mask_drops_particles_under_one_percent_of_the_best():
    """Weights 1, 0.02, 0.005 (relative) keep the first two only."""
    lw = torch.log(torch.tensor([1.0, 0.02, 0.005]))
    assert keep_mask(lw).tolist() == [True, True, False]


def test_mmd_rejects_bad_shapes():
    """Mismatched dimensions raise a PerceptionError naming both shapes."""
    with pytest.raises(PerceptionError, match=r"\(3, 2\)"):
        mmd2_unbiased(torch.zeros(3, 2), torch.zeros(4, 3), 1.0)
