"""`make bench`: run every benchmark and keep a copy of its output.

Runs every bench/bench_*.py (each in its own process), stream its output, and keep a copy in
bench_output/bench-<date>.txt. Each benchmark measures its own baseline in the same run and prints ratios.
"""

from __future__ import annotations

import datetime as dt
import os
import platform
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ORDER = ["bench_diversity", "bench_sim", "bench_bridge", "bench_monitor", "bench_analyze", "bench_train", "bench_scale"]


def main() -> int:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    # 1..101: higher ids collide with the ephemeral port range on one host
    os.environ.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 101))
    out_dir = HERE.parent / "bench_output"
    out_dir.mkdir(exist_ok=True)
    stamp = dt.datetime.now().strftime("%Y-%m-%d")
    log_path = out_dir / f"bench-{stamp}.txt"
    names = [n for n in ORDER if (HERE / f"{n}.py").exists()]
    names += sorted(p.stem for p in HERE.glob("bench_*.py") if p.stem not in names)
    header = (f"snd_monitor benchmarks, {dt.datetime.now():%Y-%m-%d %H:%M}, {platform.machine()}, "
              f"{os.cpu_count()} cores, Python {platform.python_version()}\n")
    failed = []
    with open(log_path, "w") as log:
        print(header, end="")
        log.write(header)
        for name in names:
            banner = f"\n===== {name} =====\n"
            print(banner, end="", flush=True)
            log.write(banner)
            proc = subprocess.Popen([sys.executable, str(HERE / f"{name}.py")], stdout=subprocess.PIPE,
                                    stderr=subprocess.STDOUT, text=True)
            for line in proc.stdout:
                print(line, end="", flush=True)
                log.write(line)
            if proc.wait() != 0:
                failed.append(name)
    print(f"\nfull log: {log_path}")
    if failed:
        print(f"benchmarks that crashed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
