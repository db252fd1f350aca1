"""`steinswarm plan`: the paper's simulated multi-robot planning experiments (section VI)."""

from __future__ import annotations

import argparse
import math
import sys

DESCRIPTION = """\
Simulate multi-robot planning on the paper's scenes with SVBP-MPC and the baselines, and write metrics and figures.

Each run steps all robots of a scene (double integrators, acceleration clipped to 5 m/s^2, speed to 3 m/s: the
paper's limits; --sim-limits changes them) until every robot has arrived within 0.30 m and slowed down, or the time
limit passes. A robot succeeds if it ends within
0.30 m of its goal and never collided (centre distance <= 2 x robot radius). Results are written as runs finish:
DIR/results.json (and --json FILE), DIR/pass_rate.png, DIR/path_time.png, one DIR/traj_<scene>_<method>.png per
scene and method (its first run), and with --animate DIR/anim_<scene>_<method>.gif.

methods: svbp (SVBP-MPC), gabp (Gaussian BP), orca (ORCA, radius 0.2 m), orca-0.4 (ORCA, radius 0.4 m),
stein (single-robot Stein MPC, no inter-robot factors). Give several as a comma list, or "paper" for
svbp,gabp,orca,orca-0.4.
"""


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "plan",
        help="simulated multi-robot planning: SVBP-MPC vs GaBP and ORCA (paper section VI)",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--scene", default="all", help="scene file, shipped scene name, or 'all' for the paper's five")
    p.add_argument("--method", default="svbp", help="method(s), comma-separated, or 'paper' (default: svbp)")
    p.add_argument("--runs", type=int, default=10, help="runs per scene and method, seeds seed..seed+runs-1")
    p.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    p.add_argument("--particles", type=int, default=50, help="SVBP particles per robot (default 50)")
    p.add_argument("--iterations", type=int, default=30, help="SVBP iterations per control step (default 30)")
    p.add_argument(
        "--init-iterations",
        type=int,
        default=None,
        help="extra SVBP iterations before the first control step (default 0)",
    )
    p.add_argument("--weighting", choices=("uniform", "belief"), default="uniform", help="SVBP message weights")
    p.add_argument("--radius", type=float, default=0.7, help="collision factor radius r in m (default 0.7)")
    p.add_argument(
        "--swirl",
        type=float,
        default=0.0,
        help="turn each robot-robot repulsion gradient counter-clockwise by this many rad, so robots meeting "
        "head-on both veer right (beyond the paper; default 0)",
    )
    p.add_argument(
        "--obstacle-swirl",
        type=float,
        default=0.0,
        help="turn the obstacle cost's gradient counter-clockwise by this many rad (beyond the paper; default 0)",
    )
    p.add_argument(
        "--obstacle-weight",
        type=float,
        default=None,
        help="the obstacle cost's weight at the first plan step, falling to 5/6 of it at the last (default "
        "15000, the paper's; SVBP and GaBP)",
    )
    p.add_argument(
        "--obstacle-power",
        type=float,
        default=None,
        help="the obstacle cost's power of its penetration into the margin (default 1.3, the paper's; the agents "
        "use 4)",
    )
    p.add_argument(
        "--estimate",
        choices=("best", "mode_mean"),
        default="best",
        help="SVBP's executed control: of the highest-weight particle (best, the paper) or the mean of its mode",
    )
    p.add_argument(
        "--backend",
        choices=("numba", "torch"),
        default="numba",
        help="SVBP planner backend: numba (default, fused kernels) or torch (readable, autograd, slower)",
    )
    p.add_argument(
        "--reseed",
        type=int,
        default=None,
        help="particles of a stalled robot re-drawn per step (default 3; 0 = the paper's planner)",
    )
    p.add_argument("--step-size", type=float, default=None, help="SVBP's Adam step (default 0.05)")
    p.add_argument(
        "--bandwidth-scale",
        type=float,
        default=None,
        help="SVBP's kernel bandwidth as a multiple of the median heuristic, for a robot on its way (default "
        "0.7; 1 = the paper's median heuristic, < 1 a narrower kernel)",
    )
    p.add_argument(
        "--stall-bandwidth-scale",
        type=float,
        default=None,
        help="the same for a stalled robot (default 2.5; a wider kernel spreads its particles round what blocks it)",
    )
    p.add_argument(
        "--score-clip",
        type=float,
        default=None,
        help="cap on the norm of each SVBP particle's unary score for a robot on its way (default 200; 0 = none, "
        "the paper's planner)",
    )
    p.add_argument(
        "--score-clip-hold",
        type=float,
        default=None,
        help="seconds after a robot's last stall before its score is capped again (default 3)",
    )
    p.add_argument("--time-limit", type=float, default=None, help="simulated seconds per run (default: scene's, 60)")
    p.add_argument(
        "--sim-limits",
        default="5,3",
        metavar="ACCEL,SPEED",
        help="the simulated robots' acceleration [m/s^2] and speed [m/s] limits, the same for every method (default "
        "5,3, the paper's; 3,2 are the planners' soft bounds)",
    )
    p.add_argument("--out", default="results/planning", help="output folder (default results/planning)")
    p.add_argument("--json", default=None, help="also write the results JSON here")
    p.add_argument("--animate", action="store_true", help="write an animated GIF per scene and method")
    p.add_argument("--quiet", action="store_true", help="only one line per run")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import json
    import time
    from pathlib import Path

    from experiments.planning.controllers import METHODS, make_controller
    from experiments.planning.plots import animation, summary_figures, trajectory_figure
    from experiments.planning.scenes import load_scene, resolve
    from experiments.planning.sim import robot_metrics, run_summary, simulate
    from steinswarm.errors import CommandLineError

    methods = ["svbp", "gabp", "orca", "orca-0.4"] if args.method == "paper" else args.method.split(",")
    for m in methods:
        if m not in METHODS:
            raise CommandLineError(f"unknown method {m!r} (expected one of {', '.join(METHODS)} or 'paper')")
    if args.runs < 1 or args.particles < 2 or args.iterations < 1 or args.radius <= 0:
        raise CommandLineError(
            f"--runs and --iterations must be >= 1, --particles >= 2, --radius > 0, got --runs {args.runs}, "
            f"--iterations {args.iterations}, --particles {args.particles}, --radius {args.radius}"
        )
    if args.init_iterations is not None and not 0 <= args.init_iterations <= 10_000:
        raise CommandLineError(f"--init-iterations must be in [0, 10000], got {args.init_iterations}")
    if args.reseed is not None and not 0 <= args.reseed < args.particles:
        raise CommandLineError(f"--reseed must be in [0, --particles), got {args.reseed}")
    for flag, angle in (("--swirl", args.swirl), ("--obstacle-swirl", args.obstacle_swirl)):
        if not abs(angle) < math.pi / 2:
            raise CommandLineError(f"{flag} must be in (-pi/2, pi/2) rad, got {angle}")
    w = args.obstacle_weight
    if w is not None and not (math.isfinite(w) and w > 0):
        raise CommandLineError(f"--obstacle-weight must be a finite number > 0, got {w}")
    power = args.obstacle_power
    if power is not None and not (math.isfinite(power) and 1 <= power <= 6):
        raise CommandLineError(f"--obstacle-power must be in [1, 6], got {power}")
    if args.step_size is not None and not (math.isfinite(args.step_size) and args.step_size > 0):
        raise CommandLineError(f"--step-size must be a finite number > 0, got {args.step_size}")
    for flag in ("bandwidth_scale", "stall_bandwidth_scale"):
        v = getattr(args, flag)
        if v is not None and not (math.isfinite(v) and v > 0):
            raise CommandLineError(f"--{flag.replace('_', '-')} must be a finite number > 0, got {v}")
    for flag in ("score_clip", "score_clip_hold"):
        v = getattr(args, flag)
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise CommandLineError(f"--{flag.replace('_', '-')} must be a finite number >= 0, got {v}")
    try:
        limits = tuple(float(v) for v in args.sim_limits.split(","))
    except ValueError:
        limits = ()
    if len(limits) != 2 or not all(math.isfinite(v) and v > 0 for v in limits):
        raise CommandLineError(f"--sim-limits must be ACCEL,SPEED, two numbers > 0, got {args.sim_limits!r}")
    scenes = [load_scene(s) for s in resolve(args.scene)]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results: dict = {"command": " ".join(sys.argv), "sim_limits": {"accel": limits[0], "speed": limits[1]}, "runs": []}

    def save() -> None:
        text = json.dumps(results, indent=1)
        (out / "results.json").write_text(text)
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(text)
        summary_figures(results["runs"], out)

    obstacle_cost = {}  # shared by the planners that take the cost (SVBP, its Stein-only variant, GaBP)
    if w is not None:
        obstacle_cost["obstacle_weight"] = (w, w * 5 / 6)
    if power is not None:
        obstacle_cost["obstacle_power"] = power
    total = len(scenes) * len(methods) * args.runs
    done = 0
    for scene in scenes:
        for method in methods:
            for r in range(args.runs):
                seed = args.seed + r
                options = {}
                if method == "gabp" and obstacle_cost:
                    options = {"costs": obstacle_cost}
                if method in ("svbp", "stein"):
                    options = {
                        "weighting": args.weighting,
                        "costs": {
                            "collision_radius": args.radius,
                            "collision_swirl": args.swirl,
                            "obstacle_swirl": args.obstacle_swirl,
                        },
                    }
                    options["costs"].update(obstacle_cost)
                    options["backend"] = args.backend
                    options["estimate"] = args.estimate
                    if args.reseed is not None:
                        options["reseed"] = args.reseed
                    if args.init_iterations is not None:
                        options["init_iterations"] = args.init_iterations
                    if args.step_size is not None:
                        options["step_size"] = args.step_size
                    for flag in ("bandwidth_scale", "stall_bandwidth_scale", "score_clip", "score_clip_hold"):
                        if getattr(args, flag) is not None:
                            options[flag] = getattr(args, flag)
                ctrl = make_controller(method, args.particles, args.iterations, **options)
                t0 = time.time()

                def progress(k, t, dist, scene=scene, method=method, seed=seed):
                    if not args.quiet:
                        near = int((dist <= scene.goal_tolerance).sum())
                        print(
                            f"  {scene.name} {method} seed {seed}: t = {t:5.1f} s, {near}/{len(dist)} at goal, "
                            f"max distance {dist.max():.2f} m",
                            flush=True,
                        )

                rec = simulate(scene, ctrl, seed, args.time_limit, progress, args.animate, limits)
                summary = run_summary(scene, rec)
                summary["wall_s"] = round(time.time() - t0, 2)
                results["runs"].append(summary)
                done += 1
                n_ok = sum(rb["reached"] for rb in summary["robots"])
                n_col = sum(rb["collided"] for rb in summary["robots"])
                print(
                    f"[{done}/{total}] {scene.name} {method} seed {seed}: {n_ok}/{scene.num_robots} reached, "
                    f"{n_col} collided, {summary['sim_time']:.1f} s simulated, step {summary['step_ms_median']:.1f} ms "
                    f"median, {summary['wall_s']:.0f} s wall",
                    flush=True,
                )
                if r == 0:
                    trajectory_figure(scene, rec, robot_metrics(scene, rec), out / f"traj_{scene.name}_{method}.png")
                    if args.animate:
                        animation(scene, rec, out / f"anim_{scene.name}_{method}.gif")
                save()
    print(f"wrote {out / 'results.json'}" + (f" and {args.json}" if args.json else ""))
    return 0
