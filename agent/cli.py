"""Subcommands of the agent: `steinswarm agent` (one robot) and `steinswarm swarm` (a loopback swarm).

Registration is argparse only; the handlers check the arguments (the swarm's flags that set agent config fields go
through the config's own checks, `swarm_settings`) and import torch, websockets and lcm.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from steinswarm.errors import CommandLineError

if TYPE_CHECKING:
    from agent.config import CommSettings, PlannerSettings, TrackerSettings


def _start(text: str) -> tuple[float, float, float]:
    parts = [float(v) for v in text.split(",")]
    if len(parts) == 2:
        parts.append(0.0)
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected X,Y[,THETA], got {text!r}")
    return tuple(parts)  # type: ignore[return-value]


def register(subparsers: argparse._SubParsersAction) -> None:
    ag = subparsers.add_parser(
        "agent",
        help="run the SVBP-MPC agent of one robot (plans with its neighbours over the bridge, drives its MBot)",
        description=(
            "Run one robot's agent: plans with decentralized SVBP-MPC, exchanges belief summaries over the "
            "websocket bridge with its neighbours (listed in the config, taken from --fleet, or found on the "
            "network with comm.discover = true; full rate from the nearest, throttled from the rest), and drives "
            "the MBot over LCM "
            "(deadman included; run `steinswarm watchdog` next to it on a real robot). Services: goal, stop, "
            "resume (commanding, need the token), belief, plan, status. Ctrl-C or SIGTERM stops the robot."
        ),
    )
    ag.add_argument("--config", required=True, metavar="FILE", help="agent config (TOML); see docs/agent.md")
    ag.add_argument(
        "--fleet",
        metavar="FILE",
        help="fleet file (TOML, [[robot]] id, url): every other robot in it is a neighbour; the config's own "
        "[[neighbours]] override the fleet's entry of the same id",
    )
    ag.add_argument("--sim", type=_start, metavar="X,Y[,THETA]", help="simulate the MBot in-process at this start")
    ag.add_argument("--sim-seed", type=int, default=0, help="seed of the simulated MBot")
    ag.add_argument("--record", metavar="PATH", help="record this process's LCM traffic to an LCM log")
    ag.add_argument("--ready-file", metavar="PATH", help="write the bound bridge port here once serving")
    ag.add_argument(
        "--log-level",
        default="INFO",
        help="logging level (default INFO: start-up, kernel cache, goals, arrival, bridge connections)",
    )
    ag.set_defaults(handler=_agent)

    sw = subparsers.add_parser(
        "swarm",
        help="run a loopback swarm: one agent process per simulated MBot on 127.0.0.1, with a monitor",
        description=(
            "Start one agent process per robot on 127.0.0.1, each with its simulated MBot on an in-process LCM "
            "bus (memq://), plus a monitor that watches every robot through the bridge and stops when all robots "
            "reached their goals or at the timeout. Default scene: the paper's real-robot experiment, 3 omni "
            "MBots crossing paths in a 3 m x 3 m room. Writes a trajectory plot, distance-to-goal over time, "
            "metrics.json and each robot's LCM log to --out."
        ),
    )
    sw.add_argument(
        "--scene",
        default="crossing",
        help="scene: 'crossing' (default), 'circle', a scene TOML file or a shipped scene's name",
    )
    sw.add_argument("--robots", type=int, default=None, help="number of robots (default: the scene's, 3)")
    sw.add_argument("--obstacle", action="store_true", help="put a 0.4 m box in the middle of the room")
    sw.add_argument("--runs", type=int, default=1, help="repeat the run R times with seeds S, S+1, ...")
    sw.add_argument("--seed", type=int, default=0, help="planner seed of the first run (default 0)")
    sw.add_argument("--latency", type=float, default=None, help="s of extra delay on every belief message (default 0)")
    sw.add_argument("--drop", type=float, default=None, help="probability in [0, 1] of dropping each belief message")
    sw.add_argument("--out", default="swarm_out", metavar="DIR", help="output folder (default swarm_out)")
    sw.add_argument("--json", metavar="FILE", help="also write the metrics JSON here")
    sw.add_argument("--timeout", type=float, default=40.0, help="s per run before giving up (default 40)")
    sw.add_argument("--iterations", type=int, default=None, help="SVBP iterations per control step")
    sw.add_argument("--particles", type=int, default=None, help="particles per robot (default 50)")
    add_planner_flags(sw)
    sw.add_argument(
        "--stale-policy",
        choices=("hold", "absent", "predict"),
        default=None,
        help="a neighbour gone silent: hold (default: avoided as a robot standing where it went silent), absent "
        "or predict (its last plan extrapolated)",
    )
    sw.add_argument(
        "--batch-reads",
        type=on_off,
        default=None,
        metavar="on|off",
        help="each agent wakes for its timers only and reads what arrived then, a tracker period late at most "
        "(default on; off: woken by every message)",
    )
    sw.add_argument(
        "--coalesce-timers",
        type=on_off,
        default=None,
        metavar="on|off",
        help="with --batch-reads: each agent wakes only on its tracker's ticks, and its other timers (simulated "
        "MBot, deadman, control step) run at the next tick (default on; off: each at its own time)",
    )
    sw.add_argument(
        "--mutual",
        type=on_off,
        default=None,
        metavar="on|off",
        help="a robot takes in every robot that chose it as a neighbour, besides its own k nearest, so no robot "
        "plans with one that hears from it only once a second (default on; off: the k nearest alone)",
    )
    sw.add_argument(
        "--tracker-rate",
        type=float,
        default=None,
        metavar="HZ",
        help="the tracker's command rate, and with --coalesce-timers the tick every timer of an agent runs on "
        "(default 12: three ticks to a control step)",
    )
    sw.add_argument(
        "--backend",
        choices=("numba", "torch"),
        default=None,
        help="planner backend: numba (default, the fused kernels) or torch (readable, autograd; ~6x slower)",
    )
    sw.add_argument(
        "--view",
        action="store_true",
        help="serve the live view (steinswarm view) of the swarm and print its URL; the run then continues "
        "after the robots arrived, for new goals from the page, until Ctrl-C",
    )
    sw.add_argument("--view-port", type=int, default=8080, metavar="P", help="port of the view (default 8080, 0 = any)")
    faults = sw.add_argument_group(
        "faults", "injected during the run and written into metrics.json under 'faults' (T: s after the start)"
    )
    faults.add_argument(
        "--kill",
        action="append",
        metavar="ID@T[+R]",
        help="SIGKILL robot ID's agent at T s; with +R start it again R s later from where its robot stopped "
        "(repeatable)",
    )
    faults.add_argument(
        "--partition",
        action="append",
        metavar="ID@T+D",
        help="drop every belief summary to and from robot ID for D s from T s on (repeatable)",
    )
    faults.add_argument(
        "--clock-skew", action="append", metavar="ID=S", help="run robot ID's clock S s off (repeatable)"
    )
    faults.add_argument(
        "--slow-client", action="store_true", help="attach a subscriber that never reads to every robot"
    )
    sw.add_argument(
        "--watchdog",
        action="store_true",
        help="run each robot as on a real MBot: its simulator and a `steinswarm watchdog` as processes of their "
        "own beside its agent, on a udpm LCM bus per robot, so that a killed agent's robot is stopped by its "
        "watchdog (metrics: faults.events[].stopped_s). Multicast stays inside a private network namespace that "
        "the swarm makes for itself (unshare; root or user namespaces); no --view there",
    )
    sw.add_argument("--no-plots", action="store_true", help="skip the plots")
    sw.add_argument("--quiet", action="store_true", help="no progress lines")
    sw.set_defaults(handler=_swarm)


def _agent(args: argparse.Namespace) -> int:
    import asyncio
    import logging

    from agent.config import load_config
    from agent.runner import run_agent

    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    logging.getLogger("websockets").setLevel(max(logging.WARNING, logging.getLogger().level))
    config = load_config(args.config)
    if args.fleet is not None:
        from agent.fleet import apply_fleet, read_fleet

        fleet = read_fleet(args.fleet)
        if config.robot_id not in fleet.by_id():
            logging.getLogger("agent").warning("robot %d is not in %s", config.robot_id, args.fleet)
        config = apply_fleet(config, fleet)
    from functools import partial

    factory = None
    if config.comm.batch_reads:  # woken by its timers only; a message waits at most one tracker period
        from agent.eventloop import new_event_loop

        period = 1.0 / config.tracker.rate_hz
        factory = partial(new_event_loop, max_wait=period, grid=period if config.comm.coalesce_timers else 0.0)
    with asyncio.Runner(loop_factory=factory) as runner:
        return runner.run(
            run_agent(
                config, sim_start=args.sim, record=args.record, ready_file=args.ready_file, sim_seed=args.sim_seed
            )
        )


def _swarm(args: argparse.Namespace) -> int:
    from pathlib import Path

    from agent.faults import FaultError, parse_faults
    from agent.launcher import in_private_netns, netns_command, run_swarms, steinswarm_command
    from agent.scene import load_swarm_scene

    planner, comm, tracker = swarm_settings(args)
    try:
        faults = parse_faults(args.kill, args.partition, args.clock_skew, args.slow_client)
    except FaultError as exc:
        raise CommandLineError(str(exc)) from None
    if args.runs < 1:
        raise CommandLineError(f"--runs must be >= 1, got {args.runs}")
    if not args.timeout > 0:
        raise CommandLineError(f"--timeout must be > 0, got {args.timeout}")
    if args.view and args.runs != 1:
        raise CommandLineError("--view watches one run: leave out --runs")
    if not 0 <= args.view_port <= 65535:
        raise CommandLineError(f"--view-port must be 0 to 65535, got {args.view_port}")
    if args.robots is not None and args.robots < 1:
        raise CommandLineError(f"--robots must be >= 1, got {args.robots}")
    if args.watchdog and args.view:
        raise CommandLineError("--view cannot watch a --watchdog swarm: it runs in a private network namespace")
    scene = load_swarm_scene(args.scene, args.robots, args.obstacle)
    try:
        faults.check(len(scene.starts))
    except FaultError as exc:
        raise CommandLineError(str(exc)) from None
    if args.watchdog and not in_private_netns():  # the same command again, inside a namespace of its own
        import os
        import subprocess

        from agent.errors import AgentError

        try:
            cmd = netns_command(steinswarm_command(args.argv))
        except AgentError as exc:
            raise CommandLineError(str(exc)) from None
        if not args.quiet:
            print("running the swarm in a private network namespace (its robots' LCM is multicast)", flush=True)
        from steinswarm.cli import PARENT_ENV

        # the launcher inside ends with this one (steinswarm.cli.end_with_parent), and its agents with it
        return subprocess.call(cmd, env=dict(os.environ, **{PARENT_ENV: str(os.getpid())}))
    return run_swarms(
        scene,
        Path(args.out),
        args.runs,
        seed=args.seed,
        json_path=None if args.json is None else Path(args.json),
        planner=planner,
        comm=comm,
        tracker=tracker,
        timeout=args.timeout,
        progress=not args.quiet,
        plots=not args.no_plots,
        view_port=args.view_port if args.view else None,
        faults=faults,
        watchdog=args.watchdog,
    )


# The swarm's options that set agent config fields: flag -> (section, field). They go through the config's own
# checks, so `steinswarm swarm` accepts exactly what an agent config accepts.
SWARM_FLAGS = {
    "--iterations": ("planner", "iterations"),
    "--particles": ("planner", "particles"),
    "--latency": ("comm", "inject_latency"),
    "--drop": ("comm", "inject_drop"),
    "--stale-policy": ("comm", "stale_policy"),
    "--backend": ("planner", "backend"),
    "--swirl": ("planner", "swirl"),
    "--obstacle-swirl": ("planner", "obstacle_swirl"),
    "--obstacle-power": ("planner", "obstacle_power"),
    "--obstacle-weight": ("planner", "obstacle_weight"),
    "--route": ("planner", "route"),
    "--reseed": ("planner", "reseed"),
    "--make-way": ("planner", "make_way"),
    "--shed-after": ("planner", "shed_after"),
    "--batch-reads": ("comm", "batch_reads"),
    "--coalesce-timers": ("comm", "coalesce_timers"),
    "--mutual": ("comm", "mutual"),
    "--tracker-rate": ("tracker", "rate_hz"),
}


def add_planner_flags(p: argparse.ArgumentParser) -> None:
    """The flags that set the agents' planner settings (the `planner.*` of SWARM_FLAGS), shared by `steinswarm
    swarm` and `benchmarks/fault_campaign.py`."""
    p.add_argument(
        "--swirl",
        type=float,
        default=None,
        metavar="RAD",
        help="turn the robot-robot repulsion counter-clockwise by RAD, so robots meeting head-on both pass on "
        "their right (default 0.5; 0 = the paper's plain repulsion)",
    )
    p.add_argument(
        "--obstacle-swirl",
        type=float,
        default=None,
        metavar="RAD",
        help="turn the obstacle cost's push counter-clockwise by RAD, so a robot whose goal lies behind a standing "
        "robot or an obstacle goes round it on its right (default 0 = the paper's plain push)",
    )
    p.add_argument(
        "--obstacle-weight",
        type=float,
        default=None,
        metavar="W",
        help="the obstacle cost's weight at the first plan step (default 100000 at power 4; the paper's 15000)",
    )
    p.add_argument(
        "--route",
        type=on_off,
        default=None,
        metavar="on|off",
        help="plan towards a waypoint round obstacles and standing robots (default off: straight at the goal)",
    )
    p.add_argument(
        "--obstacle-power",
        type=float,
        default=None,
        metavar="P",
        help="the power of the obstacle cost w max(0, margin - distance)^P (default 4; the paper's 1.3)",
    )
    p.add_argument(
        "--reseed",
        type=int,
        default=None,
        metavar="N",
        help="particles of a stalled robot replaced each control step by fresh ones at a random heading and speed "
        "(ways out of a local minimum; default 3, 0 = never)",
    )
    p.add_argument(
        "--make-way",
        type=on_off,
        default=None,
        metavar="on|off",
        help="a robot at its goal steps aside, away from a neighbour stalled near it, until that one moves on "
        "(default on)",
    )
    p.add_argument(
        "--shed-after",
        type=float,
        default=None,
        metavar="SHARE",
        help="a control step that took longer than SHARE x dt (the CPU is overloaded) makes the next one run one "
        "SVBP iteration (default 0.5; 0 = never)",
    )


def on_off(value: str) -> bool:
    """argparse type of an on|off flag."""
    if value not in ("on", "off"):
        raise argparse.ArgumentTypeError(f"expected on or off, got {value!r}")
    return value == "on"


def swarm_settings(args: argparse.Namespace) -> tuple[PlannerSettings, CommSettings, TrackerSettings]:
    """The planner, comm and tracker settings of `steinswarm swarm`'s flags, checked by the config dataclasses; a
    bad value raises CommandLineError naming the flag and the config key."""
    from dataclasses import replace

    from agent.config import CommSettings, PlannerSettings, TrackerSettings
    from agent.errors import ConfigError

    settings = {"planner": PlannerSettings(), "comm": CommSettings(), "tracker": TrackerSettings()}
    for flag, (section, name) in SWARM_FLAGS.items():
        value = getattr(args, flag.lstrip("-").replace("-", "_"), None)  # None: not given, or not a flag here
        if value is None:
            continue
        try:
            settings[section] = replace(settings[section], **{name: value})
        except ConfigError as exc:
            raise CommandLineError(f"{flag}: {section}.{exc}") from exc
    return settings["planner"], settings["comm"], settings["tracker"]
