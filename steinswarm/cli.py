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
import os
import signal
import sys

from steinswarm import PROTOCOL_VERSION, __version__
from steinswarm.errors import SteinswarmError

# What the robot side needs, in the order `--version` lists them.
RUNTIME_PACKAGES = ("torch", "numba", "numpy", "lcm", "websockets", "msgpack")


def version_report() -> tuple[str, list[str]]:
    """The `--version` line (without importing torch or numba: their versions come from the installed metadata)
    and one line per problem with the robot-side dependencies (a missing package, lcm's missing system library)."""
    import importlib.metadata
    import platform

    parts, missing = [], []
    for name in RUNTIME_PACKAGES:
        try:
            parts.append(f"{name} {importlib.metadata.version(name)}")
        except importlib.metadata.PackageNotFoundError:
            missing.append(name)
    problems = [f"{name} is not installed" for name in missing]
    if "lcm" not in missing:  # installed, but can it load (its system libraries)?
        from hw.lcm_support import lcm_problem

        if (problem := lcm_problem()) is not None:
            problems.append(problem)
    line = (
        f"steinswarm {__version__} (bridge protocol {PROTOCOL_VERSION}; python {platform.python_version()} on "
        f"{platform.machine()}; {', '.join(parts)})"
    )
    return line, problems


class _VersionAction(argparse.Action):
    def __init__(self, option_strings: list[str], dest: str, help: str | None = None) -> None:
        super().__init__(option_strings, dest, nargs=0, default=argparse.SUPPRESS, help=help)

    def __call__(self, parser, namespace, values, option_string=None) -> None:  # type: ignore[no-untyped-def]
        line, problems = version_report()
        print(line)
        for problem in problems:
            print(f"steinswarm: {problem}", file=sys.stderr)
        parser.exit(1 if problems else 0)


# Modules that contribute subcommands, in the order `--help` lists them.
COMMAND_MODULES = [
    "runtime.cli",  # demo
    "bridge.cli",  # bridge list|info|echo|hz|call|pub|serve
    "bridge.view.cli",  # view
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
    parser.add_argument(
        "--version",
        action=_VersionAction,
        help="print the version, the platform and the versions of the robot-side dependencies, then exit",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers)
    return parser


# Set by a launcher (`steinswarm swarm`) in the environment of each process it starts: the launcher's pid.
PARENT_ENV = "STEINSWARM_PARENT_PID"
PR_SET_PDEATHSIG = 1  # Linux prctl option: the signal this process gets when its parent ends


def end_with_parent() -> None:
    """A process a launcher started (`PARENT_ENV` in its environment) ends with that launcher: Linux sends it
    SIGTERM when its parent dies (prctl PR_SET_PDEATHSIG), so a swarm launcher killed with SIGKILL leaves no
    agent, simulator or watchdog behind. The variable is removed, so that processes this one starts do not
    inherit a parent that is not theirs. Where prctl is missing (not Linux), nothing changes."""
    pid = os.environ.pop(PARENT_ENV, None)
    if pid is None or not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return
    prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    if str(os.getppid()) != pid:  # the launcher ended before prctl took effect: no signal will come
        raise SystemExit(f"steinswarm: the launcher (pid {pid}) that started this process has ended")


def main(argv: list[str] | None = None) -> int:
    end_with_parent()
    parser = build_parser()
    args = parser.parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # for a command that runs itself again elsewhere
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
