"""`infer(graph, method, ...)`: run SVBP or PBP on a factor graph and return its particle beliefs."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping

import torch

from runtime.beliefs import Beliefs, check_potentials, initial_particles, to_beliefs
from runtime.errors import GraphError
from runtime.graph import FactorGraph, compile_graph
from runtime.pbp import PBP, PBPOptions
from runtime.svbp import SVBP, SVBPOptions

METHODS: dict[str, tuple[type, type]] = {"svbp": (SVBP, SVBPOptions), "pbp": (PBP, PBPOptions)}


def make_options(method: str, options: Mapping) -> object:
    """Build the options dataclass of `method`, naming any option it does not know."""
    if method not in METHODS:
        raise GraphError(f"method must be one of {sorted(METHODS)}, got {method!r}")
    cls = METHODS[method][1]
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(options) - known)
    if unknown:
        raise GraphError(f"unknown option(s) {unknown} for method {method!r} (known: {sorted(known)})")
    return cls(**options)


def infer(
    graph: FactorGraph,
    method: str = "svbp",
    num_particles: int = 50,
    iterations: int = 100,
    init: Mapping | None = None,
    seed: int | None = 0,
    dtype: torch.dtype | None = None,
    callback: Callable[[int, dict], None] | None = None,
    **options,
) -> Beliefs:
    """Particle beliefs of every node of `graph`.

    method: "svbp" (options: weighting, optimizer, step_size, bandwidth, tol, final_sweeps, betas, reset_every,
    reset_threshold; defaults `SVBPOptions`: density weighting, Adam 0.1, resets every 20 iterations, chosen by the
    sweep in docs/perception.md) or "pbp" (options: weighting, jitter, final_sweeps, resample_last).
    init: `{name: (N, dim)}` starting particles (others from each node's init spec); seed fixes every random draw.
    callback(iteration, info) is called after every iteration (progress, diagnostics).
    """
    if not isinstance(graph, FactorGraph):
        raise GraphError(f"graph must be a FactorGraph, got {type(graph).__name__}")
    opts = make_options(method, options)
    if isinstance(num_particles, bool) or not isinstance(num_particles, int) or num_particles < 2:
        raise GraphError(f"num_particles must be an int >= 2, got {num_particles!r}")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 0:
        raise GraphError(f"iterations must be an int >= 0, got {iterations!r}")
    if dtype is None:
        given = [torch.as_tensor(v).dtype for v in (init or {}).values()]
        dtype = given[0] if given and given[0].is_floating_point else torch.float32
    if dtype not in (torch.float32, torch.float64):
        raise GraphError(f"dtype must be torch.float32 or torch.float64, got {dtype}")

    cg = compile_graph(graph)
    gen = torch.Generator().manual_seed(0 if seed is None else int(seed))
    xs = initial_particles(graph, cg, num_particles, init, gen, dtype)
    check_potentials(graph, cg, xs)

    algo_cls = METHODS[method][0]
    algo = algo_cls(cg, opts)
    state = algo.init(xs, gen)
    tol = getattr(opts, "tol", None)
    converged = False
    t0 = time.perf_counter()
    for k in range(iterations):
        if method == "pbp":
            state, info = algo.step(state, last=k == iterations - 1)
        else:
            state, info = algo.step(state)
        if callback is not None:
            callback(k + 1, info)
        if tol is not None and info["max_move"] < tol:
            converged = True
            break
    elapsed = time.perf_counter() - t0
    state = algo.finalize(state)
    return to_beliefs(
        cg,
        state.xs,
        state.log_weights,
        method,
        iterations=state.iteration,
        converged=converged,
        info={"seconds": elapsed, "options": dataclasses.asdict(opts)},
    )
