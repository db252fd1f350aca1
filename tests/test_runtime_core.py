"""Inference core: gradients against finite differences and autograd, kernels, shapes, seeds, bad input."""

import math

import pytest
import torch

from runtime import DistancePairwise, FactorGraph, GaussianMixture, GaussianPairwise, GraphError, gaussian, infer
from runtime import messages as msg
from runtime.beliefs import initial_particles
from runtime.factors import autograd_value_and_grad, pairwise_value_and_vjp, unary_value_and_grad
from runtime.graph import compile_graph
from runtime.kernels import median_bandwidth, pairwise_sq_dists, rbf_kernel, sq_dists, svgd_direction
from runtime.svbp import SVBP, SVBPOptions

D64 = torch.float64


def _mixed_graph():
    """Every kind of potential: analytic (mixture, distance), autograd fallback (Gaussian pairwise, lambda)."""
    g = FactorGraph()
    g.add_node("a", 2, GaussianMixture([[0.0, 0.0], [2.0, 1.0]], cov=0.5), init=(-2.0, 3.0))
    g.add_node("b", 2, GaussianMixture([[1.0, -1.0]], cov=[[0.6, 0.1], [0.1, 0.4]]), init=(-2.0, 3.0))
    g.add_node("c", 2, lambda x: -0.3 * (x - 1.0).pow(2).sum(-1), init=(-2.0, 3.0))
    g.add_node("d", 2, gaussian([0.5, 0.5], 2.0), init=(-2.0, 3.0))
    g.add_edge("a", "b", DistancePairwise(1.2, alpha=0.7))
    g.add_edge("b", "c", GaussianPairwise(2, [0.3, -0.2], 0.8))
    g.add_edge("c", "d", DistancePairwise(0.8))
    g.add_edge("a", "d", lambda xa, xb: -0.5 * (xa * xb).sum(-1).tanh())
    return g


def _state(g, n=6, weighting="belief", seed=0):
    cg = compile_graph(g)
    gen = torch.Generator().manual_seed(seed)
    xs = initial_particles(g, cg, n, None, gen, D64)
    algo = SVBP(cg, SVBPOptions(weighting=weighting))
    state = algo.init(xs, gen)
    for _ in range(3):  # non-trivial stored messages
        state, _ = algo.step(state)
    return cg, algo, state


def _log_belief(cg, state, xs, weighting):
    """log phi + sum of incoming messages, with sender coefficients fixed at the state's values."""
    log_phi = msg.eval_unary(cg, state.xs)  # coefficients use the unperturbed senders
    coeff = msg.coefficients(cg, log_phi, state.log_msgs, weighting)
    log_msgs = msg.pass_messages(cg, coeff, msg.eval_pairwise(cg, xs))
    return msg.eval_unary(cg, xs) + msg.incoming(cg, log_msgs)


@pytest.mark.parametrize("weighting", ["belief", "uniform"])
def test_score_matches_finite_differences(weighting):
    """grad log phi + sum_t grad log m_{t->s} (paper Eq. 7) equals central finite differences, every node."""
    g = _mixed_graph()
    cg, algo, state = _state(g, weighting=weighting)
    grads, _, _ = algo.scores(state)
    eps = 1e-6
    for v in range(cg.num_nodes):
        gi, slot = cg.node_slot[v]
        for i in (0, 3):
            for k in range(2):
                plus = [x.clone() for x in state.xs]
                minus = [x.clone() for x in state.xs]
                plus[gi][slot, i, k] += eps
                minus[gi][slot, i, k] -= eps
                # The belief of node v at its particle i depends on x_v^i only (senders fixed).
                fd = (
                    _log_belief(cg, state, plus, weighting)[v, i] - _log_belief(cg, state, minus, weighting)[v, i]
                ) / (2 * eps)
                assert float(grads[gi][slot, i, k]) == pytest.approx(float(fd), rel=1e-5, abs=1e-6)


def test_analytic_gradients_match_autograd():
    """The analytic mixture gradient and range-factor VJPs equal the autograd fallback."""
    torch.manual_seed(0)
    mix = GaussianMixture.stack(
        [GaussianMixture([[0.0, 0.0], [1.0, 2.0]], cov=0.3), GaussianMixture([[3.0, 1.0]], weights=[1.0], cov=0.7)]
    )
    x = torch.randn(2, 7, 2, dtype=D64)
    v1, g1 = unary_value_and_grad(mix, x)
    v2, g2 = autograd_value_and_grad(mix, x)
    torch.testing.assert_close(v1, v2)
    torch.testing.assert_close(g1, g2)

    dist = DistancePairwise.stack([DistancePairwise(1.0), DistancePairwise(0.4, alpha=2.0)])
    xa, xb = torch.randn(2, 5, 2, dtype=D64), torch.randn(2, 6, 2, dtype=D64)
    seed_b, seed_a = torch.rand(2, 5, 6, dtype=D64), torch.rand(2, 5, 6, dtype=D64)
    p1, vjp1 = pairwise_value_and_vjp(dist, xa, xb)
    p2, vjp2 = pairwise_value_and_vjp(lambda a, b: dist(a, b), xa, xb)  # a plain callable: autograd path
    torch.testing.assert_close(p1, p2)
    for r1, r2 in zip(vjp1(seed_b, seed_a), vjp2(seed_b, seed_a), strict=True):
        torch.testing.assert_close(r1, r2)


