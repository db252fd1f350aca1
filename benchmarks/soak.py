"""The soak: an 8-robot loopback swarm that keeps getting new goals for 10 minutes, then stops by itself.

The robots start on a circle; whenever all of them have arrived (or 30 s passed) every robot gets the goal of
the robot k places further round the circle (k = 1, 2, ... in turn, so the crossings differ). Every 10 s each
agent's resident memory and open file descriptors (Linux /proc) and missed deadlines (its `status`) are sampled.

Reported: goal rounds completed, robot-goals reached, collisions and the smallest centre distance over the whole
run (from the simulators' ground truth), memory growth per agent after warm-up (the first sample 30 s or more
into the run against the last), open file descriptors (the same samples), missed deadlines in all and the
largest number in one 10 s window (a burst), and the control step's median.

    PYTHONPATH=. python benchmarks/soak.py [--robots 8] [--minutes 10] [--out soak_out] [--json FILE]
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import math
import os
import secrets
import statistics
import time
from pathlib import Path

import numpy as np

from agent.config import CommSettings, PlannerSettings
from agent.fleet import fleet_to_toml
from agent.launcher import (
    agent_configs,
    free_ports,
    proc_usage,
    spawn_agent,
    start_together,
    stop_agents,
    swarm_fleet,
    warm_kernels,
)
from agent.metrics import GOAL_TOLERANCE, metrics
from agent.monitor import Monitor
from agent.scene import load_swarm_scene


def open_fds(pid: int) -> int | None:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None


async def soak(n: int, minutes: float, out: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    scene = load_swarm_scene("circle", n, False)
    ports, token = free_ports(n), secrets.token_hex(8)
    cfgs = agent_configs(scene, ports, token, PlannerSettings(), CommSettings())
    circle = [tuple(s) for s in scene.starts]
    pairs = zip(scene.starts, scene.goals, strict=True)
    starts = [(s[0], s[1], math.atan2(g[1] - s[1], g[0] - s[0])) for s, g in pairs]
    (out / "fleet.toml").write_text(fleet_to_toml(swarm_fleet(scene, ports, starts)))
    warm_kernels(progress=True)
    procs = [spawn_agent(c, st, out) for c, st in zip(cfgs, starts, strict=True)]
    monitor = Monitor({i: f"ws://127.0.0.1:{ports[i]}" for i in range(n)}, token)
    goals = {i: tuple(scene.goals[i]) for i in range(n)}
    samples, rounds, reached, shift = [], 0, 0, n // 2
    try:
        await monitor.connect(60.0, procs)
        await start_together(monitor, procs, 60.0)
        t0 = time.time()
        round_start, next_sample = t0, t0
        print(f"{n} robots driving; soak for {minutes:g} min", flush=True)
        while time.time() - t0 < minutes * 60:
            now = time.time()
            arrived = all(monitor.distance(i, goals[i]) < GOAL_TOLERANCE for i in range(n))
            if arrived or now - round_start > 30.0:
                rounds += 1
                reached += sum(monitor.distance(i, goals[i]) < GOAL_TOLERANCE for i in range(n))
                shift = shift % (n - 1) + 1  # the goal k places round: 1, 2, ..., n-1, 1, ...
                start_idx = {i: min(range(n), key=lambda j: math.dist(circle[j], goals[i])) for i in range(n)}
                goals = {i: circle[(start_idx[i] + shift) % n] for i in range(n)}
                await asyncio.gather(
                    *(monitor.clients[i].call("goal", {"x": goals[i][0], "y": goals[i][1]}) for i in range(n))
                )
                round_start = now
                print(
                    f"  t={now - t0:5.0f}s  round {rounds} ({'all arrived' if arrived else '30 s'}); new goals "
                    f"{shift} places round",
                    flush=True,
                )
            if now >= next_sample:
                next_sample += 10.0
                st = await monitor.poll()
                samples.append(
                    {
                        "t": now - t0,
                        "rss_mb": [(proc_usage(p.popen.pid) or (0, math.nan))[1] for p in procs],
                        "fds": [open_fds(p.popen.pid) for p in procs],
                        "missed": [st.get(i, {}).get("loop", {}).get("missed_deadlines") for i in range(n)],
                        "step_ms_median": [st.get(i, {}).get("loop", {}).get("step_ms_median") for i in range(n)],
                    }
                )
            await asyncio.sleep(0.05)
        t_end = time.time()
        for p in procs:
            if p.popen.poll() is not None:
                raise RuntimeError(f"agent {p.id} exited with {p.popen.returncode}; see {p.log_path}")
    finally:
        await monitor.close()
        stop_agents(procs)
    tracks = {i: np.array(monitor.tracks[i], dtype=np.float64).reshape(-1, 3) for i in range(n)}
    robots, _, _ = metrics(tracks, goals, t0, t_end)
    warm = next((s for s in samples if s["t"] >= 30.0), samples[0])  # after warm-up: links up, first rounds done
    last = samples[-1]
    missed = [sum(m or 0 for m in s["missed"]) for s in samples]
    bursts = [b - a for a, b in itertools.pairwise(missed)]
    result = {
        "robots": n,
        "minutes": minutes,
        "rounds": rounds,
        "goals_reached": reached,
        "goals_set": rounds * n,
        "collisions": sum(r["collided"] for r in robots),
        "min_separation": min(r["min_separation"] for r in robots),
        "rss_mb_after_warmup": warm["rss_mb"],
        "rss_mb_end": last["rss_mb"],
        "rss_growth_mb_max": max(b - a for a, b in zip(warm["rss_mb"], last["rss_mb"], strict=True)),
        "fds_after_warmup": warm["fds"],
        "fds_end": last["fds"],
        "missed_deadlines": missed[-1],
        "missed_in_one_window_max": max(bursts, default=0),
        "step_ms_median": statistics.median(v for v in last["step_ms_median"] if v is not None),
        "samples": samples,
    }
    (out / "soak.json").write_text(json.dumps(result, indent=2))
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, default=8)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--out", type=Path, default=Path("soak_out"))
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    if args.robots < 2 or not 0 < args.minutes <= 120:
        ap.error("--robots must be >= 2 and --minutes in (0, 120]")
    r = asyncio.run(soak(args.robots, args.minutes, args.out))
    if args.json:
        args.json.write_text(json.dumps(r, indent=2))
    print(
        f"{r['rounds']} rounds, {r['goals_reached']} of {r['goals_set']} goals reached, {r['collisions']} robots "
        f"collided (closest {r['min_separation']:.2f} m); memory growth after warm-up <= {r['rss_growth_mb_max']:.1f} "
        f"MB per agent; open fds {r['fds_after_warmup']} -> {r['fds_end']}; missed deadlines {r['missed_deadlines']} "
        f"(at most {r['missed_in_one_window_max']} in 10 s); step median {r['step_ms_median']:.1f} ms"
    )
    return 0 if r["collisions"] == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
