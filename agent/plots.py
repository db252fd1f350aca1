"""Plots of a loopback swarm run: trajectories and distance to goal over time (matplotlib, imported lazily).

Only the launcher uses this; the robot side never imports matplotlib.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from agent.metrics import GOAL_TOLERANCE, ROBOT_RADIUS
from agent.scene import SwarmScene


def plot_run(
    scene: SwarmScene, grid: np.ndarray, pos: dict[int, np.ndarray], goals: dict[int, tuple], out: Path
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, ax = plt.subplots(figsize=(5, 5))
    for ob in scene.obstacles:
        if ob.shape == "rectangle":
            (cx, cy), (w, h) = ob.center, ob.size
            ax.add_patch(Rectangle((cx - w / 2, cy - h / 2), w, h, color="0.5"))
        else:
            ax.add_patch(Circle(ob.center, ob.radius, color="0.5"))
    for i, p in pos.items():
        c = colors[i % len(colors)]
        ax.plot(p[:, 0], p[:, 1], color=c, label=f"robot {i}")
        ax.add_patch(Circle(p[0], ROBOT_RADIUS, fill=False, color=c))
        ax.plot(*goals[i], marker="x", color=c, markersize=10, mew=2)
    x0, x1, y0, y1 = scene.bounds
    ax.set(xlim=(x0, x1), ylim=(y0, y1), aspect="equal", xlabel="x [m]", ylabel="y [m]", title=scene.name)
    if len(pos) <= 8:
        ax.legend(loc="upper right", fontsize=7)
    else:  # a legend would cover the arena: each robot's id at its start instead
        for i, p in pos.items():
            ax.annotate(str(i), p[0], fontsize=6, ha="center", va="center", color=colors[i % len(colors)])
    fig.tight_layout()
    fig.savefig(out / "trajectories.png", dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    for i, p in pos.items():
        d = np.linalg.norm(p - np.asarray(goals[i]), axis=-1)
        ax.plot(grid, d, color=colors[i % len(colors)], label=f"robot {i}")
    ax.axhline(GOAL_TOLERANCE, color="0.6", ls="--", lw=1)
    ax.set(xlabel="time [s]", ylabel="distance to goal [m]", title=f"{scene.name}: distance to goal")
    if len(pos) <= 8:
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "distance_to_goal.png", dpi=120)
    plt.close(fig)
