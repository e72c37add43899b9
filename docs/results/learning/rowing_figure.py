"""docs/results/learning/rowing.png from the three rowing metrics.csv files."""
import csv

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

fig, axes = plt.subplots(1, 2, figsize=(10, 3.5), dpi=100)
for name, label in (("rowing_het", "het"), ("rowing_dico", "dico eq, SND_des 1.333"), ("rowing_hom", "hom")):
    rows = list(csv.DictReader(open(f"docs/results/learning/{name}/metrics.csv")))
    it = [int(r["iteration"]) for r in rows]
    axes[0].plot(it, [float(r["reward"]) for r in rows], label=label)
    axes[1].plot(it, [float(r["snd"]) for r in rows], label=label)
axes[1].axhline(4 / 3, color="0.5", linestyle="--", linewidth=0.8, label="n/(n-1) = 4/3")
axes[0].set_ylabel("goals reached per episode (mean return)")
axes[1].set_ylabel("SND (W2, action units)")
for ax in axes:
    ax.set_xlabel("iteration (6000 frames each)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
fig.suptitle("rowing, 4 rowers, MAPPO, seed 0")
fig.tight_layout()
fig.savefig("docs/results/learning/rowing.png")
