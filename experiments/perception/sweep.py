"""Resumable sweeps of SVBP and PBP over clutter levels and particle counts, scored against the Gibbs ground truth.

Every (method, clutter, particles, run) is one task. Tasks are grouped by instance so each instance and its ground
truth are built once; the ground truth is also cached on disk (`gibbs.cached_ground_truth`). Each finished task
appends one JSON line to `runs.jsonl`, flushed at once, keyed by a hash of everything that determines it, so an
interrupted sweep keeps what it did and a rerun with the same settings skips it.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from experiments.perception.gibbs import GibbsSettings, cached_ground_truth
from experiments.perception.mmd import GroundTruthKernel, keep_mask
from experiments.perception.problem import (
    Instance,
    PerceptionError,
    ProblemSettings,
    build_graph,
    generate,
    node_name,
)

METHOD_NAMES = ("svbp", "svbp-uniform", "svbp-density", "pbp", "pbp-uniform")


@dataclass(frozen=True)
class MethodSpec:
    """One solver configuration: the runtime method, its iteration count and its options."""

    name: str
    method: str
    iterations: int
    options: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return {"name": self.name, "method": self.method, "iterations": self.iterations, "options": self.options}


def method_specs(
    svbp_iterations: int = 100,
    pbp_iterations: int = 50,
    step_size: float = 0.05,
    optimizer: str = "adam",
    reset_every: int = 20,
    jitter: float = 0.05,
) -> dict[str, MethodSpec]:
    """The solvers of this experiment, by name.

    SVBP: Adam, step 0.05, particles under 1 % of the best weight re-seeded every 20 iterations (the settings
    chosen by the tuning in docs/perception.md); PBP: jitter 0.05 then multinomial resampling every iteration.
    `-uniform` variants use the paper's equal-weight messages, `-density` the runtime's density-corrected ones
    (proposal = the particles' kernel density), the others importance-corrected (belief) ones.
    """
    # every option given, so that a change of infer's defaults does not change this experiment's methods
    svbp = {
        "optimizer": optimizer,
        "step_size": step_size,
        "reset_every": reset_every,
        "reset_threshold": 0.01,
        "reset_source": "belief",
        "anneal": 0,
    }
    return {
        "svbp": MethodSpec("svbp", "svbp", svbp_iterations, {**svbp, "weighting": "belief"}),
        "svbp-uniform": MethodSpec("svbp-uniform", "svbp", svbp_iterations, {**svbp, "weighting": "uniform"}),
        "svbp-density": MethodSpec("svbp-density", "svbp", svbp_iterations, {**svbp, "weighting": "density"}),
        "pbp": MethodSpec("pbp", "pbp", pbp_iterations, {"weighting": "belief", "jitter": jitter}),
        "pbp-uniform": MethodSpec("pbp-uniform", "pbp", pbp_iterations, {"weighting": "uniform", "jitter": jitter}),
    }


@dataclass(frozen=True)
class SweepConfig:
    nodes: int = 8
    clutter: tuple[int, ...] = (0, 2, 4, 8, 16)
    runs: int = 10
    particles: int = 50
    particle_sweep: tuple[int, ...] = (25, 50, 100)
    particle_clutter: int | None = None  # noisy level of the particle sweep; None: the largest clutter level
    seed: int = 0
    methods: tuple[str, ...] = ("svbp", "svbp-uniform", "pbp")
    alpha: float = 1.0
    shape: str = "range"  # graph shape of the instances (`problem.SHAPES`)
    gibbs: GibbsSettings = field(default_factory=GibbsSettings)
    specs: dict = field(default_factory=method_specs)

    def __post_init__(self) -> None:
        if self.runs < 1:
            raise PerceptionError(f"runs must be >= 1, got {self.runs}")
        if not self.clutter or min(self.clutter) < 0:
            raise PerceptionError(f"clutter levels must be ints >= 0, got {self.clutter}")
        for n in (self.particles, *self.particle_sweep):
            if n < 2:
                raise PerceptionError(f"particle counts must be >= 2, got {n}")
        unknown = [m for m in self.methods if m not in self.specs]
        if unknown or not self.methods:
            raise PerceptionError(f"unknown method(s) {unknown or self.methods}, known: {', '.join(self.specs)}")

    def problem(self, clutter: int) -> ProblemSettings:
        return ProblemSettings(nodes=self.nodes, clutter=clutter, alpha=self.alpha, shape=self.shape)

    @property
    def noisy_level(self) -> int:
        return max(self.clutter) if self.particle_clutter is None else self.particle_clutter


@dataclass(frozen=True)
class Task:
    clutter: int
    run: int
    particles: int
    method: str


def instance_seed(base_seed: int, run: int) -> int:
    """The instance seed of run `run` of a sweep seeded `base_seed` (independent streams per (seed, run))."""
    return int(np.random.SeedSequence([int(base_seed), int(run)]).generate_state(1)[0] & 0x7FFFFFFF)


def tasks(cfg: SweepConfig) -> list[Task]:
    """The clutter sweep at `cfg.particles`, then the particle sweep without and with clutter, deduplicated."""
    out: list[Task] = []
    seen: set[Task] = set()

    def add(clutter: int, particles: int) -> None:
        for run in range(cfg.runs):
            for m in cfg.methods:
                t = Task(clutter, run, particles, m)
                if t not in seen:
                    seen.add(t)
                    out.append(t)

    for c in cfg.clutter:
        add(c, cfg.particles)
    for c in sorted({0, cfg.noisy_level}):
        for n in cfg.particle_sweep:
            add(c, n)
    return out


def task_key(cfg: SweepConfig, task: Task) -> str:
    """Hash of everything that determines a task's result."""
    blob = {
        "problem": cfg.problem(task.clutter).key_dict(),
        "instance_seed": instance_seed(cfg.seed, task.run),
        "particles": task.particles,
        "method": cfg.specs[task.method].as_dict(),
        "gibbs": asdict(cfg.gibbs),
    }
    return hashlib.sha256(json.dumps(blob, sort_keys=True).encode()).hexdigest()[:16]


def solve(inst: Instance, spec: MethodSpec, particles: int, seed: int):
    """Run one solver on an instance (uniform initialization over the map): the runtime's `Beliefs`."""
    from runtime import infer

    return infer(
        build_graph(inst),
        method=spec.method,
        num_particles=particles,
        iterations=spec.iterations,
        seed=seed,
        **spec.options,
    )


def evaluate(inst: Instance, beliefs, kernels: list[GroundTruthKernel] | None) -> dict:
    """Per-node error of the highest-weight particle, kept-particle counts and MMD^2 (when ground truth given)."""
    errors, mmd2, kept = [], [], []
    for v in range(inst.num_nodes):
        name = node_name(v)
        est = beliefs.estimate(name).to(torch.float64).numpy()
        errors.append(float(np.linalg.norm(est - inst.positions[v])))
        keep = keep_mask(beliefs.log_weights[name])
        kept.append(int(keep.sum()))
        if kernels is not None:
            mmd2.append(kernels[v].mmd2(beliefs.particles[name][keep]))
    out = {"errors": errors, "error": float(np.mean(errors)), "kept": kept}
    if kernels is not None:
        out["mmd2_nodes"] = mmd2
        out["mmd2"] = float(np.mean(mmd2))
    return out


def load_records(path: Path) -> list[dict]:
    """Records of a results file; a torn last line (an interrupted write) is ignored."""
    if not path.exists():
        return []
    records = []
    lines = path.read_text().splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError as exc:
            if i == len(lines) - 1:
                break
            raise PerceptionError(f"{path}:{i + 1} is not valid JSON ({exc}); fix or delete the file") from exc
    return records


def _drop_torn_tail(path: Path) -> None:
    """Cut a last line without its newline (a write interrupted mid-record), so appends start on a fresh line."""
    if not path.exists() or path.stat().st_size == 0:
        return
    data = path.read_bytes()
    if data.endswith(b"\n"):
        return
    with path.open("r+b") as fh:
        fh.truncate(data.rfind(b"\n") + 1)


def run_sweep(
    cfg: SweepConfig,
    out: Path,
    log: Callable[[str], None] = print,
    cache_dir: Path | None = None,
) -> list[dict]:
    """Run every task not already in `out/runs.jsonl`; returns the records of this configuration's tasks."""
    torch.set_num_threads(1)
    out.mkdir(parents=True, exist_ok=True)
    results = out / "runs.jsonl"
    cache_dir = out / "gibbs" if cache_dir is None else cache_dir
    existing = {r["key"]: r for r in load_records(results) if "key" in r}
    _drop_torn_tail(results)
    todo = tasks(cfg)
    keys = {t: task_key(cfg, t) for t in todo}
    pending = [t for t in todo if keys[t] not in existing]
    log(f"perception: {len(todo)} tasks, {len(todo) - len(pending)} already in {results}, {len(pending)} to run")
    by_instance: dict[tuple[int, int], list[Task]] = {}
    for t in pending:
        by_instance.setdefault((t.clutter, t.run), []).append(t)
    done = 0
    t_start = time.perf_counter()
    with results.open("a") as fh:
        for (clutter, run), group in by_instance.items():
            seed = instance_seed(cfg.seed, run)
            inst = generate(cfg.problem(clutter), seed)
            t0 = time.perf_counter()
            gt, cached = cached_ground_truth(inst, cfg.gibbs, cache_dir)
            halves = max(gt.diagnostics["halves_mmd2"])
            drift = max(gt.diagnostics.get("drift_mmd2", [math.nan]))  # caches from before the drift check lack it
            took = "cached" if cached else f"{time.perf_counter() - t0:.1f} s"
            log(
                f"  ground truth clutter={clutter} run={run}: {took}, halves MMD^2 max {halves:.4f}, drift max "
                f"{drift:.4f}, 50-sample floor {np.mean(gt.diagnostics['floor_mmd2']):.4f}"
            )
            kernels = [GroundTruthKernel(gt.node(v), gt.bandwidth[v]) for v in range(inst.num_nodes)]
            for t in group:
                spec = cfg.specs[t.method]
                beliefs = solve(inst, spec, t.particles, seed)
                rec = {
                    "key": keys[t],
                    "method": t.method,
                    "clutter": t.clutter,
                    "particles": t.particles,
                    "run": t.run,
                    "nodes": cfg.nodes,
                    "instance_seed": seed,
                    "instance_key": inst.key(),
                    **evaluate(inst, beliefs, kernels),
                    "seconds": float(beliefs.info["seconds"]),
                    "iterations": spec.iterations,
                    "options": spec.options,
                    "gt_halves_mmd2_max": float(halves),
                    "gt_drift_mmd2_max": float(drift),
                    "gt_floor_mmd2": float(np.mean(gt.diagnostics["floor_mmd2"])),
                }
                fh.write(json.dumps(rec) + "\n")
                fh.flush()
                existing[rec["key"]] = rec
                done += 1
                eta = (time.perf_counter() - t_start) / done * (len(pending) - done)
                log(
                    f"[{done}/{len(pending)}] {t.method:<12} clutter={t.clutter:<2} particles={t.particles:<3} "
                    f"run={t.run}: error {rec['error']:.3f} m, MMD^2 {rec['mmd2']:.4f} "
                    f"({rec['seconds']:.2f} s, eta {eta:.0f} s)"
                )
    return [existing[keys[t]] for t in todo]


def _stats(values: Iterable[float]) -> tuple[float, float]:
    v = np.asarray(list(values), dtype=float)
    sem = float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else 0.0
    return float(v.mean()), sem


def summarize(records: list[dict]) -> list[dict]:
    """One entry per (method, clutter, particles): run counts, mean error and MMD^2 with standard errors."""
    groups: dict[tuple, list[dict]] = {}
    for r in records:
        groups.setdefault((r["method"], r["clutter"], r["particles"]), []).append(r)
    out = []

    def order(item):
        method, clutter, particles = item[0]
        rank = METHOD_NAMES.index(method) if method in METHOD_NAMES else len(METHOD_NAMES)
        return (particles, clutter, rank, method)

    for (method, clutter, particles), rs in sorted(groups.items(), key=order):
        err, err_sem = _stats(r["error"] for r in rs)
        mmd, mmd_sem = _stats(r["mmd2"] for r in rs)
        out.append(
            {
                "method": method,
                "clutter": clutter,
                "particles": particles,
                "runs": len(rs),
                "error": err,
                "error_sem": err_sem,
                "error_median": float(np.median([e for r in rs for e in r["errors"]])),
                "mmd2": mmd,
                "mmd2_sem": mmd_sem,
                "gt_floor_mmd2": float(np.mean([r["gt_floor_mmd2"] for r in rs])),
                "gt_halves_mmd2_max": float(max(r["gt_halves_mmd2_max"] for r in rs)),
                "seconds": float(np.mean([r["seconds"] for r in rs])),
            }
        )
    return out
