"""The loopback swarm's planning without its runtime, over seeds: `agent.ideal.run_ideal` (every robot's
`AgentCore` in one process on simulated time, ideal links and CPU, an ideal omni robot; `--phases`, `--latency`
and `--resubscribe` add the agents' own control phases and the bridge's delays, `--stall` processes that stall
as on an overloaded CPU, `--board` the simulated MBot's world ticks and `--slam` its pose as the agent sees it).

Where `steinswarm swarm` measures the whole system on this machine, this measures what the planning alone does
with the same configs; the same seed gives the same run. One line per run, then a summary:

    PYTHONPATH=. python benchmarks/ideal_swarm.py --robots 32 --runs 12 [--far-period 1] [--contacts]
        [--bandwidth-scale 0.7 --stall-bandwidth-scale 2] [--phases --latency 1 --resubscribe 2]
        [--stall 0.04 9 [--coast 4]] [--board 25 [--slam 10] [--grid]]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agent.config import CommSettings, PlannerSettings, TrackerSettings
from agent.ideal import COAST_TICKS, Timing, run_ideal
from agent.scene import load_swarm_scene


def print_contact(t, a, b, swarm, pos) -> None:
    """One contact's onset: whether each robot had the other in its neighbourhood and the age of the summary it
    had of it, both at the end of the control step the contact began in (the swarm's state), and how many robots
    were within 0.5 m of each."""
    cores, sa, sb = swarm.cores, swarm.links[a][b].latest, swarm.links[b][a].latest
    d = ((pos[:, None] - pos[None]) ** 2).sum(-1) ** 0.5
    print(
        f"  contact t={t:.2f} s robots {a}-{b} at {d[a, b]:.3f} m: in each other's neighbourhood "
        f"{b in cores[a].near}/{a in cores[b].near}, summary age {swarm.now - sa.t0:.2f}/{swarm.now - sb.t0:.2f} s, "
        f"robots within 0.5 m {int((d[a] < 0.5).sum()) - 1}/{int((d[b] < 0.5).sum()) - 1}"
        + "".join(
            f", robot {r} stalled {stall[0]:.2f} s ago for {stall[1]:.2f} s"
            for r in (a, b)
            if (stall := swarm.last_stall(r)) is not None
        )
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="circle", help="swarm scene (default circle)")
    ap.add_argument("--robots", type=int, default=32, help="robots (default 32)")
    ap.add_argument("--runs", type=int, default=1, help="runs, seeds S, S+1, ... (default 1)")
    ap.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    ap.add_argument("--timeout", type=float, default=60.0, help="simulated s per run (default 60)")
    ap.add_argument("--iterations", type=int, help="SVBP iterations per control step (default: the config's)")
    ap.add_argument("--max-neighbours", type=int, help="comm.max_neighbours (default: the config's)")
    ap.add_argument("--bandwidth-scale", type=float, help="planner.bandwidth_scale (default: the config's)")
    ap.add_argument("--stall-bandwidth-scale", type=float, help="planner.stall_bandwidth_scale (default: the config's)")
    ap.add_argument("--far-period", type=float, help="comm.far_period (default: the config's)")
    ap.add_argument("--rank-margin", type=float, help="comm.rank_margin (default: the config's)")
    ap.add_argument("--mutual", choices=("on", "off"), help="comm.mutual (default: the config's)")
    ap.add_argument("--guard-clearance", type=float, help="tracker.guard_clearance (default: the config's)")
    ap.add_argument("--tracker-rate", type=float, help="tracker.rate_hz (default: the config's)")
    ap.add_argument("--phases", action="store_true", help="each robot steps at its own phase (as agents do)")
    ap.add_argument("--latency", type=int, default=0, help="tracker ticks a summary takes to arrive (default 0)")
    ap.add_argument(
        "--resubscribe", type=int, default=0, help="tracker ticks before a neighbourhood change reaches the senders"
    )
    ap.add_argument(
        "--stall",
        type=float,
        nargs=2,
        metavar=("P", "TICKS"),
        default=(0.0, 0),
        help="each robot's process stalls with probability P per tick for TICKS ticks (default: never)",
    )
    ap.add_argument(
        "--coast",
        type=int,
        default=COAST_TICKS,
        help=f"the longest stall (ticks) a robot drives through on its latched command; it stands in longer ones "
        f"(default {COAST_TICKS}: what the in-process world catches up)",
    )
    ap.add_argument(
        "--board",
        type=float,
        default=0.0,
        metavar="HZ",
        help="each robot is the simulated MBot, its world ticking at HZ (the loopback swarm's: 25); "
        "default: an ideal robot moved exactly by each command",
    )
    ap.add_argument(
        "--slam",
        type=float,
        default=0.0,
        metavar="HZ",
        help="with --board: the agents see the SLAM pose at HZ (the loopback swarm's: 10), carried forward; "
        "default: the pose of every board tick",
    )
    ap.add_argument("--grid", action="store_true", help="with --board: the agents' timers on the tracker's grid")
    ap.add_argument("--contacts", action="store_true", help="print each contact's onset")
    ap.add_argument(
        "--plan-gap",
        action="store_true",
        help="print how far the tracked plans lay from the particles' mean 1, 2 and 4 steps ahead (what a "
        "neighbour would take without the summary's plan)",
    )
    ap.add_argument("--json", type=Path, help="write the runs' results here")
    args = ap.parse_args()
    try:
        timing = Timing(
            phases=args.phases,
            latency=args.latency,
            resubscribe=args.resubscribe,
            stall=tuple(args.stall),
            coast=args.coast,
            board_hz=args.board,
            slam_hz=args.slam,
            grid=args.grid,
        )
    except ValueError as exc:
        ap.error(str(exc))
    planner, comm, tracker = PlannerSettings(), CommSettings(), TrackerSettings()
    if args.iterations is not None:
        planner = replace(planner, iterations=args.iterations)
    for name in ("bandwidth_scale", "stall_bandwidth_scale"):
        if getattr(args, name) is not None:
            planner = replace(planner, **{name: getattr(args, name)})
    if args.max_neighbours is not None:
        comm = replace(comm, max_neighbours=args.max_neighbours)
    if args.mutual is not None:
        comm = replace(comm, mutual=args.mutual == "on")
    for name in ("far_period", "rank_margin"):
        if getattr(args, name) is not None:
            comm = replace(comm, **{name: getattr(args, name)})
    if args.guard_clearance is not None:
        tracker = replace(tracker, guard_clearance=args.guard_clearance)
    if args.tracker_rate is not None:
        tracker = replace(tracker, rate_hz=args.tracker_rate)
    scene = load_swarm_scene(args.scene, args.robots)
    results = []
    for k in range(args.runs):
        t = time.perf_counter()
        r = run_ideal(
            scene,
            args.seed + k,
            args.timeout,
            planner,
            comm,
            tracker,
            print_contact if args.contacts else None,
            timing,
        )
        results.append(r)
        print(
            f"seed {r['seed']}: {'all reached' if r['all_reached'] else 'NOT all reached'}, "
            f"{len(r['pairs_in_contact'])} pairs in contact ({len(r['collided'])} robots), "
            f"closest {r['closest']:.3f} m, last arrival {r['last_arrival']} s, guarded {r['guarded']} ticks, "
            f"{r['stalls']} stalls, neighbourhoods of {r['neighbourhood'][0]:.2f} robots (at most "
            f"{r['neighbourhood'][1]}), {r['changes']:.2f} changes per robot and s, "
            f"{r['step_ms']:.1f} ms per robot and step ({time.perf_counter() - t:.0f} s)",
            flush=True,
        )
        if args.plan_gap:
            for k, (med, p90, p99, top) in r["plan_gap"].items():
                print(
                    f"  tracked plan to particle mean {k} steps ahead: median {med:.3f} m, 90 % {p90:.3f}, "
                    f"99 % {p99:.3f}, max {top:.3f}"
                )
    clean = sum(r["all_reached"] and not r["collided"] for r in results)
    closest = [r["closest"] for r in results if r["closest"] is not None]
    print(
        f"{clean} of {len(results)} runs with every robot at its goal and no contact; robots collided "
        f"{sum(len(r['collided']) for r in results)}; closest {min(closest, default=float('nan')):.3f} m"
    )
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
