"""The `steinswarm` command: one entry point, one subcommand per job.

Each subcommand lives next to the code it drives, in a module that exposes `register(subparsers)`. Registration
must stay cheap (argparse only): heavy imports (torch, websockets, lcm) happen inside the handler, so
`steinswarm --help` and `steinswarm bridge ...` start fast and need no torch.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from steinswarm import __version__

# Modules that contribute subcommands, in the order `--help` lists them.
COMMAND_MODULES = [
    "runtime.cli",  # demo, bench core
    "bridge.cli",  # bridge list|info|echo|hz|call|pub|serve
    "hw.cli",  # drive, watchdog
    "sim_hw.cli",  # sim
    "experiments.planning.cli",  # plan
    "agent.cli",  # agent, swarm
    "experiments.perception.cli",  # perception (paper section V)
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="steinswarm",
        description=(
            "Multi-robot planning with Stein Variational Belief Propagation (SVBP). "
            "Run a loopback swarm of simulated MBots, launch an agent on a robot, query robots over the "
            "websocket bridge, or reproduce the paper's experiments."
        ),
    )
    parser.add_argument("--version", action="version", version=f"steinswarm {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    handler = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return 2
    try:
        return int(handler(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