def test_kernel_repulsion_matches_autograd():
    """The repulsive term sum_j grad_{x_j} k(x_j, x_i) of the Stein direction equals autograd of the kernel."""
    torch.manual_seed(1)
    x = torch.randn(9, 3, dtype=D64)
    h = 1.7
    gamma, _ = svgd_direction(x, torch.zeros_like(x), h)  # zero score: only the repulsion remains
    y = x.detach()

    def k_of(xj):  # k(x_j, y_i) for all j, i
        return torch.exp(-sq_dists(xj, y) / h)

    jac = torch.autograd.functional.jacobian(k_of, x.clone())  # j i j' d
    expected = torch.einsum("jijd->id", jac) / x.shape[0]
    torch.testing.assert_close(gamma, expected)


def test_stein_direction_drive_term():
    """With a fixed bandwidth, the driving term is the kernel-weighted average score (paper Eq. 6)."""
    torch.manual_seed(2)
    x = torch.randn(2, 6, 2, dtype=D64)
    score = torch.randn(2, 6, 2, dtype=D64)
    zero, _ = svgd_direction(x, torch.zeros_like(x), 0.9)
    full, _ = svgd_direction(x, score, 0.9)
    k, _ = rbf_kernel(x, 0.9)
    torch.testing.assert_close(full - zero, k @ score / 6)


def test_median_bandwidth_is_standard_heuristic():
    """h = median(d^2) / log N over all pairs (not 1/sqrt(0.5 med) as in the authors' code)."""
    x = torch.tensor([[0.0], [1.0], [3.0], [7.0]], dtype=D64)
    sq = pairwise_sq_dists(x)
    h = median_bandwidth(sq)
    expected = float(torch.quantile(sq.flatten(), 0.5, interpolation="higher")) / math.log(4)
    assert float(h) == pytest.approx(expected)
    assert float(median_bandwidth(sq, scale=0.7)) == pytest.approx(0.7 * expected)  # `bandwidth_scale`
    _, h_scaled = svgd_direction(x, torch.zeros_like(x), None, 0.7)
    assert float(h_scaled) == pytest.approx(0.7 * expected)
    assert sq_dists(x, x).shape == (4, 4)
    big = torch.randn(5, 12, dtype=D64)  # the |a|^2 + |b|^2 - 2ab path
    torch.testing.assert_close(pairwise_sq_dists(big), ((big[:, None] - big[None]) ** 2).sum(-1))


