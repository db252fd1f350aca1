"""The `steinswarm` command: one entry point, one subcommand per job.

Each subcommand lives next to the code it drives, in a module that exposes `register(subparsers)`. Registration
must stay cheap (argparse only): heavy imports (torch, websockets, lcm) happen inside the handler, so
`steinswarm --help` and `steinswarm bridge ...` start fast and need no torch.

Errors: a handler raises any `steinswarm.errors.SteinswarmError` (bad config, bad argument, unreachable robot);
`main` prints it as one line, `error: <message>`, on stderr and returns exit status 2. Handlers do not map errors
themselves. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from steinswarm import __version__
from steinswarm.errors import SteinswarmError

# Modules that contribute subcommands, in the order `--help` lists them.
COMMAND_MODULES = [
    "runtime.cli",  # demo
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
    except SteinswarmError as exc:
        print(f"error: {one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def one_line(exc: BaseException) -> str:
    """The message of `exc` on one line (a multi-line message is joined with '; ')."""
    text = str(exc).strip() or type(exc).__name__
    return "; ".join(line.strip() for line in text.splitlines() if line.strip())
