"""What `steinswarm perception` does after parsing: sweep, summary files, figures (the only file-writing layer)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path

from experiments.perception.gibbs import GibbsSettings, cached_ground_truth
from experiments.perception.problem import PerceptionError, generate
from experiments.perception.sweep import (
    SweepConfig,
    instance_seed,
    method_specs,
    run_sweep,
    solve,
    summarize,
)


def config_from_args(args: argparse.Namespace) -> SweepConfig:
    for name in ("nodes", "runs", "particles", "svbp_iterations", "pbp_iterations", "gibbs_sweeps"):
        if getattr(args, name) < 1:
            raise PerceptionError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not args.clutter:
        raise PerceptionError("--clutter needs at least one level")
    if not (args.step_size > 0):
        raise PerceptionError(f"--step-size must be > 0, got {args.step_size}")
    if args.reset_every < 0:
        raise PerceptionError(f"--reset-every must be >= 0, got {args.reset_every}")
    specs = method_specs(
        svbp_iterations=args.svbp_iterations,
        pbp_iterations=args.pbp_iterations,
        step_size=args.step_size,
        optimizer=args.optimizer,
        reset_every=args.reset_every,
    )
    return SweepConfig(
        nodes=args.nodes,
        clutter=tuple(args.clutter),
        runs=args.runs,
        particles=args.particles,
        particle_sweep=tuple(args.particle_sweep),
        particle_clutter=args.particle_clutter,
        seed=args.seed,
        methods=tuple(args.methods),
        alpha=args.alpha,
        shape=args.shape,
        gibbs=GibbsSettings(chains=args.gibbs_chains, sweeps=args.gibbs_sweeps),
        specs=specs,
    )


def write_figures(cfg: SweepConfig, summary: list[dict], out: Path, cache_dir: Path) -> list[Path]:
    from experiments.perception import figures

    fig_dir = out / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    paths = [fig_dir / "error_vs_clutter.png", fig_dir / "mmd_vs_clutter.png"]
    figures.plot_vs_clutter(summary, cfg.particles, "error", paths[0])
    figures.plot_vs_clutter(summary, cfg.particles, "mmd2", paths[1])
    if cfg.particle_sweep:
        paths.append(fig_dir / "error_vs_particles.png")
        figures.plot_vs_particles(summary, cfg.noisy_level, paths[-1])
    # Qualitative picture: run 0 of the highest clutter level, every method (deterministic: rerun here).
    clutter = max(cfg.clutter)
    seed = instance_seed(cfg.seed, 0)
    inst = generate(cfg.problem(clutter), seed)
    gt, _ = cached_ground_truth(inst, cfg.gibbs, cache_dir)
    panels = [(m, solve(inst, cfg.specs[m], cfg.particles, seed)) for m in cfg.methods]
    paths.append(fig_dir / "qualitative.png")
    figures.plot_qualitative(inst, panels, gt.samples, paths[-1])
    return paths


def run_command(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    out = Path(args.out)
    cache_dir = Path(args.cache) if args.cache else out / "gibbs"

    def log(line: str) -> None:
        if not args.quiet or not line.startswith("["):
            print(line, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    records = run_sweep(cfg, out, log=log, cache_dir=cache_dir)
    summary = summarize(records)
    from experiments.perception.figures import markdown_table

    table = markdown_table(summary, cfg.particles, cfg.noisy_level)
    (out / "summary.md").write_text(table)
    payload = {
        "results": summary,
        "config": {
            "nodes": cfg.nodes,
            "shape": cfg.shape,
            "clutter": list(cfg.clutter),
            "runs": cfg.runs,
            "particles": cfg.particles,
            "particle_sweep": list(cfg.particle_sweep),
            "noisy_level": cfg.noisy_level,
            "seed": cfg.seed,
            "methods": {m: cfg.specs[m].as_dict() for m in cfg.methods},
            "gibbs": asdict(cfg.gibbs),
        },
    }
    text = json.dumps(payload, indent=1)
    (out / "summary.json").write_text(text)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(text)
    if not args.no_figures:
        for p in write_figures(cfg, summary, out, cache_dir):
            log(f"wrote {p}")
    print(table)
    log(f"perception: done in {time.perf_counter() - t0:.0f} s; results in {out}")
    return 0
