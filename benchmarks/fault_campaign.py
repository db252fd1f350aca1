"""The fault campaign: each fault of `steinswarm swarm` on the 3-robot crossing and the 8-robot circle, several seeds.

Rows (T in s after the start; robot 1 is the one hit):

- none: no fault (the baseline);
- kill + restart: `--kill 1@1.5+2` (SIGKILL, started again 2 s later where its robot stopped); also with
  `comm.stale_policy = "absent"` (the others forget a silent robot instead of avoiding it where it stopped);
- kill: `--kill 1@1.5` (dead for good; the others must get past its stopped robot); also with "absent";
- partition: `--partition 1@1.5+2` (no belief to or from robot 1 for 2 s);
- clock skew: `--clock-skew 1=0.5` (robot 1's clock 0.5 s ahead the whole run);
- slow client: `--slow-client` (a subscriber that never reads, on every robot).

Per row: runs, robots reached (of those not killed for good; "goal blocked": how many of those that did not reach
ended with their goal blocked by a held robot, `goal_blocked_by` in the agent's status), robot-runs with a
collision, the smallest centre distance, missed control deadlines, the time to rejoin (every other robot has a
summary of the restarted or partitioned robot from after its restart / the partition's end; from the restarted
agent's bridge answering), the restarted agent's time from process start to driving (resumed), how many restarted
robots then stood joining (a neighbour did not plan with them yet) and until when after the restart, with
`--watchdog` the time from a kill until the killed robot stood (its watchdog zeroed the latched command), and the
largest resident memory of any agent.

    PYTHONPATH=. python benchmarks/fault_campaign.py [--seeds 5] [--rows none kill-restart ...]
        [--scenes crossing circle8] [--out fault_campaign_out] [--json FILE] [--reseed N] [--swirl RAD]
        [--obstacle-swirl RAD] [--obstacle-weight W] [--obstacle-power P] [--route on|off]
        [--watchdog]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import statistics
import time
from pathlib import Path

from agent.cli import add_planner_flags, swarm_settings
from agent.config import CommSettings
from agent.faults import parse_faults
from agent.launcher import in_private_netns, netns_command, run_swarm, warm_kernels
from agent.scene import load_swarm_scene

ROWS = {
    "none": ({}, {}),
    "kill-restart": ({"kills": ["1@1.5+2"]}, {}),
    "kill-restart-absent": ({"kills": ["1@1.5+2"]}, {"stale_policy": "absent"}),
    "kill": ({"kills": ["1@1.5"]}, {}),
    "kill-absent": ({"kills": ["1@1.5"]}, {"stale_policy": "absent"}),
    "partition": ({"partitions": ["1@1.5+2"]}, {}),
    "clock-skew": ({"skews": ["1=0.5"]}, {}),
    "slow-client": ({"slow_client": True}, {}),
}
SCENES = {
    "crossing": lambda: load_swarm_scene("crossing", None, False),
    "circle8": lambda: load_swarm_scene("circle", 8, False),
}


def summarize(results: list[dict]) -> dict:
    robots = [r for res in results for r in res["robots"]]
    expected = [r for r in robots if r.get("expected", True)]
    agents = [a for res in results for a in res["agents"]]
    events = [e for res in results for e in res.get("faults", {}).get("events", [])]
    rejoin = [e["rejoin_s"] for e in events if e.get("rejoin_s") is not None]
    driving = [e["driving"] - e["end"] for e in events if e.get("driving") is not None]
    waiting = [e for e in events if e.get("end") is not None]
    stopped = [e["stopped_s"] for e in events if e.get("stopped_s") is not None]
    restarts = [e for e in events if e["fault"] == "kill" and e.get("end") is not None]
    joining = [e["joining_until"] for e in restarts if e.get("joining_until") is not None]
    # robots short of their goals whose agent ended with the goal blocked by a held robot (`goal_blocked_by`)
    blocked = sum(
        not r["reached"] and r.get("expected", True) and bool(a.get("goal_blocked_by"))
        for res in results
        for r, a in zip(res["robots"], res["agents"], strict=True)
    )
    return {
        "runs": len(results),
        "reached": sum(r["reached"] for r in expected),
        "expected": len(expected),
        "blocked": blocked,
        "collisions": sum(r["collided"] for r in robots),
        "min_separation": min(r["min_separation"] for r in robots),
        "missed": sum(a["missed_deadlines"] or 0 for a in agents),
        "steps": sum(a["steps"] or 0 for a in agents),
        "rejoined": f"{len(rejoin)} of {len(waiting)}" if waiting else None,
        "rejoin_s_median": statistics.median(rejoin) if rejoin else None,
        "rejoin_s_max": max(rejoin) if rejoin else None,
        "restart_to_driving_s": max(driving) if driving else None,
        # restarted robots that stood joining (`agent.core.AgentCore.update_join`), and until when after the restart
        "joining": f"{len(joining)} of {len(restarts)}" if restarts else None,
        "joining_until_s_max": max(joining) if joining else None,
        "max_rss_mb": max((a.get("peak_rss_mb") or 0 for a in agents), default=None),
        "stopped_s_max": max(stopped) if stopped else None,  # watchdog runs: kill -> the robot stands
    }


def table_line(scene: str, row: str, s: dict) -> str:
    def f(v, fmt):
        return "-" if v is None else format(v, fmt)

    rejoin = (
        "-"
        if s["rejoined"] is None
        else f"{s['rejoined']}: {f(s['rejoin_s_median'], '.2f')} / {f(s['rejoin_s_max'], '.2f')} s"
    )
    joining = "-" if s["joining"] is None else f"{s['joining']}, until {f(s['joining_until_s_max'], '.1f')}"
    blocked = f" ({s['blocked']} goal blocked)" if s["blocked"] else ""
    return (
        f"| {scene} | {row} | {s['runs']} | {s['reached']} / {s['expected']}{blocked} | {s['collisions']} | "
        f"{s['min_separation']:.2f} m | {s['missed']} of {s['steps']} | {rejoin} | "
        f"{f(s['restart_to_driving_s'], '.1f')} | {joining} | {f(s['stopped_s_max'], '.2f')} | "
        f"{f(s['max_rss_mb'], '.0f')} MB |"
    )


HEADER = (
    "| scene | fault | runs | robots reached | collisions | min separation | missed deadlines | rejoined: median / max "
    "| restart to driving, max [s] | stood joining: runs, until max [s] | killed robot stood after, max [s] "
    "| max memory per agent |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|---|"
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5, help="runs per row, seeds 0..S-1 (default 5)")
    ap.add_argument("--rows", nargs="+", choices=list(ROWS), default=list(ROWS))
    ap.add_argument("--scenes", nargs="+", choices=list(SCENES), default=list(SCENES))
    ap.add_argument("--timeout", type=float, default=40.0, help="s per run (default 40)")
    ap.add_argument("--out", type=Path, default=Path("fault_campaign_out"))
    ap.add_argument("--json", type=Path)
    add_planner_flags(ap)  # every agent's, as `steinswarm swarm` sets them
    ap.add_argument(
        "--watchdog",
        action="store_true",
        help="each robot's simulator and watchdog as processes of their own (`steinswarm swarm --watchdog`; the "
        "campaign then runs in a private network namespace of its own)",
    )
    args = ap.parse_args()
    if args.watchdog and not in_private_netns():
        import subprocess
        import sys

        return subprocess.call(netns_command([sys.executable, __file__, *sys.argv[1:]]))
    planner, _, _ = swarm_settings(args)
    if args.seeds < 1:
        ap.error("--seeds must be >= 1")
    warm_kernels(progress=True)
    print(f"# {time.strftime('%Y-%m-%d %H:%M')}, load {os.getloadavg()[0]:.1f}, {os.cpu_count()} cores")
    print(HEADER, flush=True)
    doc = []
    for scene_name in args.scenes:
        for row in args.rows:
            fault_args, comm = ROWS[row]
            results = []
            for seed in range(args.seeds):
                run_dir = args.out / scene_name / row / f"seed{seed}"
                res = asyncio.run(
                    run_swarm(
                        SCENES[scene_name](),
                        run_dir,
                        seed=seed,
                        planner=planner,
                        comm=CommSettings(**comm),
                        timeout=args.timeout,
                        progress=False,
                        plots=False,
                        faults=parse_faults(**fault_args),
                        watchdog=args.watchdog,
                    )
                )
                results.append(res)
            s = summarize(results)
            doc.append({"scene": scene_name, "fault": row, **s})
            print(table_line(scene_name, row, s), flush=True)
    if args.json:
        args.json.write_text(json.dumps(doc, indent=2))
    bad = [d for d in doc if d["collisions"] or d["reached"] < d["expected"]]
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