@pytest.mark.parametrize("method", ["svbp", "pbp"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_shapes_dtypes_and_normalized_weights(method, dtype):
    """Every node gets (N, dim) particles of the requested dtype and normalized (N,) log weights."""
    g = _mixed_graph()
    g.add_node("e", 3, lambda x: -x.pow(2).sum(-1))
    b = infer(g, method, num_particles=7, iterations=4, seed=0, dtype=dtype)
    for name, dim in [("a", 2), ("b", 2), ("c", 2), ("d", 2), ("e", 3)]:
        assert b.particles[name].shape == (7, dim) and b.particles[name].dtype == dtype
        assert b.log_weights[name].shape == (7,)
        assert float(b.log_weights[name].exp().sum()) == pytest.approx(1.0, abs=1e-5)
        best = b.estimate(name)
        assert best.shape == (dim,)
        assert torch.equal(best, b.particles[name][b.log_weights[name].argmax()])


@pytest.mark.parametrize("method", ["svbp", "pbp"])
def test_same_seed_same_particles(method):
    """A seed fixes every random draw: same seed, same particles; another seed, other particles."""
    g = _mixed_graph()
    one = infer(g, method, num_particles=10, iterations=5, seed=4)
    two = infer(g, method, num_particles=10, iterations=5, seed=4)
    other = infer(g, method, num_particles=10, iterations=5, seed=5)
    for name in g.nodes:
        assert torch.equal(one.particles[name], two.particles[name])
        assert not torch.equal(one.particles[name], other.particles[name])


def test_init_particles_are_used_and_not_modified():
    """Given init particles start the run, and the caller's tensors are left untouched."""
    g = FactorGraph()
    g.add_node("x", 1, lambda x: -0.5 * x.pow(2).sum(-1))
    start = torch.full((5, 1), 10.0)
    b = infer(g, "svbp", num_particles=5, iterations=0, init={"x": start})
    assert torch.equal(b.particles["x"], start)
    b = infer(g, "svbp", num_particles=5, iterations=3, init={"x": start})
    assert torch.equal(start, torch.full((5, 1), 10.0))
    assert float(b.particles["x"].mean()) < 10.0


def test_tol_stops_early():
    """With tol set, inference stops once no particle moves more than tol, and says it converged."""
    g = FactorGraph()
    g.add_node("x", 1, lambda x: -0.5 * x.pow(2).sum(-1))
    b = infer(g, "svbp", num_particles=20, iterations=5000, tol=1e-3, step_size=0.1, optimizer="sgd")
    assert b.converged and b.iterations < 5000


def test_particle_reset_moves_dead_particles_to_good_ones():
    """reset_every re-seeds particles far below the best weight next to high-weight particles, before the next move
    (so never after the last one: one iteration has no reset, two have one)."""
    g = FactorGraph()
    g.add_node("x", 1, GaussianMixture([[0.0]], cov=0.1))
    init = torch.cat([torch.zeros(8, 1), torch.full((2, 1), 6.0)])
    kw = dict(num_particles=10, init=init_dict(init), step_size=1e-4, reset_every=1)
    no_reset = infer(g, "svbp", iterations=2, **{**kw, "reset_every": 0})
    last = infer(g, "svbp", iterations=1, **kw)
    reset = infer(g, "svbp", iterations=2, **kw)
    assert float(no_reset.particles["x"].max()) > 5.0
    assert float(last.particles["x"].max()) > 5.0
    assert float(reset.particles["x"].abs().max()) < 1.0


def test_resets_by_importance_fill_the_mode_that_lacks_particles():
    """A 50/50 two-mode unary with 40 particles in mode A (x = 0), 8 in mode B (x = 4) and 80 dead ones at x = 10.
    Drawn by belief weight, the dead particles go to B in proportion to B's particles (8/48, about 13 of 80);
    by belief over the particles' own density (`reset_source="importance"`) each of B's particles counts several
    times more (the particles' kernel density is several times higher at A), so 36-43 of 80 go there (seeds 0-3)."""
    g = FactorGraph()
    g.add_node("x", 1, GaussianMixture([[0.0], [4.0]], cov=0.1))
    init = torch.cat([torch.zeros(40, 1), torch.full((8, 1), 4.0), torch.full((80, 1), 10.0)])
    kw = dict(num_particles=128, iterations=2, step_size=1e-4, reset_every=1, seed=0)
    in_b = {}
    for source in ("belief", "importance"):
        x = infer(g, "svbp", init=init_dict(init), reset_source=source, **kw).particles["x"][:, 0]
        assert float(x.max()) < 7.0  # every dead particle was re-seeded
        in_b[source] = int(((x > 2.0) & (x < 7.0)).sum()) - 8
    assert 5 <= in_b["belief"] <= 22, in_b
    assert 28 <= in_b["importance"] <= 60, in_b


def init_dict(x):
    return {"x": x.clone()}


def _graph_2d():
    g = FactorGraph()
    g.add_node("a", 2, lambda x: -x.pow(2).sum(-1))
    g.add_node("b", 2, lambda x: -x.pow(2).sum(-1))
    return g


def test_bad_graphs_name_the_problem():
    """Unknown nodes, duplicate nodes/edges, self-loops, bad dims and non-callables raise ValueError naming them."""
    g = _graph_2d()
    with pytest.raises(ValueError, match="unknown node 'z'"):
        g.add_edge("a", "z", lambda a, b: a.sum(-1))
    with pytest.raises(ValueError, match="already exists"):
        g.add_node("a", 2, lambda x: x.sum(-1))
    with pytest.raises(ValueError, match="dim must be a positive int"):
        g.add_node("c", 0, lambda x: x.sum(-1))
    with pytest.raises(ValueError, match="self-loops"):
        g.add_edge("a", "a", lambda a, b: a.sum(-1))
    with pytest.raises(ValueError, match="callable"):
        g.add_node("c", 2, 3.0)
    g.add_edge("a", "b", lambda a, b: -(a - b).pow(2).sum(-1))
    with pytest.raises(ValueError, match="already exists"):
        g.add_edge("b", "a", lambda a, b: a.sum(-1))


def test_bad_potentials_and_options_name_the_problem():
    """Wrong output shapes, NaN, dimension mismatches, N < 2, bad init and unknown options raise clear errors."""
    g = _graph_2d()
    g.add_node("w", 2, lambda x: x)  # returns (N, 2) instead of (N,)
    with pytest.raises(GraphError, match=r"log_unary of node 'w' returned \(5, 2\), expected shape \(5,\)"):
        infer(g, num_particles=5, iterations=1)

    g = _graph_2d()
    g.add_node("n", 2, lambda x: x.sum(-1) * float("nan"))
    with pytest.raises(GraphError, match="node 'n' returned NaN"):
        infer(g, num_particles=5, iterations=1)

    g = _graph_2d()
    g.add_node("c", 3, lambda x: -x.pow(2).sum(-1))
    g.add_edge("a", "c", lambda xa, xb: -(xa - xb).pow(2).sum(-1))  # 2-D vs 3-D
    with pytest.raises(GraphError, match=r"log_pairwise of edge \('a', 'c'\) failed"):
        infer(g, num_particles=5, iterations=1)

    g = _graph_2d()
    g.add_edge("a", "b", lambda xa, xb: (xa - xb).sum(-1, keepdim=True))
    with pytest.raises(GraphError, match=r"expected shape \(5, 5\)"):
        infer(g, num_particles=5, iterations=1)

    g = _graph_2d()
    with pytest.raises(ValueError, match="num_particles must be an int >= 2, got 1"):
        infer(g, num_particles=1)
    with pytest.raises(ValueError, match="reset_source must be 'belief' or 'importance', got 'mass'"):
        infer(g, num_particles=5, reset_source="mass")
    with pytest.raises(ValueError, match=r"anneal must be an integer >= 0 \(iterations\), got -1"):
        infer(g, num_particles=5, anneal=-1)
    with pytest.raises(ValueError, match=r"init\['a'\] has shape \(4, 2\), expected \(5, 2\)"):
        infer(g, num_particles=5, init={"a": torch.zeros(4, 2)})
    with pytest.raises(ValueError, match="NaN or inf"):
        infer(g, num_particles=2, init={"a": torch.tensor([[0.0, float("nan")], [0.0, 0.0]])})
    with pytest.raises(ValueError, match="unknown node"):
        infer(g, num_particles=2, init={"zz": torch.zeros(2, 2)})
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['stepsize'\]"):
        infer(g, stepsize=0.1)
    with pytest.raises(ValueError, match="method must be one of"):
        infer(g, method="gibbs")
    with pytest.raises(ValueError, match="weighting must be one of"):
        infer(g, weighting="equal")
    with pytest.raises(ValueError, match="step_size must be a finite number > 0"):
        infer(g, step_size=float("nan"))
    with pytest.raises(ValueError, match="bandwidth must be 'median' or a number > 0"):
        infer(g, bandwidth=-1.0)


def test_nan_during_inference_names_the_node():
    """A potential that turns NaN away from the initial particles stops inference with the node's name."""
    g = FactorGraph()
    g.add_node("x", 1, lambda x: torch.where(x > 0.5, torch.full_like(x, float("nan")), x).sum(-1))
    with pytest.raises(GraphError, match="node 'x' is NaN"):
        infer(g, "svbp", num_particles=4, iterations=50, init={"x": torch.zeros(4, 1)}, step_size=0.2)


def test_uniform_messages_stay_bounded_on_a_loopy_graph():
    """Equal-weight (paper) messages are normalized over the sender's particles, so on a graph with loops they
    stay bounded: a log-average of psi (unnormalized, log m grows geometrically, ~1e29 after 100 iterations on
    8 robots, then NaN)."""
    gen = torch.Generator().manual_seed(0)
    pos = torch.rand(8, 2, generator=gen) * 4.0
    g = FactorGraph()
    for s in range(8):
        means = torch.cat([pos[s : s + 1], torch.rand(3, 2, generator=gen) * 4])
        g.add_node(s, 2, GaussianMixture(means, cov=0.1), init=(0.0, 4.0))
    for a in range(8):
        for b in range(a + 1, 8):
            g.add_edge(a, b, DistancePairwise(float((pos[a] - pos[b]).norm())))
    cg = compile_graph(g)
    xs = initial_particles(g, cg, 20, None, gen, torch.float32)
    algo = SVBP(cg, SVBPOptions(weighting="uniform"))
    state = algo.init(xs, gen)
    for _ in range(100):
        state, _ = algo.step(state)
    worst_log_psi = 32.0  # alpha (max distance 4 sqrt 2)^2
    assert float(state.log_msgs.abs().max()) <= worst_log_psi
    b = infer(g, "pbp", num_particles=20, iterations=100, seed=0, weighting="uniform")
    assert all(bool(torch.isfinite(w).all()) for w in b.log_weights.values())
