"""`demo --duration 20` exits 0, leaves a bag, a CSV with rows and the figures, and kills every process it started.

(A 40-step window, so that a slow machine still has windows that lie wholly in the merged-goal phase.)
"""

from __future__ import annotations

import csv
import os
import subprocess
from pathlib import Path

from ros_helpers import executable, require_workspace, ros_env


def processes_mentioning(text: str) -> list[str]:
    """Command lines of live processes (other than this one) that contain ``text``."""
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cmd = (Path("/proc") / pid / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmd and int(pid) != os.getpid():
            found.append(f"{pid}: {cmd}")
    return found


def test_demo_runs_records_analyses_and_leaves_no_process(tmp_path):
    require_workspace()
    out = tmp_path / "demo_out"
    run = subprocess.run([str(executable("demo")), "--duration", "20", "--window", "40", "--out", str(out)],
                         env=ros_env(), capture_output=True, text=True, timeout=240)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert (out / "bag" / "metadata.yaml").is_file(), "the bag was not closed (no metadata.yaml)"
    with open(out / "analysis" / "snd.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) >= 3
    assert {"first_step", "last_step", "snd", "hse", "n_agents", "samples"} <= set(rows[0])
    assert max(float(r["snd"]) for r in rows) > 0.3, "the team's diversity never showed"
    assert min(float(r["snd"]) for r in rows) < 0.05, "merging the goals did not take SND to ~0"
    for name in ("snd_over_steps.png", "distance_matrix.png", "contributions.png"):
        assert (out / "analysis" / name).stat().st_size > 10_000
    import json

    summary = json.loads((out / "analysis" / "summary.json").read_text())
    live = summary["bags"][0]["live_comparison"]
    assert live["compared"] >= 10 and live["max_abs_diff_snd"] <= 1e-9, live  # live /snd == recomputed from the bag
    assert "SND=" in run.stdout and str(out / "analysis" / "snd.csv") in run.stdout
    assert processes_mentioning(str(out)) == []
