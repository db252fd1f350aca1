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


# --- graph shapes ---------------------------------------------------------------------------------------------

from experiments.perception.gibbs import GibbsSettings, sample  # noqa: E402
from experiments.perception.problem import SHAPES, shape_edges  # noqa: E402

KNOWN_EDGES = {
    ("chain", 7): [[0, 1], [1, 2], [2, 3], [3, 4], [4, 5], [5, 6]],
    ("tree", 8): [[0, 1], [0, 2], [1, 3], [1, 4], [2, 5], [2, 6], [3, 7]],
    ("spider", 7): [[0, 1], [0, 2], [0, 3], [1, 4], [2, 5], [3, 6]],
    ("spider", 8): [[0, 1], [0, 2], [0, 3], [1, 4], [2, 5], [3, 6], [4, 7]],
    ("loop", 8): [[0, 1], [0, 7], [1, 2], [2, 3], [3, 4], [4, 5], [5, 6], [6, 7]],
    ("grid", 8): [[0, 1], [0, 4], [1, 2], [1, 5], [2, 3], [2, 6], [3, 7], [4, 5], [5, 6], [6, 7]],
}


@pytest.mark.parametrize(("shape", "nodes"), sorted(KNOWN_EDGES))
def test_shape_edges_are_the_known_topologies(shape, nodes):
    """Chain, binary tree, spider (hub 0 with three legs), cycle and 2 x 4 grid, edge by edge."""
    assert shape_edges(shape, nodes).tolist() == KNOWN_EDGES[(shape, nodes)]


@pytest.mark.parametrize("shape", [s for s in SHAPES if s != "range"])
def test_shape_instances_have_exactly_the_shape_edges_with_true_ranges(shape):
    """Every seeded instance of a fixed shape: its edges and no others, each shorter than the radius, ranges equal
    to the true distances, every pair >= min_dist apart, inside the map; the same seed gives the same robots."""
    nodes = 7 if shape == "spider" else 8
    for seed in range(12):
        inst = generate(ProblemSettings(nodes=nodes, shape=shape, clutter=seed), seed)
        validate(inst)
        assert inst.edges.tolist() == shape_edges(shape, nodes).tolist()
        d = np.linalg.norm(inst.positions[inst.edges[:, 0]] - inst.positions[inst.edges[:, 1]], axis=1)
        np.testing.assert_allclose(d, inst.lengths)
        assert (d < 2.0).all() and (d >= 1.0).all()
        pair = np.linalg.norm(inst.positions[:, None] - inst.positions[None], axis=-1) + np.eye(nodes) * 9
        assert pair.min() >= 1.0
        assert ((inst.positions >= 0) & (inst.positions <= 8)).all()
        assert sum(m.shape[0] - 1 for m in inst.means) == seed
    a = generate(ProblemSettings(nodes=nodes, shape=shape, clutter=3), 5)
    b = generate(ProblemSettings(nodes=nodes, shape=shape, clutter=16), 5)
    np.testing.assert_array_equal(a.positions, b.positions)
    assert a.key() != b.key() != generate(ProblemSettings(nodes=nodes, clutter=16), 5).key()


def test_range_instances_and_keys_are_unchanged_by_shapes():
    """The default shape keeps the instances and cache keys it had before shapes existed (known keys)."""
    assert ProblemSettings(clutter=4).key(7) == "960c864b318ac9f8"
    assert ProblemSettings(clutter=16).key(3) == "cbe2cf3a25e2ecf3"
    assert ProblemSettings(clutter=4, shape="chain").key(7) != "960c864b318ac9f8"


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"shape": "star"}, "shape must be one of range, chain, tree, spider, loop, grid"),
        ({"shape": "spider", "nodes": 3}, "a spider needs nodes >= 4"),
        ({"shape": "loop", "nodes": 2}, "a loop needs nodes >= 3"),
        ({"shape": "grid", "nodes": 7}, "a grid .* even number of nodes"),
    ],
)
def test_bad_shapes_name_what_was_expected(kwargs, message):
    with pytest.raises(PerceptionError, match=message):
        ProblemSettings(**kwargs)


def test_validate_rejects_edges_that_are_not_the_shape():
    """A loop instance missing its closing edge is named as not a loop."""
    inst = generate(ProblemSettings(shape="loop"), 0)
    cut = inst.edges[:-1]
    broken = type(inst)(inst.settings, inst.seed, inst.positions, cut, inst.lengths[:-1], inst.means)
    with pytest.raises(PerceptionError, match="not those of a 8-node loop"):
        validate(broken)


@pytest.mark.parametrize("shape", ["spider", "loop"])
def test_gibbs_ground_truth_converges_on_shapes(shape):
    """The sampler mixes on a cluttered spider and loop: its two differently started halves agree (per-node
    halves MMD^2 small), and the robots' true positions carry most of the sampled mass."""
    inst = generate(ProblemSettings(nodes=7 if shape == "spider" else 8, shape=shape, clutter=8), 1)
    gt = sample(instance_mrf(inst), GibbsSettings(chains=400, sweeps=150), seed=0)
    assert max(gt.diagnostics["halves_mmd2"]) < 0.02, gt.diagnostics["halves_mmd2"]
    near = (np.linalg.norm(gt.samples.numpy() - inst.positions[None], axis=-1) < 0.7).mean()
    assert near > 0.5, near
