"""Training figures: SND and reward over iterations (matplotlib, Agg backend; no display needed)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg", force=True)
import matplotlib.pyplot as plt  # noqa: E402 - the backend must be chosen first


def _column(rows: list[dict[str, Any]], key: str) -> list[float]:
    return [float(r[key]) if r.get(key) not in ("", None) else math.nan for r in rows]


def _schedule_lines(ax, schedule) -> None:
    for it, key, value in schedule:
        ax.axvline(it, color="0.5", linestyle="--", linewidth=0.8)
        ax.annotate(f"{key}={value:g}", (it, 1.0), xycoords=("data", "axes fraction"), fontsize=7,
                    rotation=90, va="top", ha="right", color="0.4")


def plot_training(rows: list[dict[str, Any]], schedule, out: Path) -> list[Path]:
    """Write snd_over_training.png and reward_over_training.png from metrics rows (``ppo.METRIC_COLUMNS``).

    SND_des (dico) is drawn dashed; schedule entries are dashed vertical lines. Returns the two paths.
    """
    it = _column(rows, "iteration")
    paths = []
    for key, label, name in (("snd", "SND (W2, action units)", "snd_over_training.png"),
                             ("reward", "mean episode return", "reward_over_training.png")):
        fig, ax = plt.subplots(figsize=(6, 3.5), dpi=100)
        ax.plot(it, _column(rows, key), color="tab:blue", linewidth=1.2, label=key)
        if key == "snd" and any(not math.isnan(v) for v in _column(rows, "snd_des")):
            ax.plot(it, _column(rows, "snd_des"), color="tab:red", linestyle="--", linewidth=1, label="SND_des")
            ax.legend(fontsize=8)
        _schedule_lines(ax, schedule)
        ax.set_xlabel("iteration")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        fig.tight_layout()
        path = Path(out) / name
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths
