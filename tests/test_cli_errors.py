"""The `steinswarm` command maps every error of the package to one line on stderr and exit status 2."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import pytest

from steinswarm import cli
from steinswarm.errors import CommandLineError, SteinswarmError

ROOT = Path(__file__).resolve().parents[1]


def steinswarm(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    """Run the installed `steinswarm` console script (or `python -m steinswarm` where none is installed)."""
    script = Path(sys.executable).with_name("steinswarm")
    cmd = [str(script)] if script.is_file() else [sys.executable, "-m", "steinswarm"]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    return subprocess.run([*cmd, *args], capture_output=True, text=True, env=env, cwd=cwd, timeout=120, check=False)


def assert_one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> None:
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert "Traceback" not in proc.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


def test_every_package_error_base_is_under_the_root():
    """Each package's error base (and the stray LcmGenMissing) derives from SteinswarmError."""
    from agent.errors import AgentError
    from bridge.protocol import BridgeError
    from experiments.errors import ExperimentError
    from hw.errors import HwError
    from hw.regen_types import LcmGenMissing
    from runtime.errors import GraphError
    from sim_hw.errors import SimHwError

    for cls in (AgentError, BridgeError, ExperimentError, HwError, LcmGenMissing, GraphError, SimHwError):
        assert issubclass(cls, SteinswarmError), cls
    assert issubclass(LcmGenMissing, HwError) and issubclass(LcmGenMissing, RuntimeError)
    assert issubclass(CommandLineError, ValueError)


def test_demo_bad_argument_goes_to_stderr_with_status_2():
    """`steinswarm demo --nodes 1` prints one error line on stderr (not stdout) and exits 2."""
    proc = steinswarm("demo", "--nodes", "1")
    assert_one_line_error(proc, "--nodes >= 2", "--nodes 1")
    assert proc.stdout == ""


def test_drive_bad_rate_is_status_2():
    """`steinswarm drive --rate 0` names the expected range and exits 2 before opening LCM."""
    proc = steinswarm("drive", "--lcm", "memq://", "--rate", "0")
    assert_one_line_error(proc, "--rate must be > 0")


def test_sim_bad_config_is_status_2():
    """A SimHwError from `steinswarm sim` is mapped by main: one line, status 2."""
    proc = steinswarm("sim", "--lcm", "memq://", "--rate", "-1", "--duration", "0.1")
    assert_one_line_error(proc, "control_hz")


def test_agent_missing_config_is_status_2(tmp_path):
    """`steinswarm agent` with a missing config file gives one line naming the file, status 2."""
    proc = steinswarm("agent", "--config", str(tmp_path / "nope.toml"))
    assert_one_line_error(proc, "nope.toml")


def test_swarm_bad_drop_is_status_2(tmp_path):
    """`steinswarm swarm --drop 1.5` is refused by the config's own check before any process starts."""
    proc = steinswarm("swarm", "--drop", "1.5", "--out", str(tmp_path / "out"))
    assert_one_line_error(proc, "--drop: comm.inject_drop must be <= 1.0, got 1.5")
    assert not (tmp_path / "out").exists()


def test_main_joins_a_multi_line_message_and_leaves_other_errors_alone(capsys, monkeypatch):
    """main prints a multi-line SteinswarmError on one line; an unexpected exception keeps its traceback."""

    def failing(exc: BaseException):
        def build_parser() -> argparse.ArgumentParser:
            parser = argparse.ArgumentParser(prog="steinswarm")
            sub = parser.add_subparsers()
            p = sub.add_parser("boom")

            def handler(args: argparse.Namespace) -> int:
                raise exc

            p.set_defaults(handler=handler)
            return parser

        return build_parser

    monkeypatch.setattr(cli, "build_parser", failing(SteinswarmError("first line\n  second line")))
    assert cli.main(["boom"]) == 2
    assert capsys.readouterr().err == "error: first line; second line\n"
    monkeypatch.setattr(cli, "build_parser", failing(ZeroDivisionError("bug")))
    with pytest.raises(ZeroDivisionError):
        cli.main(["boom"])


def test_swarm_planner_flags_set_the_agents_config_and_bad_ones_are_refused(tmp_path):
    """`--route off`, `--obstacle-weight` and `--obstacle-power` reach the agents' planner settings through the
    config's checks; a bad value is one line naming the flag."""
    import argparse

    from agent.cli import SWARM_FLAGS, on_off, swarm_settings

    args = argparse.Namespace(**{f.lstrip("-").replace("-", "_"): None for f in SWARM_FLAGS})
    args.route, args.obstacle_weight, args.obstacle_power = on_off("off"), 2000.0, 2.0
    planner, _, _ = swarm_settings(args)
    assert (planner.route, planner.obstacle_weight, planner.obstacle_power) == (False, 2000.0, 2.0)
    proc = steinswarm("swarm", "--route", "maybe", "--out", str(tmp_path / "out"))
    assert proc.returncode == 2 and "expected on or off, got 'maybe'" in proc.stderr
    proc = steinswarm("swarm", "--obstacle-power", "0.5", "--out", str(tmp_path / "out"))
    assert_one_line_error(proc, "--obstacle-power: planner.obstacle_power must be in [1, 6], got 0.5")
