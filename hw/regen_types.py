"""Regenerate the committed Python bindings in `hw/mbot_lcm_msgs/` from the `.lcm` files in `hw/lcmtypes/`.

Users never need this: the bindings are committed. Run it after changing a `.lcm` file:

    python -m hw.regen_types            # rewrite hw/mbot_lcm_msgs/
    python -m hw.regen_types --check    # exit 1 if the committed bindings differ from a fresh lcm-gen run

It uses the `lcm-gen` that the PyPI `lcm` wheel ships (`lcm.run_gen`, or `lcm-gen` on PATH) with
`--package-prefix hw`, which keeps the fingerprints of package `mbot_lcm_msgs` and makes the nested imports
read `hw.mbot_lcm_msgs.pose2D_t`.
"""

from __future__ import annotations

import argparse
import filecmp
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from hw.errors import HwError

HW_DIR = Path(__file__).resolve().parent
LCMTYPES_DIR = HW_DIR / "lcmtypes"
BINDINGS_DIR = HW_DIR / "mbot_lcm_msgs"
PACKAGE_PREFIX = "hw"


class LcmGenMissing(HwError, RuntimeError):
    """An LCM tool (lcm-gen, lcm-logplayer) was not found."""


def find_lcm_tool(name: str = "lcm-gen") -> str:
    """Path of an LCM tool (lcm-gen, lcm-logplayer, ...) bundled with the `lcm` wheel, else from PATH."""
    try:
        import lcm

        candidate = Path(lcm.LCM_BIN_DIR) / name
        if candidate.is_file() and os.access(candidate, os.X_OK):
            return str(candidate)
    except (ImportError, AttributeError):
        pass
    found = shutil.which(name)
    if found is None:
        raise LcmGenMissing(f"{name} not found: install the `lcm` wheel from PyPI (pip install lcm)")
    return found


def find_lcm_gen() -> str:
    """Path of the lcm-gen binary bundled with the `lcm` wheel (falls back to PATH)."""
    return find_lcm_tool("lcm-gen")


def generate(out_root: Path) -> Path:
    """Run lcm-gen on every `.lcm` file into `out_root`; returns the generated package folder."""
    sources = sorted(LCMTYPES_DIR.glob("*.lcm"))
    if not sources:
        raise FileNotFoundError(f"no .lcm files in {LCMTYPES_DIR}")
    cmd = [find_lcm_gen(), "--python", "--ppath", str(out_root), "--package-prefix", PACKAGE_PREFIX]
    subprocess.run([*cmd, *map(str, sources)], check=True, capture_output=True, text=True)
    return out_root / PACKAGE_PREFIX / "mbot_lcm_msgs"


def differences(generated: Path, committed: Path = BINDINGS_DIR) -> list[str]:
    """Names of files that differ between a fresh generation and the committed bindings."""
    names = {p.name for p in generated.glob("*.py")} | {p.name for p in committed.glob("*.py")}
    diff = []
    for name in sorted(names):
        a, b = generated / name, committed / name
        if not (a.is_file() and b.is_file() and filecmp.cmp(a, b, shallow=False)):
            diff.append(name)
    return diff


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hw.regen_types", description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="only compare; exit 1 when the bindings are stale")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        fresh = generate(Path(tmp))
        diff = differences(fresh)
        if args.check:
            if diff:
                print("stale bindings: " + ", ".join(diff), file=sys.stderr)
                return 1
            print("hw/mbot_lcm_msgs is up to date")
            return 0
        # lcm-gen also writes hw/__init__.py for the prefix package; ours is hand-written: copy the leaf.
        shutil.rmtree(BINDINGS_DIR, ignore_errors=True)
        shutil.copytree(fresh, BINDINGS_DIR)
        print(f"regenerated {BINDINGS_DIR} ({len(list(BINDINGS_DIR.glob('*.py')))} files)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
