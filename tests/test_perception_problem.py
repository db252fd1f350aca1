"""The perception instance generator and its factor graph."""

import numpy as np
import pytest
import torch

from experiments.perception.gibbs import instance_mrf
from experiments.perception.problem import (
    PerceptionError,
    ProblemSettings,
    build_graph,
    generate,
    node_name,
    validate,
)


@pytest.mark.parametrize("seed", range(25))
def test_instances_are_connected_spaced_and_inside_the_map(seed):
    """Every generated instance is connected at 2 m, spaced >= 1 m, degree <= 4 and inside [0, 8]^2."""
    inst = generate(ProblemSettings(clutter=seed % 17), seed)
    validate(inst)
    assert inst.positions.shape == (8, 2)
    assert ((inst.positions >= 0) & (inst.positions <= 8)).all()
    d = np.linalg.norm(inst.positions[inst.edges[:, 0]] - inst.positions[inst.edges[:, 1]], axis=1)
    np.testing.assert_allclose(d, inst.lengths)
    assert (d < 2.0).all()
    assert sum(m.shape[0] - 1 for m in inst.means) == seed % 17
    for v, m in enumerate(inst.means):
        np.testing.assert_array_equal(m[0], inst.positions[v])


def test_a_seed_fixes_the_instance_and_clutter_keeps_the_robots():
    """Same seed: identical instance; another seed: other robots; another clutter count: same robots."""
    a = generate(ProblemSettings(clutter=4), 7)
    b = generate(ProblemSettings(clutter=4), 7)
    np.testing.assert_array_equal(a.positions, b.positions)
    for ma, mb in zip(a.means, b.means, strict=True):
        np.testing.assert_array_equal(ma, mb)
    assert a.key() == b.key()
    c = generate(ProblemSettings(clutter=4), 8)
    assert not np.allclose(a.positions, c.positions)
    d = generate(ProblemSettings(clutter=16), 7)
    np.testing.assert_array_equal(a.positions, d.positions)
    assert d.key() != a.key()


def test_disconnected_instances_are_rejected():
    """validate names a graph that is not connected."""
    inst = generate(ProblemSettings(), 0)
    cut = inst.edges[~((inst.edges == 0).any(axis=1))]
    broken = type(inst)(inst.settings, inst.seed, inst.positions, cut, inst.lengths[: len(cut)], inst.means)
    with pytest.raises(PerceptionError, match="not connected"):
        validate(broken)


@pytest.mark.parametrize(
    "kwargs",
    [{"nodes": 1}, {"clutter": -1}, {"radius": 0.0}, {"min_dist": 3.0}, {"variance": float("nan")}, {"alpha": -1}],
)
def test_bad_settings_raise_clear_errors(kwargs):
    """Invalid generator settings raise PerceptionError, not an assert or a crash later."""
    with pytest.raises(PerceptionError):
        ProblemSettings(**kwargs)


def test_gibbs_mrf_and_runtime_graph_define_the_same_density():
    """The sampler's log joint equals the sum of the runtime factor graph's potentials (same MRF)."""
    inst = generate(ProblemSettings(clutter=9), 3)
    g = build_graph(inst)
    mrf = instance_mrf(inst)
    x = torch.rand(16, 8, 2, dtype=torch.float64) * 8
    ref = sum(g.nodes[node_name(v)].log_unary(x[:, v]) for v in range(8))
    for e in g.edges:
        a, b = int(e.a[1:]), int(e.b[1:])
        ref = ref + e.log_pairwise(x[:, a], x[:, b])
    torch.testing.assert_close(mrf.log_joint(x), ref, rtol=1e-9, atol=1e-6)
