"""`infer(graph)` with no options on cluttered localization graphs of several shapes, against a Gibbs ground truth.

The full tables (six shapes, clutter 8 and 16, three seeds, every SVBP variant) are the benchmark
`benchmarks/bench_infer_defaults.py`, written down in docs/perception.md; these are three of its instances, with a
smaller ground truth computed here (400 chains x 150 sweeps: its own halves MMD^2 is checked too).
"""

import numpy as np
import pytest
import torch

from experiments.perception.gibbs import GibbsSettings, instance_mrf, sample
from experiments.perception.mmd import GroundTruthKernel, keep_mask
from experiments.perception.problem import ProblemSettings, build_graph, generate, node_name
from experiments.perception.sweep import instance_seed
from runtime import infer

# infer's defaults before the sweep of docs/perception.md ("Defaults of `infer`")
OLD_DEFAULT = {"weighting": "belief", "step_size": 0.05, "reset_every": 0}


def _mmd2(inst, beliefs, kernels) -> float:
    """MMD^2 of the kept particles (>= 1 % of the best weight) to the true samples, mean over nodes."""
    out = []
    for v in range(inst.num_nodes):
        name = node_name(v)
        out.append(kernels[v].mmd2(beliefs.particles[name][keep_mask(beliefs.log_weights[name])]))
    return float(np.mean(out))


@pytest.mark.parametrize(("shape", "clutter", "run"), [("chain", 8, 0), ("spider", 8, 2), ("loop", 16, 0)])
def test_default_infer_matches_the_ground_truth_on_cluttered_shapes(shape, clutter, run):
    """A user's infer(graph) (50 particles, 100 iterations, nothing else given) is within MMD^2 0.02 of the true
    marginals; the former default (belief weighting, step 0.05, no resets) is not, on the same instance."""
    torch.set_num_threads(1)
    seed = instance_seed(0, run)
    inst = generate(ProblemSettings(nodes=7 if shape == "spider" else 8, shape=shape, clutter=clutter), seed)
    gt = sample(instance_mrf(inst), GibbsSettings(chains=400, sweeps=150), seed=seed)
    assert max(gt.diagnostics["halves_mmd2"]) < 0.02, gt.diagnostics["halves_mmd2"]
    kernels = [GroundTruthKernel(gt.node(v), gt.bandwidth[v]) for v in range(inst.num_nodes)]
    graph = build_graph(inst)
    new = _mmd2(inst, infer(graph), kernels)
    old = _mmd2(inst, infer(graph, **OLD_DEFAULT), kernels)
    assert new <= 0.02, (new, old)
    assert old > 0.05, (new, old)


def test_svbp_defaults_and_the_planners_are_separate():
    """infer's SVBP defaults changed (density, Adam 0.1, particles under 5 % of the best re-seeded every 20
    iterations where the particles are too few for the belief, no annealing); the planner's MPCConfig has its own."""
    from runtime.mpc import MPCConfig
    from runtime.svbp import SVBPOptions

    o = SVBPOptions()
    assert (o.weighting, o.optimizer, o.step_size, o.reset_every, o.reset_threshold, o.reset_source, o.anneal) == (
        "density",
        "adam",
        0.1,
        20,
        0.05,
        "importance",
        0,
    )
    m = MPCConfig()
    assert (m.weighting, m.optimizer, m.step_size) == ("uniform", "adam", 0.05)  # its own, set from planning runs
    used = infer(build_graph(generate(ProblemSettings(shape="chain", clutter=2), 0)), iterations=1).info["options"]
    assert used == {**used, "weighting": "density", "step_size": 0.1, "reset_every": 20}
