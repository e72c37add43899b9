"""Figures of an offline analysis (matplotlib, Agg backend; no display needed).

* ``snd_over_steps.png``: SND (top) and HSE (bottom) per window against the window's last observation step, one
  line per bag (legend), recorded live /snd values as dots, disturbance changes as dashed vertical lines.
* ``distance_matrix.png``: the whole-bag behavioural distance matrix of each bag, annotated heatmap.
* ``contributions.png``: per-agent share of the diversity (row sums normalised, paper "Behavioral Distance
  Matrix"), grouped bars per bag.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _x(result, row) -> float:
    return row.last_step + result.episode_offsets.get(row.episode, 0)


def plot_snd_over_steps(results, path: Path) -> Path:
    """Plot SND and HSE over steps, one line per bag, into ``path`` (PNG); returns ``path``."""
    plt = _plt()
    fig, (ax_snd, ax_hse) = plt.subplots(2, 1, figsize=(10, 6.5), sharex=True, constrained_layout=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    marked: set = set()
    for k, r in enumerate(results):
        c = colours[k % len(colours)]
        xs = np.array([_x(r, w) for w in r.rows], dtype=float)
        ax_snd.plot(xs, [w.snd for w in r.rows], color=c, lw=1.6, label=f"{r.label} (recomputed)")
        ax_hse.plot(xs, [w.hse for w in r.rows], color=c, lw=1.6, label=r.label)
        lx = [(live["last_step"] + r.episode_offsets.get(live.get("episode", 0), 0), live["snd"])
              for live in r.live if live.get("recomputed") is not None]
        if lx:
            ax_snd.scatter([a for a, _ in lx], [b for _, b in lx], s=10, color=c, marker="o", alpha=0.5,
                           edgecolors="none", label=f"{r.label} (live /snd)")
        for d in r.disturbances:
            if "step" not in d:
                continue
            value = d["value"]
            text = value if isinstance(value, str) else f"{value:g}"
            for ax in (ax_snd, ax_hse):
                ax.axvline(d["step"], color=c, ls="--", lw=1.0, alpha=0.8)
            key = (d["topic"], round(d["step"]))
            if key not in marked:
                marked.add(key)
                ax_snd.annotate(f"{d['topic']}={text}", xy=(d["step"], 1.0), xycoords=("data", "axes fraction"),
                                xytext=(2, -10), textcoords="offset points", fontsize=7, color=c, rotation=90,
                                va="top")
    ax_snd.set_ylabel("SND (action units)")
    ax_hse.set_ylabel("HSE")
    ax_hse.set_xlabel("observation step (window end)")
    ax_snd.set_title("System Neural Diversity over the recording")
    ax_snd.grid(alpha=0.3)
    ax_hse.grid(alpha=0.3)
    ax_snd.legend(fontsize=8, loc="best")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_distance_matrices(results, path: Path) -> Path:
    """Plot each bag's final behavioural distance matrix as a heat map into ``path`` (PNG); returns ``path``."""
    plt = _plt()
    n = len(results)
    size = max(len(r.agent_ids) for r in results)
    side = max(3.6, 0.75 * size + 1.8)
    fig, axes = plt.subplots(1, n, figsize=(side * n, side), squeeze=False, constrained_layout=True)
    vmax = max(float(np.nanmax(r.matrix)) if r.matrix.size else 0.0 for r in results) or 1.0
    for ax, r in zip(axes[0], results, strict=True):
        m = r.matrix
        im = ax.imshow(m, cmap="viridis", vmin=0.0, vmax=vmax)
        ax.set_xticks(range(len(r.agent_ids)), r.agent_ids, rotation=45, ha="right", fontsize=8)
        ax.set_yticks(range(len(r.agent_ids)), r.agent_ids, fontsize=8)
        for i in range(m.shape[0]):
            for j in range(m.shape[1]):
                v = m[i, j]
                ax.text(j, i, "-" if math.isnan(v) else f"{v:.3g}", ha="center", va="center", fontsize=7,
                        color="white" if (math.isnan(v) or v < 0.6 * vmax) else "black")
        ax.set_title(f"{r.label}\nSND {r.snd:.4g}, {len(r.samples)} samples", fontsize=9)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label="d(i, j)")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_contributions(results, path: Path) -> Path:
    """Plot each agent's mean contribution to SND, one bar group per bag, into ``path`` (PNG); returns ``path``."""
    plt = _plt()
    agents: list[str] = []
    for r in results:
        agents.extend(a for a in r.agent_ids if a not in agents)
    fig, ax = plt.subplots(figsize=(max(5.0, 0.7 * len(agents) * max(1, len(results)) + 2), 4),
                           constrained_layout=True)
    width = 0.8 / max(1, len(results))
    for k, r in enumerate(results):
        share = dict(zip(r.agent_ids, np.asarray(r.contributions, dtype=float), strict=True))
        xs = np.arange(len(agents)) + (k - (len(results) - 1) / 2) * width
        ax.bar(xs, [share.get(a, np.nan) * 100 for a in agents], width=width, label=r.label)
    ax.set_xticks(range(len(agents)), agents, rotation=30, ha="right")
    ax.set_ylabel("share of system diversity (%)")
    ax.set_title("Per-agent contribution (normalised row sums of the distance matrix)")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_figures(results, out: Path) -> list[Path]:
    """All figures into ``out``; returns their paths."""
    out = Path(out)
    return [plot_snd_over_steps(results, out / "snd_over_steps.png"),
            plot_distance_matrices(results, out / "distance_matrix.png"),
            plot_contributions(results, out / "contributions.png")]
