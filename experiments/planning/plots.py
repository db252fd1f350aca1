"""Figures of the planning experiments (matplotlib, Agg): pass rate vs threshold, path time per method, one
trajectory picture per scene and method, and an optional animated GIF."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments.planning.scenes import Scene
from experiments.planning.sim import THRESHOLDS, Record, pass_rate

COLORS = {"svbp": "tab:blue", "gabp": "tab:green", "orca": "tab:orange", "orca-0.4": "tab:red", "stein": "tab:purple"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _draw_scene(ax, scene: Scene) -> None:
    from matplotlib.patches import Circle, Rectangle

    for o in scene.obstacles:
        if o.shape == "rectangle":
            w, h = o.size
            ax.add_patch(Rectangle((o.center[0] - w / 2, o.center[1] - h / 2), w, h, color="0.35"))
        else:
            ax.add_patch(Circle(o.center, o.radius, color="0.35"))
    xmin, xmax, ymin, ymax = scene.bounds
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")


def trajectory_figure(scene: Scene, rec: Record, metrics: list[dict], path: Path) -> None:
    """Paths of all robots (one colour each), starts (o), goals (x); failed robots circled in red."""
    plt = _plt()
    from matplotlib.patches import Circle

    traj = rec.trajectory()
    fig, ax = plt.subplots(figsize=(5, 5))
    _draw_scene(ax, scene)
    cmap = plt.get_cmap("tab10" if scene.num_robots <= 10 else "tab20")
    for i in range(scene.num_robots):
        c = cmap(i % cmap.N)
        ax.plot(traj[:, i, 0], traj[:, i, 1], color=c, lw=1.5)
        ax.plot(*scene.starts[i], "o", color=c, ms=5)
        ax.plot(*scene.goals[i], "x", color=c, ms=7, mew=2)
        ax.add_patch(Circle(traj[-1, i, :2], scene.robot_radius, fill=False, color=c))
        if not metrics[i]["reached"]:
            ax.add_patch(Circle(traj[-1, i, :2], 0.45, fill=False, color="red", lw=2))
    ok = sum(m["reached"] for m in metrics)
    coll = sum(m["collided"] for m in metrics)
    ax.set_title(f"{scene.name} / {rec.method} (seed {rec.seed}): {ok}/{scene.num_robots} reached, {coll} collided")
    ax.title.set_fontsize(9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def animation(scene: Scene, rec: Record, path: Path, every: int = 2) -> None:
    """Animated GIF of a run (robot discs, trails, the executed plan when recorded)."""
    plt = _plt()
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.patches import Circle

    traj = rec.trajectory()
    fig, ax = plt.subplots(figsize=(5, 5))
    _draw_scene(ax, scene)
    cmap = plt.get_cmap("tab10" if scene.num_robots <= 10 else "tab20")
    discs, trails, plans = [], [], []
    for i in range(scene.num_robots):
        c = cmap(i % cmap.N)
        ax.plot(*scene.goals[i], "x", color=c, ms=7, mew=2)
        discs.append(ax.add_patch(Circle(traj[0, i, :2], scene.robot_radius, color=c, alpha=0.8)))
        trails.append(ax.plot([], [], color=c, lw=1)[0])
        plans.append(ax.plot([], [], color=c, lw=1, ls=":")[0])
    title = ax.set_title("")
    frames = list(range(0, traj.shape[0], every))

    def draw(k):
        for i in range(scene.num_robots):
            discs[i].center = traj[k, i, :2]
            trails[i].set_data(traj[: k + 1, i, 0], traj[: k + 1, i, 1])
            if rec.plans and k < len(rec.plans):
                plans[i].set_data(rec.plans[k][i, :, 0], rec.plans[k][i, :, 1])
        title.set_text(f"{scene.name} / {rec.method}  t = {k * rec.dt:.1f} s")
        return [*discs, *trails, *plans, title]

    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    anim.save(path, writer=PillowWriter(fps=max(1, round(1 / (rec.dt * every)))))
    plt.close(fig)


def summary_figures(runs: list[dict], out: Path) -> None:
    """pass_rate.png (pass rate vs final-distance threshold per method) and path_time.png (successful robots)."""
    plt = _plt()
    methods = list(dict.fromkeys(r["method"] for r in runs))
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for m in methods:
        rate = pass_rate([r for r in runs if r["method"] == m])
        ax.plot(THRESHOLDS, 100 * rate, label=m, color=COLORS.get(m))
    ax.set_xlabel("final distance threshold (m)")
    ax.set_ylabel("pass rate (%)")
    ax.set_ylim(0, 102)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "pass_rate.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 3.5))
    data = [
        [rb["time_to_goal"] for r in runs if r["method"] == m for rb in r["robots"] if rb["reached"]] for m in methods
    ]
    pos = np.arange(len(methods))
    nonempty = [(p, d) for p, d in zip(pos, data, strict=True) if d]
    if nonempty:
        ax.boxplot([d for _, d in nonempty], positions=[p for p, _ in nonempty], widths=0.6)
    ax.set_xticks(pos, methods)
    ax.set_ylabel("path time of successful robots (s)")
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(out / "path_time.png", dpi=110)
    plt.close(fig)
