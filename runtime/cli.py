"""`steinswarm demo`: a small SVBP localization problem solved end to end, to check an install in seconds."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "demo",
        help="solve a small multi-robot localization problem with SVBP and PBP (seconds)",
        description=(
            "Place N robots on a chain with noisy range measurements between neighbours and a multi-modal "
            "position observation (true position plus clutter) at each, then infer every robot's position "
            "with SVBP and with the PBP baseline. Prints the error of each method's estimate."
        ),
    )
    p.add_argument("--nodes", type=int, default=6, help="number of robots (default 6)")
    p.add_argument("--clutter", type=int, default=2, help="clutter components per observation (default 2)")
    p.add_argument("--particles", type=int, default=50, help="particles per robot (default 50)")
    p.add_argument("--iterations", type=int, default=100, help="SVBP iterations (default 100; PBP runs half)")
    p.add_argument("--seed", type=int, default=0, help="seed of the problem and of inference (default 0)")
    p.set_defaults(handler=_demo)


def _demo(args: argparse.Namespace) -> int:
    import time

    import torch

    from runtime import DistancePairwise, FactorGraph, GaussianMixture, infer
    from steinswarm.errors import CommandLineError

    if args.nodes < 2 or args.particles < 2 or args.clutter < 0 or args.iterations < 1:
        raise CommandLineError(
            f"need --nodes >= 2, --particles >= 2, --clutter >= 0, --iterations >= 1, got --nodes {args.nodes}, "
            f"--particles {args.particles}, --clutter {args.clutter}, --iterations {args.iterations}"
        )
    torch.set_num_threads(1)
    gen = torch.Generator().manual_seed(args.seed)
    # Robots on a random walk with 1 m steps inside [0, 8]^2.
    pos = [torch.rand(2, generator=gen) * 2 + 3]
    while len(pos) < args.nodes:
        ang = torch.rand((), generator=gen) * 6.2832
        step = torch.stack([ang.cos(), ang.sin()])
        pos.append((pos[-1] + step).clamp(0.0, 8.0))
    g = FactorGraph()
    for s, p in enumerate(pos):
        means = torch.cat([p[None], torch.rand(args.clutter, 2, generator=gen) * 8.0])
        g.add_node(s, 2, GaussianMixture(means, cov=0.1), init=(0.0, 8.0))
    for s in range(args.nodes - 1):
        g.add_edge(s, s + 1, DistancePairwise(float((pos[s] - pos[s + 1]).norm())))
    print(f"{args.nodes} robots on a chain, {args.clutter} clutter components each, {args.particles} particles")
    runs = [
        ("svbp", args.iterations, {}),  # infer's defaults (docs/perception.md, "Defaults of `infer`")
        ("pbp", max(1, args.iterations // 2), {}),
    ]
    for method, iters, opts in runs:
        t0 = time.perf_counter()
        b = infer(g, method, num_particles=args.particles, iterations=iters, seed=args.seed, **opts)
        dt = time.perf_counter() - t0
        err = torch.stack([(b.estimate(s) - pos[s]).norm() for s in range(args.nodes)])
        print(
            f"  {method:5s} {iters:4d} iterations in {dt:6.2f} s ({1000 * dt / iters:5.2f} ms/it): "
            f"mean error {float(err.mean()):.3f} m, max {float(err.max()):.3f} m"
        )
    return 0
