"""Figures and the markdown summary of a perception sweep (matplotlib, Agg backend, PNG files)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

COLOURS = {
    "svbp": "tab:blue",
    "svbp-uniform": "tab:cyan",
    "svbp-density": "tab:green",
    "pbp": "tab:red",
    "pbp-uniform": "tab:orange",
}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _rows(summary: list[dict], particles: int | None = None, clutter: int | None = None) -> list[dict]:
    return [
        s
        for s in summary
        if (particles is None or s["particles"] == particles) and (clutter is None or s["clutter"] == clutter)
    ]


def _methods(summary: list[dict]) -> list[str]:
    return list(dict.fromkeys(s["method"] for s in summary))


def plot_vs_clutter(summary: list[dict], particles: int, metric: str, path: Path) -> None:
    """Mean error or MMD^2 (with standard errors over runs) against the number of clutter components."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    rows = _rows(summary, particles=particles)
    for m in _methods(rows):
        rs = sorted((s for s in rows if s["method"] == m), key=lambda s: s["clutter"])
        x = [s["clutter"] for s in rs]
        ax.errorbar(
            x,
            [s[metric] for s in rs],
            yerr=[s[f"{metric}_sem"] for s in rs],
            marker="o",
            capsize=3,
            label=m,
            color=COLOURS.get(m),
        )
    if metric == "mmd2":
        floor = sorted({(s["clutter"], s["gt_floor_mmd2"]) for s in rows})
        ax.plot([f[0] for f in floor], [f[1] for f in floor], "k:", label="50 true samples")
        ax.set_ylabel("MMD$^2$ to Gibbs marginals (mean over nodes)")
    else:
        ax.set_ylabel("estimate error [m] (mean over nodes)")
    ax.set_xlabel("clutter components (total)")
    ax.set_title(f"{particles} particles, {rows[0]['runs'] if rows else 0} runs")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_vs_particles(summary: list[dict], noisy: int, path: Path) -> None:
    """Mean error against particle count: solid with clutter, dashed without (the paper's particle figure)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for clutter, style in ((noisy, "-"), (0, "--")):
        rows = _rows(summary, clutter=clutter)
        for m in _methods(rows):
            rs = sorted((s for s in rows if s["method"] == m), key=lambda s: s["particles"])
            ax.errorbar(
                [s["particles"] for s in rs],
                [s["error"] for s in rs],
                yerr=[s["error_sem"] for s in rs],
                linestyle=style,
                marker="o",
                capsize=3,
                color=COLOURS.get(m),
                label=f"{m}, clutter {clutter}",
            )
        if clutter == noisy == 0:
            break
    ax.set_xlabel("particles per node")
    ax.set_ylabel("estimate error [m] (mean over nodes)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_qualitative(inst, panels: list[tuple[str, object]], gt_samples, path: Path) -> None:
    """Ground-truth samples and each method's particles (alpha by weight), estimates (x), true positions (o)."""
    plt = _plt()
    from experiments.perception.problem import node_name

    cmap = plt.get_cmap("tab10")
    n = len(panels) + 1
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 4.4), sharex=True, sharey=True)
    size = inst.settings.map_size
    for ax in axes:
        for a, b in inst.edges:
            ax.plot(*inst.positions[[a, b]].T, color="0.75", lw=1, zorder=1)
        for v, m in enumerate(inst.means):
            ax.scatter(m[1:, 0], m[1:, 1], marker="s", s=40, facecolors="none", edgecolors=[cmap(v % 10)], lw=0.8)
        ax.scatter(*inst.positions.T, marker="o", s=60, facecolors="none", edgecolors="k", lw=1.5, zorder=4)
        ax.set_xlim(-0.5, size + 0.5)
        ax.set_ylim(-0.5, size + 0.5)
        ax.set_aspect("equal")
    axes[0].set_title("Gibbs marginals")
    for v in range(inst.num_nodes):
        s = gt_samples[:, v].numpy()
        axes[0].scatter(s[:, 0], s[:, 1], s=2, alpha=0.15, color=cmap(v % 10), zorder=2)
    for ax, (title, beliefs) in zip(axes[1:], panels, strict=True):
        ax.set_title(title)
        for v in range(inst.num_nodes):
            name = node_name(v)
            x = beliefs.particles[name].numpy()
            w = beliefs.log_weights[name].exp().numpy()
            rgba = np.tile(np.array(cmap(v % 10)), (len(w), 1))
            rgba[:, 3] = 0.1 + 0.9 * w / w.max()
            ax.scatter(x[:, 0], x[:, 1], s=9, color=rgba, zorder=2)
            est = beliefs.estimate(name).numpy()
            ax.scatter(est[0], est[1], marker="x", s=70, color=cmap(v % 10), lw=2, zorder=5)
    fig.suptitle(f"clutter {inst.settings.clutter}: true positions (o), estimates (x), clutter means (squares)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown_table(summary: list[dict], particles: int, noisy: int) -> str:
    """The summary as markdown: the clutter sweep (error and MMD^2) and the particle sweep (error)."""
    methods = _methods(summary)
    lines = [f"Clutter sweep, {particles} particles: mean error [m] / mean MMD^2 (± standard error over runs)", ""]
    lines.append("| clutter | runs | " + " | ".join(methods) + " | 50 true samples MMD^2 |")
    lines.append("|---:|---:|" + "---|" * len(methods) + "---:|")
    rows = _rows(summary, particles=particles)
    for c in sorted({s["clutter"] for s in rows}):
        cells = []
        for m in methods:
            s = next((s for s in rows if s["clutter"] == c and s["method"] == m), None)
            cells.append(
                "—" if s is None else f"{s['error']:.3f} ± {s['error_sem']:.3f} / {s['mmd2']:.4f} ± {s['mmd2_sem']:.4f}"
            )
        ref = next(s for s in rows if s["clutter"] == c)
        lines.append(f"| {c} | {ref['runs']} | " + " | ".join(cells) + f" | {ref['gt_floor_mmd2']:.4f} |")
    lines += ["", "Particle sweep: mean error [m] (MMD^2 in brackets)", ""]
    lines.append("| clutter | particles | " + " | ".join(methods) + " |")
    lines.append("|---:|---:|" + "---|" * len(methods))
    for c in sorted({0, noisy}):
        sub = _rows(summary, clutter=c)
        for n in sorted({s["particles"] for s in sub}):
            cells = []
            for m in methods:
                s = next((s for s in sub if s["particles"] == n and s["method"] == m), None)
                cells.append("—" if s is None else f"{s['error']:.3f} ({s['mmd2']:.4f})")
            lines.append(f"| {c} | {n} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
