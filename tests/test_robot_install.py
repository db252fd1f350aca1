"""What a robot install needs and says: the version report, lcm's missing system library named in one line by every
command that opens LCM, and a robot-side import set without desktop-only packages.

The missing-library case is real, not mocked: the test hides `libglib-2.0.so.0` from the dynamic loader inside a
private mount namespace (an overlay over the library's folder with the file deleted), exactly the state of a
minimal Raspberry Pi OS without `libglib2.0-0`. It needs root and `unshare -m`; it skips with the reason elsewhere.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from tests.hwtest_util import REPO_ROOT

STEINSWARM = [sys.executable, "-m", "steinswarm"]
ENV = dict(os.environ, PYTHONPATH=str(REPO_ROOT))


def _glib_path() -> Path | None:
    import lcm

    native = next(Path(lcm.__file__).parent.glob("_lcm*.so"), None)
    if native is None or shutil.which("ldd") is None:
        return None
    out = subprocess.run(["ldd", str(native)], capture_output=True, text=True).stdout
    match = re.search(r"libglib-2\.0\.so\.0 => (\S+)", out)
    return Path(match[1]).resolve() if match else None


def _hide_glib_unavailable() -> str | None:
    if os.geteuid() != 0 or shutil.which("unshare") is None:
        return "needs root and unshare to hide a system library in a private mount namespace"
    if _glib_path() is None:
        return "lcm's native module does not link libglib-2.0.so.0 here"
    probe = subprocess.run(["unshare", "-m", "true"], capture_output=True, text=True, timeout=10)
    if probe.returncode != 0:
        return f"cannot create a private mount namespace: {probe.stderr.strip()[:200]}"
    return None


def run_without_glib(*argv: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """Run argv with libglib-2.0.so.0 deleted from the loader's view (overlay in a private mount namespace)."""
    folder = _glib_path().parent
    with tempfile.TemporaryDirectory() as tmp:
        upper, work = Path(tmp, "upper"), Path(tmp, "work")
        upper.mkdir()
        work.mkdir()
        script = (
            f"mount -t overlay overlay -o lowerdir={folder},upperdir={upper},workdir={work} {folder} && "
            f"rm -f {folder}/libglib-2.0.so.0* && exec {shlex.join(argv)}"
        )
        return subprocess.run(
            ["unshare", "-m", "sh", "-c", script],
            capture_output=True,
            text=True,
            timeout=timeout,
            env=ENV,
            cwd=REPO_ROOT,
        )


def test_version_reports_platform_and_dependencies() -> None:
    proc = subprocess.run([*STEINSWARM, "--version"], capture_output=True, text=True, env=ENV, timeout=60)
    assert proc.returncode == 0, proc.stderr
    line = proc.stdout.strip()
    assert "\n" not in line
    import torch

    assert line.startswith("steinswarm 0.1.0 (bridge protocol 1; python 3.")
    assert f"torch {torch.__version__}" in line
    for name in ("numba", "numpy", "lcm", "websockets", "msgpack"):
        assert re.search(rf"\b{name} \d", line), line
    assert proc.stderr == ""


_reason = _hide_glib_unavailable()


@pytest.mark.skipif(_reason is not None, reason=_reason or "")
def test_missing_glib_is_named_in_one_line(tmp_path: Path) -> None:
    """Without libglib2.0-0, `import lcm` says `No module named 'lcm.Release'`; every steinswarm command that opens
    LCM says instead which library is missing and which apt package brings it, in one line, with no traceback."""
    raw = run_without_glib(sys.executable, "-c", "import lcm")
    assert raw.returncode != 0 and "lcm.Release" in raw.stderr  # the confusing message we replace

    expected = (
        "LCM cannot load: its native module needs the system library libglib-2.0.so.0 (sudo apt install libglib2.0-0)"
    )
    version = run_without_glib(*STEINSWARM, "--version")
    assert version.returncode == 1
    assert version.stdout.startswith("steinswarm 0.1.0 (")
    assert version.stderr.strip() == f"steinswarm: {expected}"

    config = tmp_path / "robot.toml"
    config.write_text('robot_id = 1\nlcm_url = "memq://"\n[bridge]\nhost = "127.0.0.1"\nport = 0\n')
    commands = {
        "agent": ["agent", "--config", str(config)],
        "watchdog": ["watchdog", "--lcm", "memq://"],
        "bridge serve": ["bridge", "serve", "--lcm", "memq://", "--port", "0"],
        "sim": ["sim", "--lcm", "memq://"],
    }
    for name, args in commands.items():
        proc = run_without_glib(*STEINSWARM, *args)
        assert proc.returncode == 2, (name, proc.stdout, proc.stderr)
        assert proc.stderr.strip() == f"error: {expected}", (name, proc.stderr)


def test_robot_side_imports_no_desktop_packages() -> None:
    """The agent, the watchdog, the simulated MBot and the bridge load without torch (the default planner backend
    is numba on numpy), without matplotlib, pyrvo or PIL (a robot install has none of them), and of the experiments
    only the argparse registrations of their subcommands."""
    code = (
        "import sys, agent.runner, agent.agent, agent.cli, hw.cli, hw.watchdog, hw.robot, sim_hw.mbot, sim_hw.world, "
        "bridge.cli, bridge.client, bridge.server, bridge.lcm_topics, runtime.mpc, steinswarm.cli\n"
        "steinswarm.cli.build_parser()\n"
        "print(' '.join(sorted(sys.modules)))"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV, timeout=120)
    assert proc.returncode == 0, proc.stderr
    loaded = set(proc.stdout.split())
    assert {"agent.agent", "runtime.mpc", "numba", "lcm"} <= loaded
    assert "torch" not in loaded  # the numba planner and the agent run on numpy: torch is ~220 MB of a Pi's memory
    top = {m.split(".")[0] for m in loaded}
    assert not top & {"matplotlib", "pyrvo", "rvo2", "PIL"}, sorted(top)
    registrations = {"experiments", "experiments.planning", "experiments.perception"}
    registrations |= {f"{m}.cli" for m in registrations - {"experiments"}}
    assert {m for m in loaded if m.split(".")[0] == "experiments"} <= registrations
