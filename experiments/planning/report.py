"""Merge `steinswarm plan` result files into one summary table (markdown) and the summary figures.

PYTHONPATH=. python -m experiments.planning.report results/planning/*/results.json --out docs/figures/planning
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from experiments.planning.plots import summary_figures


def table(runs: list[dict]) -> str:
    rows = ["| scene | method | runs | reached | collided robots | path time (s, mean) | step ms (median) |"]
    rows.append("|---|---|---|---|---|---|---|")
    keys = list(dict.fromkeys((r["scene"], r["method"]) for r in runs))
    for scene, method in keys:
        sel = [r for r in runs if r["scene"] == scene and r["method"] == method]
        robots = [rb for r in sel for rb in r["robots"]]
        ok = sum(rb["reached"] for rb in robots)
        col = sum(rb["collided"] for rb in robots)
        times = [rb["time_to_goal"] for rb in robots if rb["reached"]]
        t = f"{np.mean(times):.2f}" if times else "-"
        ms = np.median([r["step_ms_median"] for r in sel])
        rows.append(
            f"| {scene} | {method} | {len(sel)} | {ok}/{len(robots)} ({100 * ok / len(robots):.0f} %) | {col} | {t} "
            f"| {ms:.1f} |"
        )
    for method in dict.fromkeys(r["method"] for r in runs):
        robots = [rb for r in runs if r["method"] == method for rb in r["robots"]]
        ok = sum(rb["reached"] for rb in robots)
        col = sum(rb["collided"] for rb in robots)
        rows.append(
            f"| **all** | **{method}** | | **{ok}/{len(robots)} ({100 * ok / len(robots):.0f} %)** | {col} | | |"
        )
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("files", nargs="+")
    ap.add_argument("--out", default=None, help="folder for pass_rate.png and path_time.png")
    args = ap.parse_args()
    runs = [r for f in args.files for r in json.loads(Path(f).read_text())["runs"]]
    print(table(runs))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        summary_figures(runs, Path(args.out))


if __name__ == "__main__":
    main()
