"""Time per SVBP iteration of the inference core, one torch thread.

Cases:
- `8-node`: 8 robots with 2-D positions, 50 particles, Gaussian-mixture unaries (true position + 2 clutter
  components), 10 range factors (a spanning chain plus 3 chords). Target: <= 2 ms per iteration.
- `star-15`: one node whose particles are 2-D x 10-step trajectories (20-D), with 15 neighbours of the same kind
  joined by a trajectory collision factor written as a plain torch function (the autograd path). Every node of
  the star is updated, so this is an upper bound on one robot's update with 15 neighbours.

Run: `python benchmarks/bench_core.py [--iterations 200] [--dtype float32] [--weighting belief] [--json FILE]`
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from runtime import DistancePairwise, FactorGraph, GaussianMixture
from runtime.beliefs import initial_particles
from runtime.graph import compile_graph
from runtime.svbp import SVBP, SVBPOptions


def eight_node_graph(seed: int = 0) -> FactorGraph:
    gen = torch.Generator().manual_seed(seed)
    pos = torch.rand(8, 2, generator=gen) * 8.0
    g = FactorGraph()
    for s in range(8):
        means = torch.cat([pos[s : s + 1], torch.rand(2, 2, generator=gen) * 8.0])
        g.add_node(s, 2, GaussianMixture(means, cov=0.1), init=(0.0, 8.0))
    edges = [(s, s + 1) for s in range(7)] + [(0, 3), (2, 6), (4, 7)]
    for a, b in edges:
        g.add_edge(a, b, DistancePairwise(float((pos[a] - pos[b]).norm())))
    return g


def star_graph(neighbours: int = 15, steps: int = 10, seed: int = 0) -> FactorGraph:
    gen = torch.Generator().manual_seed(seed)
    radius = 0.5
    alpha = torch.linspace(500.0, 50.0, steps)

    def collision(xa: torch.Tensor, xb: torch.Tensor) -> torch.Tensor:
        pa = xa.unflatten(-1, (steps, 2))
        pb = xb.unflatten(-1, (steps, 2))
        d = torch.sqrt((pa - pb).pow(2).sum(-1) + 1e-9)  # ... T
        return -(alpha * torch.relu(1.0 - (d / radius).clamp_max(1.0) ** 0.3)).sum(-1)

    def make_unary(goal: torch.Tensor):
        def unary(x: torch.Tensor) -> torch.Tensor:
            p = x.unflatten(-1, (steps, 2))
            return -0.5 * (p - goal).pow(2).sum((-1, -2))

        return unary

    g = FactorGraph()
    for s in range(neighbours + 1):
        goal = torch.rand(2, generator=gen) * 4.0
        g.add_node(s, 2 * steps, make_unary(goal), init=(0.0, 4.0))
    for s in range(1, neighbours + 1):
        g.add_edge(0, s, collision)
    return g


def time_iterations(
    g: FactorGraph, iterations: int, dtype: torch.dtype, particles: int = 50, weighting: str = "belief"
) -> list[float]:
    cg = compile_graph(g)
    gen = torch.Generator().manual_seed(0)
    xs = initial_particles(g, cg, particles, None, gen, dtype)
    # No resets: an iteration's time, not the occasional reset's; the weighting is the one timed.
    algo = SVBP(cg, SVBPOptions(weighting=weighting, reset_every=0))
    state = algo.init(xs, gen)
    for _ in range(10):  # warm-up
        state, _ = algo.step(state)
    times = []
    for _ in range(iterations):
        t0 = time.perf_counter()
        state, _ = algo.step(state)
        times.append(time.perf_counter() - t0)
    return times


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--iterations", type=int, default=200)
    p.add_argument("--dtype", choices=["float32", "float64"], default="float32")
    p.add_argument("--json", type=Path, help="also write the results here")
    p.add_argument(
        "--weighting",
        choices=["belief", "uniform", "density"],
        default="belief",
        help="message weighting timed (default belief, as in docs/runtime.md's table; infer's default is density)",
    )
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    dtype = getattr(torch, args.dtype)
    results = {
        "machine": platform.processor() or platform.machine(),
        "torch": torch.__version__,
        "weighting": args.weighting,
        "cases": {},
    }
    for name, graph in (("8-node", eight_node_graph()), ("star-15", star_graph())):
        t = time_iterations(graph, args.iterations, dtype, weighting=args.weighting)
        ms = sorted(1000 * x for x in t)
        row = {
            "median_ms": statistics.median(ms),
            "p90_ms": ms[int(0.9 * (len(ms) - 1))],
            "min_ms": ms[0],
            "iterations": args.iterations,
            "dtype": args.dtype,
        }
        results["cases"][name] = row
        print(f"{name:8s} median {row['median_ms']:.2f} ms  p90 {row['p90_ms']:.2f} ms  min {row['min_ms']:.2f} ms")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
