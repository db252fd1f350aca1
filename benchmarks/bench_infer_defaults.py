"""Which SVBP settings should `runtime.infer` use by default? A sweep over cluttered graphs of several shapes.

For every shape (range graph, chain, tree, spider, loop, grid), clutter level and seed, one localization instance
of `experiments.perception` (7 robots for the spider, the paper's anchor graph; 8 otherwise), its Gibbs ground
truth (cached), and one SVBP run per variant: weighting belief / uniform / density, with and without particle
resets, a larger step for some; plus `default`, i.e. `infer(graph)` with no options at all (what a user gets).
Scored like the perception experiment: MMD^2 of the kept particles to the true samples (mean over nodes) and the
error of the highest-weight particle (mean over robots). 50 particles, 100 iterations, one torch thread.

    PYTHONPATH=. python benchmarks/bench_infer_defaults.py              # the table in docs/perception.md
    PYTHONPATH=. python benchmarks/bench_infer_defaults.py --shapes chain,loop --clutter 8 --seeds 1   # quick

Records go to OUT/runs.jsonl as they finish (a rerun skips what is there; ground truths are cached in
OUT/gibbs), the tables to OUT/summary.md and OUT/summary.json. Progress on stderr.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

from experiments.perception.gibbs import GibbsSettings, cached_ground_truth
from experiments.perception.mmd import GroundTruthKernel
from experiments.perception.problem import SHAPES, ProblemSettings, generate
from experiments.perception.sweep import MethodSpec, evaluate, instance_seed, load_records, solve
from runtime.svbp import SVBPOptions

# "reset": as infer first had it, re-seeded next to particles drawn by belief weight; "by importance" variants
# override the source (and some the threshold)
RESET = {"reset_every": 20, "reset_threshold": 0.01, "reset_source": "belief"}
BY_IMPORTANCE = {"weighting": "density", "step_size": 0.1, **RESET, "reset_source": "importance"}
NO_RESET = {"reset_every": 0}
VARIANTS: dict[str, dict] = {
    "default": {},  # whatever infer's defaults are when this runs (the options used are recorded)
    "belief": {"weighting": "belief", "step_size": 0.05, **NO_RESET},
    "belief+reset": {"weighting": "belief", "step_size": 0.05, **RESET},
    "uniform": {"weighting": "uniform", "step_size": 0.05, **NO_RESET},
    "uniform+reset": {"weighting": "uniform", "step_size": 0.05, **RESET},
    "density": {"weighting": "density", "step_size": 0.05, **NO_RESET},
    "density+reset": {"weighting": "density", "step_size": 0.05, **RESET},
    "uniform+reset, step 0.1": {"weighting": "uniform", "step_size": 0.1, **RESET},
    "density+reset, step 0.1": {"weighting": "density", "step_size": 0.1, **RESET},
    "density+reset, step 0.2": {"weighting": "density", "step_size": 0.2, **RESET},
    "density+reset/10, step 0.1": {"weighting": "density", "step_size": 0.1, **RESET, "reset_every": 10},
    "density+reset/10, step 0.2": {"weighting": "density", "step_size": 0.2, **RESET, "reset_every": 10},
    "density+reset/5, step 0.1": {"weighting": "density", "step_size": 0.1, **RESET, "reset_every": 5},
    "density+reset/25, step 0.1": {"weighting": "density", "step_size": 0.1, **RESET, "reset_every": 25},
    "density+reset/50, step 0.1": {"weighting": "density", "step_size": 0.1, **RESET, "reset_every": 50},
    "density+reset, step 0.15": {"weighting": "density", "step_size": 0.15, **RESET},
    "density+reset at 0.1 %, step 0.1": {"weighting": "density", "step_size": 0.1, **RESET, "reset_threshold": 0.001},
    "density+reset/10 at 5 %, step 0.1": {
        "weighting": "density",
        "step_size": 0.1,
        "reset_every": 10,
        "reset_threshold": 0.05,
        "reset_source": "belief",
    },
    "density+reset, step 0.1, anneal 50": {"weighting": "density", "step_size": 0.1, **RESET, "anneal": 50},
    # re-seeded next to particles drawn by belief over particle density (runtime.svbp, reset_source)
    "density+reset by importance, step 0.1": BY_IMPORTANCE,
    "density+reset by importance, step 0.1, anneal 30": {**BY_IMPORTANCE, "anneal": 30},
    "density+reset by importance, step 0.1, anneal 50": {**BY_IMPORTANCE, "anneal": 50},
    **{
        f"density+reset by importance at {pct:g} %, step 0.1" + (f", anneal {k}" if k else ""): {
            **BY_IMPORTANCE,
            "reset_threshold": pct / 100,
            "anneal": k,
        }
        for pct, k in ((5, 50), (5, 0), (5, 30), (10, 50), (5, 70), (2, 50))
    },
}
NODES = {"spider": 7}  # others: 8


def _variants(text: str) -> list[str]:
    """One variant name, or several separated by ';' (names such as "density+reset, step 0.1" hold commas)."""
    return [text.strip()] if text.strip() in VARIANTS else [v.strip() for v in text.split(";") if v.strip()]


def _list(text: str) -> list[str]:
    return [v.strip() for v in text.split(",") if v.strip()]


def _key(blob: dict) -> str:
    return hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()[:16]


def run(args: argparse.Namespace) -> list[dict]:
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cache = Path(args.cache) if args.cache else out / "gibbs"
    path = out / "runs.jsonl"
    have = {r["key"]: r for r in load_records(path)}
    gibbs = GibbsSettings(sweeps=args.gibbs_sweeps)
    # Keys hash the options infer resolves (its defaults included), so "default" reruns when the defaults change.
    resolved = {v: asdict(SVBPOptions(**VARIANTS[v])) for v in args.variants}
    combos = [(s, c, r) for s in args.shapes for c in args.clutter for r in range(args.seeds)]
    total = len(combos) * len(args.variants)
    records, done, t_start = [], 0, time.perf_counter()
    with path.open("a") as fh:
        for shape, clutter, r in combos:
            seed = instance_seed(args.seed, r)
            inst = generate(ProblemSettings(nodes=NODES.get(shape, 8), clutter=clutter, shape=shape), seed)
            keys = {
                v: _key({"instance": inst.key(), "gibbs": asdict(gibbs), "options": resolved[v], "variant": v})
                for v in args.variants
            }
            if all(k in have for k in keys.values()):
                records += [have[k] for k in keys.values()]
                done += len(keys)
                continue
            t0 = time.perf_counter()
            gt, cached = cached_ground_truth(inst, gibbs, cache)
            halves = max(gt.diagnostics["halves_mmd2"])
            drift = max(gt.diagnostics.get("drift_mmd2", [math.nan]))
            floor = float(np.mean(gt.diagnostics["floor_mmd2"]))
            took = "cached" if cached else f"{time.perf_counter() - t0:.1f} s"
            print(
                f"ground truth {shape} clutter={clutter} seed#{r}: {took}, halves MMD^2 max {halves:.4f}, "
                f"drift max {drift:.4f}, 50-sample floor {floor:.4f}",
                file=sys.stderr,
                flush=True,
            )
            kernels = [GroundTruthKernel(gt.node(v), gt.bandwidth[v]) for v in range(inst.num_nodes)]
            for v in args.variants:
                done += 1
                if keys[v] in have:
                    records.append(have[keys[v]])
                    continue
                b = solve(inst, MethodSpec(v, "svbp", 100, VARIANTS[v]), 50, seed)
                rec = {
                    "key": keys[v],
                    "variant": v,
                    "shape": shape,
                    "clutter": clutter,
                    "run": r,
                    "nodes": inst.num_nodes,
                    "instance_key": inst.key(),
                    **evaluate(inst, b, kernels),
                    "seconds": float(b.info["seconds"]),
                    "options": b.info["options"],
                    "gt_halves_mmd2_max": float(halves),
                    "gt_drift_mmd2_max": float(drift),
                    "gt_floor_mmd2": floor,
                }
                fh.write(json.dumps(rec) + "\n")
                fh.flush()
                records.append(rec)
                eta = (time.perf_counter() - t_start) / done * (total - done)
                print(
                    f"[{done}/{total}] {shape:<6} clutter={clutter:<2} seed#{r} {v:<24}: "
                    f"MMD^2 {rec['mmd2']:.4f}, error {rec['error']:.3f} m ({rec['seconds']:.2f} s, eta {eta:.0f} s)",
                    file=sys.stderr,
                    flush=True,
                )
    return records


def summarize(records: list[dict], shapes: list[str], clutter: list[int], variants: list[str]) -> tuple[dict, str]:
    """Per (variant, shape, clutter): mean MMD^2 and error over seeds; per variant: the mean over all instances,
    its standard error, the worst per-shape mean and the worst single instance."""
    cells, rows = {}, []
    for v in variants:
        mine = [r for r in records if r["variant"] == v]
        if not mine:
            continue
        for s in shapes:
            for c in clutter:
                rs = [r for r in mine if r["shape"] == s and r["clutter"] == c]
                if rs:
                    cells[(v, s, c)] = (np.mean([r["mmd2"] for r in rs]), np.mean([r["error"] for r in rs]), len(rs))
        m = np.array([r["mmd2"] for r in mine])
        rows.append(
            {
                "variant": v,
                "options": mine[0]["options"],
                "instances": len(mine),
                "mmd2": float(m.mean()),
                "mmd2_sem": float(m.std(ddof=1) / math.sqrt(len(m))) if len(m) > 1 else 0.0,
                "worst_cell_mmd2": float(
                    max(cells[(v, s, c)][0] for s in shapes for c in clutter if (v, s, c) in cells)
                ),
                "worst_instance_mmd2": float(m.max()),
                "error": float(np.mean([r["error"] for r in mine])),
                "seconds": float(np.mean([r["seconds"] for r in mine])),
            }
        )
    lines = []
    for c in clutter:
        lines.append(f"\nclutter {c}: mean MMD^2 / mean error [m] over seeds\n")
        lines.append("| variant | " + " | ".join(shapes) + " |")
        lines.append("|---|" + "---|" * len(shapes))
        for v in variants:
            cs = [cells.get((v, s, c)) for s in shapes]
            lines.append(f"| {v} | " + " | ".join("-" if x is None else f"{x[0]:.4f} / {x[1]:.3f}" for x in cs) + " |")
    lines.append("\nall instances\n")
    lines.append(
        "| variant | instances | MMD^2 mean ± s.e. | worst shape x clutter mean | worst instance | error [m] | s/run |"
    )
    lines.append("|---|---:|---|---:|---:|---:|---:|")
    for row in rows:
        lines.append(
            f"| {row['variant']} | {row['instances']} | {row['mmd2']:.4f} ± {row['mmd2_sem']:.4f} | "
            f"{row['worst_cell_mmd2']:.4f} | {row['worst_instance_mmd2']:.4f} | {row['error']:.3f} | "
            f"{row['seconds']:.2f} |"
        )
    gt = {
        "halves_mmd2_max": max(r["gt_halves_mmd2_max"] for r in records),
        "drift_mmd2_max": max(r.get("gt_drift_mmd2_max", math.nan) for r in records),
        "floor_mmd2_range": [min(r["gt_floor_mmd2"] for r in records), max(r["gt_floor_mmd2"] for r in records)],
    }
    lines.append(
        f"\nground truth: worst per-node halves MMD^2 {gt['halves_mmd2_max']:.4f}, drift (half the sweeps against "
        f"all) {gt['drift_mmd2_max']:.4f}, 50-sample floor "
        f"{gt['floor_mmd2_range'][0]:.4f} .. {gt['floor_mmd2_range'][1]:.4f}"
    )
    payload = {
        "variants": rows,
        "cells": [
            {"variant": v, "shape": s, "clutter": c, "mmd2": float(x[0]), "error": float(x[1]), "runs": x[2]}
            for (v, s, c), x in cells.items()
        ],
        "ground_truth": gt,
    }
    return payload, "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--shapes", type=_list, default=list(SHAPES), help=f"comma-separated from {', '.join(SHAPES)}")
    p.add_argument("--clutter", type=lambda t: [int(v) for v in _list(t)], default=[8, 16], help="default 8,16")
    p.add_argument("--seeds", type=int, default=3, help="instances per shape and clutter level (default 3)")
    p.add_argument("--seed", type=int, default=0, help="base seed (instance seeds as in steinswarm perception)")
    p.add_argument(
        "--variants",
        type=_variants,
        default=list(VARIANTS),
        help="variant names separated by ';' (most names hold commas), or one name (default: all)",
    )
    p.add_argument("--gibbs-sweeps", type=int, default=GibbsSettings.sweeps, help="default %(default)s")
    p.add_argument("--out", default="results/infer-defaults")
    p.add_argument("--cache", default=None, help="ground-truth cache folder (default OUT/gibbs)")
    args = p.parse_args(argv)
    bad = [s for s in args.shapes if s not in SHAPES] + [v for v in args.variants if v not in VARIANTS]
    if bad or args.seeds < 1 or not args.clutter:
        p.error(f"unknown shape/variant {bad}, or --seeds < 1, or no --clutter (variants: {', '.join(VARIANTS)})")
    t0 = time.perf_counter()
    records = run(args)
    payload, table = summarize(records, args.shapes, args.clutter, args.variants)
    out = Path(args.out)
    (out / "summary.md").write_text(table)
    (out / "summary.json").write_text(json.dumps(payload, indent=1))
    print(table)
    print(f"done in {time.perf_counter() - t0:.0f} s; results in {out}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
