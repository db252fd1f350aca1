"""`steinswarm perception`: the paper's multi-robot localization experiment (section V), one command.

Registration only uses argparse; torch, matplotlib and the experiment modules are imported by the handler.
"""

from __future__ import annotations

import argparse

DESCRIPTION = """\
Multi-robot localization (paper section V): N robots in an 8 m map observe their own position as a Gaussian
mixture (true position + clutter components) and the ranges to neighbours within 2 m. SVBP and PBP estimate every
robot's marginal; a Metropolis-within-Gibbs sampler gives the true marginals (cached per instance), and each method
is scored by the error of its highest-weight particle and the unbiased MMD^2 of its particles (those above 1 % of
the best weight) to the true samples. Runs append to OUT/runs.jsonl as they finish; rerunning the same command
resumes. Writes OUT/summary.md, OUT/summary.json and figures under OUT/figures/.

quick check:  steinswarm perception --runs 2 --clutter 4
full sweep:   steinswarm perception            (clutter 0,2,4,8,16 x 10 runs, particles 25,50,100)
"""


def _ints(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if any(v < 0 for v in values):
        raise argparse.ArgumentTypeError(f"expected integers >= 0, got {text!r}")
    return values


def _names(text: str) -> tuple[str, ...]:
    return tuple(v.strip() for v in text.split(",") if v.strip())


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "perception",
        help="multi-robot localization: SVBP vs PBP against Gibbs marginals (paper section V)",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--nodes", type=int, default=8, help="robots per instance (default 8)")
    p.add_argument("--clutter", type=_ints, default=(0, 2, 4, 8, 16), help="clutter levels (default 0,2,4,8,16)")
    p.add_argument("--runs", type=int, default=10, help="instances per level (default 10)")
    p.add_argument("--particles", type=int, default=50, help="particles of the clutter sweep (default 50)")
    p.add_argument(
        "--particle-sweep",
        type=_ints,
        default=(25, 50, 100),
        help="particle counts of the particle sweep, run without clutter and at --particle-clutter "
        "(default 25,50,100; '' to skip)",
    )
    p.add_argument(
        "--particle-clutter", type=int, default=None, help="noisy level of the particle sweep (default: max)"
    )
    p.add_argument("--seed", type=int, default=0, help="base seed: with the run index it fixes each instance")
    p.add_argument(
        "--methods",
        type=_names,
        default=("svbp", "svbp-uniform", "pbp"),
        help="comma-separated, from svbp, svbp-uniform, svbp-density, pbp, pbp-uniform (default svbp,svbp-uniform,pbp)",
    )
    p.add_argument(
        "--shape",
        choices=("range", "chain", "tree", "spider", "loop", "grid"),
        default="range",
        help="graph shape: range (edges between robots within 2 m, default) or a fixed topology",
    )
    p.add_argument("--alpha", type=float, default=1.0, help="range factor coefficient (default 1)")
    p.add_argument("--svbp-iterations", type=int, default=100)
    p.add_argument("--pbp-iterations", type=int, default=50)
    p.add_argument("--step-size", type=float, default=0.05, help="SVBP Adam step (default 0.05)")
    p.add_argument("--optimizer", choices=("adam", "sgd"), default="adam", help="SVBP optimizer (default adam)")
    p.add_argument(
        "--reset-every", type=int, default=20, help="SVBP: re-seed particles under 1%% of the best weight (0: off)"
    )
    p.add_argument("--gibbs-chains", type=int, default=1000, help="ground-truth chains = samples per node")
    p.add_argument("--gibbs-sweeps", type=int, default=3000, help="ground-truth sweeps per chain (default %(default)s)")
    p.add_argument("--out", default="results/perception", help="results folder (default results/perception)")
    p.add_argument("--cache", default=None, help="ground-truth cache folder (default OUT/gibbs)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the summary as JSON to FILE")
    p.add_argument("--no-figures", action="store_true", help="skip the figures")
    p.add_argument("--quiet", action="store_true", help="no per-run progress lines")
    p.set_defaults(handler=_handle)


def _handle(args: argparse.Namespace) -> int:
    from experiments.perception.runner import run_command

    return run_command(args)
