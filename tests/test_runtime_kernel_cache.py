"""numba's on-disk cache of the planning kernels: what `runtime.kernel_cache` reports after a compile and after a
load. The compile-then-load cycle runs on a one-line kernel in a fresh cache folder (the planning kernels take
~35 s to compile), in two processes, exactly as two starts of an agent would."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from runtime.kernel_cache import cache_report
from tests.hwtest_util import REPO_ROOT

KERNEL = """
from numba import njit

@njit(cache=True)
def twice(x):
    return 2.0 * x
"""

START = """
import time, tiny
from runtime.kernel_cache import cache_report
t = time.perf_counter(); assert tiny.twice(2.0) == 4.0
r = cache_report(tiny)
print(r.compiled, r.loaded, int(r.writable), r.describe(time.perf_counter() - t))
"""


def start(tmp_path: Path, cache: Path) -> list[str]:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), PYTHONPATH=f"{tmp_path}{os.pathsep}{REPO_ROOT}")
    proc = subprocess.run([sys.executable, "-c", START], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.split(maxsplit=3)


def test_first_start_compiles_and_caches_then_the_next_loads(tmp_path: Path) -> None:
    (tmp_path / "tiny.py").write_text(KERNEL)
    cache = tmp_path / "numba-cache"
    compiled, loaded, writable, line = start(tmp_path, cache)
    assert (compiled, loaded, writable) == ("1", "0", "1")
    assert line.startswith("planning kernels compiled in ") and "cached for the next start" in line
    assert str(cache) in line and any(cache.rglob("*.nbi"))  # numba's index file landed in the given folder

    compiled, loaded, writable, line = start(tmp_path, cache)
    assert (compiled, loaded) == ("0", "1")
    assert line.startswith("planning kernels loaded from numba's cache in ") and str(cache) in line


def test_read_only_cache_is_reported(tmp_path: Path) -> None:
    """A cache folder the user cannot write (e.g. a root-owned install run by a robot user) is said in the log."""
    from runtime.kernel_cache import CacheReport

    line = CacheReport(kernels=1, loaded=0, compiled=3, folders=("/opt/x",), writable=False).describe(40.0)
    assert "NOT cached: the folder is not writable: /opt/x" in line


def test_planning_kernels_report_after_warm_up() -> None:
    """The session fixture warmed the kernels up: every specialization was either compiled or loaded, in a
    folder this user can write."""
    r = cache_report()
    assert r.kernels >= 4  # the planner's entry points: rollout_unary, move_evaluate, swarm_ and robot_iteration
    assert r.loaded + r.compiled >= r.kernels
    assert r.folders and r.writable
    assert all(Path(f).is_dir() for f in r.folders)
