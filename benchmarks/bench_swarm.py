"""The scale curve of the loopback swarm: N robots on a circle swapping to the antipodes, one run per N.

For each N: every robot reached its goal without collision; the control step's median (of the agents' medians) and
worst p95; missed deadlines as a share of all control steps; CPU per agent process as a fraction of one core and
resident memory per agent (medians over the agents, over the driving phase); belief summaries received and KB of
summaries sent per second per robot (medians); time to goal (median, max); neighbourhood joins and leaves per
robot and second (a crowd's churn). The load average is printed before and after each run: the machine may be
shared.

    PYTHONPATH=. python benchmarks/bench_swarm.py [--robots 4 8 16 32] [--timeout 90] [--out bench_swarm_out]
        [--json FILE] [--iterations I] [comm.* overrides: --radius R --max-neighbours K --far-period S
        --plan-period S --hysteresis H --rank-margin M --publish iteration|step --stale-policy absent|predict]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
from dataclasses import replace
from pathlib import Path

from agent.config import CommSettings, PlannerSettings
from agent.launcher import run_swarm
from agent.scene import circle_scene

COMM = {
    "radius": float,
    "max_neighbours": int,
    "far_period": float,
    "plan_period": float,
    "hysteresis": float,
    "rank_margin": float,
    "publish": str,
    "stale_policy": str,
}


def row(n: int, result: dict) -> dict:
    agents, robots = result["agents"], result["robots"]
    steps = sum(a["steps"] or 0 for a in agents)
    missed = sum(a["missed_deadlines"] or 0 for a in agents)
    ttg = [r["time_to_goal"] for r in robots if r["time_to_goal"] is not None]
    # neighbourhood joins and leaves (each agent counts them from its start)
    changes = sum((ln["joined"] or 0) + (ln["left"] or 0) for a in agents for ln in a["links"].values())

    def med(key: str, sub: str | None = None) -> float | None:
        vals = [(a.get(key) or {}).get(sub) if sub else a.get(key) for a in agents]
        vals = [v for v in vals if v is not None]
        return statistics.median(vals) if vals else None

    return {
        "robots": n,
        "ok": result["all_reached"] and not result["any_collision"],
        "reached": sum(r["reached"] for r in robots),
        "collisions": sum(r["collided"] for r in robots),
        "min_separation": min((r["min_separation"] for r in robots if r["min_separation"] is not None), default=None),
        "step_ms_median": med("step_ms_median"),
        "step_ms_p95_worst": max((a["step_ms_p95"] or 0 for a in agents), default=None),
        "missed": missed,
        "steps": steps,
        "missed_pct": 100 * missed / steps if steps else None,
        "cpu_fraction": med("cpu_fraction"),
        "rss_mb": med("rss_mb"),
        "received_per_s": med("traffic", "received_per_s"),
        "sent_kB_per_s": med("traffic", "sent_kB_per_s"),
        "neighbourhood_max": max((len(a["neighbourhood"] or []) for a in agents), default=0),
        "changes_per_s": changes / len(agents) / result["duration"] if agents and result["duration"] else None,
        "ttg_median": statistics.median(ttg) if ttg else None,
        "ttg_max": max(ttg) if len(ttg) == len(robots) else None,
        "duration": result["duration"],
    }


def fmt(v: float | None, spec: str = ".1f") -> str:
    return "-" if v is None else format(v, spec)


def table(rows: list[dict]) -> str:
    lines = [
        "| robots | all reached, no collision | step ms median / worst p95 | missed deadlines | CPU per agent "
        "[core] | memory per agent [MB] | beliefs received per robot [/s] | sent per robot [KB/s] | time to goal "
        "median / max [s] | neighbourhood changes per robot [/s] | load before / after |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ok = "yes" if r["ok"] else f"**no** ({r['reached']} reached, {r['collisions']} collided)"
        lines.append(
            f"| {r['robots']} | {ok} | {fmt(r['step_ms_median'])} / {fmt(r['step_ms_p95_worst'])} | "
            f"{r['missed']} of {r['steps']} ({fmt(r['missed_pct'], '.2f')} %) | {fmt(r['cpu_fraction'], '.3f')} | "
            f"{fmt(r['rss_mb'], '.0f')} | {fmt(r['received_per_s'])} | {fmt(r['sent_kB_per_s'], '.0f')} | "
            f"{fmt(r['ttg_median'])} / {fmt(r['ttg_max'])} | {fmt(r['changes_per_s'])} | "
            f"{r['load_before']:.1f} / {r['load_after']:.1f} |"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[4, 8, 16, 32])
    ap.add_argument("--timeout", type=float, default=90.0)
    ap.add_argument("--out", default="bench_swarm_out")
    ap.add_argument("--json", default=None)
    ap.add_argument("--iterations", type=int, default=None)
    for name in COMM:
        ap.add_argument("--" + name.replace("_", "-"), type=COMM[name])
    args = ap.parse_args()
    comm = CommSettings()
    for name in COMM:
        if getattr(args, name) is not None:
            comm = replace(comm, **{name: getattr(args, name)})
    planner = PlannerSettings() if args.iterations is None else PlannerSettings(iterations=args.iterations)
    print(f"# comm: {comm}\n# planner: {planner}", flush=True)
    rows = []
    for n in args.robots:
        load_before = os.getloadavg()[0]
        result = asyncio.run(
            run_swarm(
                circle_scene(n, name="circle"),
                Path(args.out) / f"n{n}",
                planner=planner,
                comm=comm,
                timeout=args.timeout,
                startup_timeout=180.0,
                progress=False,
                plots=False,
            )
        )
        rows.append({**row(n, result), "load_before": load_before, "load_after": os.getloadavg()[0]})
        print(table(rows[-1:]).splitlines()[-1], flush=True)
    print()
    print(table(rows))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
