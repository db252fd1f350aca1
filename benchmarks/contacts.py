"""The contacts of loopback swarm runs, and whether each robot had the other in its neighbourhood then.

For each run directory that `steinswarm swarm --out DIR` wrote: every pair of robots whose centres came within
two MBot radii (`tracks.npz`, the monitor's true poses on the metrics' 20 Hz grid), at the onset of the contact,
with the pair's closest approach over the run and, for each of the two, whether it had the other in its
neighbourhood and since when, or since when not (the agents' logs: "robot N joined/left the neighbourhood").
Robots outside each other's neighbourhood hear each other once per `comm.far_period`; a robot that joined a
moment before was known until then only so.

    PYTHONPATH=. python benchmarks/contacts.py RUN_DIR [RUN_DIR ...]
"""

from __future__ import annotations

import argparse
import datetime
import json
import re
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from agent.metrics import ROBOT_RADIUS

CHANGE = re.compile(r"robot (\d+) (joined|left) the neighbourhood")


def changes(log: Path, t_start: float) -> list[tuple[float, int, bool]]:
    """(s since the run's start, robot id, joined) of each neighbourhood change in an agent's log (its lines
    stamped in local time, milliseconds after a comma)."""
    out = []
    for line in log.read_text(errors="replace").splitlines():
        m = CHANGE.search(line)
        if m:
            at = datetime.datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()
            out.append((at - t_start, int(m.group(1)), m.group(2) == "joined"))
    return out


def membership(events: list[tuple[float, int, bool]], other: int, t: float) -> str:
    """Whether `other` was in the neighbourhood at `t`, and for how long it had been (or had not)."""
    state, since = False, None
    for at, rid, joined in events:
        if at > t:
            break
        if rid == other:
            state, since = joined, at
    what = "in" if state else "out"
    return what if since is None else f"{what} for {t - since:.2f} s"


def contacts(run: Path) -> list[str]:
    """One line per contact of the run in `run`."""
    tracks, metrics = np.load(run / "tracks.npz"), json.loads((run / "metrics.json").read_text())
    t, ids, pos = tracks["t"], [int(i) for i in tracks["ids"]], tracks["positions"]  # G, R, R G 2
    events = {i: changes(run / f"robot{i}.log", metrics["started_at"]) for i in ids}
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)  # R R G
    out = []
    for a, b in zip(*np.triu_indices(len(ids), 1), strict=True):
        touching = np.flatnonzero(d[a, b] < 2 * ROBOT_RADIUS)
        if touching.size == 0:
            continue
        k, ra, rb = int(touching[0]), ids[a], ids[b]
        out.append(
            f"{run.name}: t={t[k]:.2f} s robots {ra}-{rb}, closest {d[a, b].min():.3f} m; {rb} in {ra}'s "
            f"neighbourhood: {membership(events[ra], rb, t[k])}; {ra} in {rb}'s: {membership(events[rb], ra, t[k])}"
        )
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path, help="run directories of `steinswarm swarm --out`")
    args = ap.parse_args()
    for run in args.runs:
        try:
            lines = contacts(run)
        except (OSError, KeyError, ValueError) as exc:
            print(f"{run}: cannot read the run ({exc})", file=sys.stderr)
            return 1
        print("\n".join(lines) if lines else f"{run.name}: no contact")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
