"""Benchmark of the offline analyser.

Messages/s on a generated bag of 10^5 PolicyEvaluation messages (8 agents, each message = one policy on all 8
observations of a step, A = 2), against a bare rosbags read + deserialise of the same bag in the same run (ratio; target
>= 0.5).

Measured, each on the same mcap bag:
  baseline   AnyReader.messages() + AnyReader.deserialize() of every message (what any rosbags tool pays)
  decode     BagReader + the per-message numpy PolicyEvaluation decoder only
  analysis   analyze.analyze_bags(): read, decode, SampleAssembler, sliding windows (W=100, S=10), whole bag;
             on this clean bag: column decoder + SampleAssembler.add_clean (vectorised join), add_many windows
  per-entry  per-message decode + SampleAssembler.add of every entry (the path irregular bags fall back to)
  outputs    snd.csv, summary.json and the three PNGs (reported apart; not part of the throughput)
"""

from __future__ import annotations

import datetime as dt
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

N_AGENTS = 8
STEPS = 12_500  # x 8 policies = 10^5 PolicyEvaluation messages
ACTION_DIM = 2


def write_bag(path: Path) -> int:
    """Generate the bag with rosbags (serialised once per message); returns the message count."""
    from snd_monitor.io.bag import POLICY_EVALUATION, BagWriter

    agents = [f"agent_{i}" for i in range(N_AGENTS)]
    rng = np.random.default_rng(0)
    offsets = rng.normal(size=(N_AGENTS, 1, ACTION_DIM))
    count = 0
    with BagWriter(path, storage="mcap") as w:
        ts = w.typestore
        PE, AD = ts.types[POLICY_EVALUATION], ts.types["snd_msgs/msg/ActionDistribution"]
        H, T = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
        for a in agents:
            w.add_topic(f"/{a}/policy_evaluation", POLICY_EVALUATION)
        for step in range(STEPS):
            obs = np.sin(0.01 * step + np.arange(N_AGENTS))[:, None] * np.ones(ACTION_DIM)
            for j, a in enumerate(agents):
                mean = (offsets[j] + 0.5 * obs).astype(np.float32)
                std = np.full((N_AGENTS, ACTION_DIM), 0.2 + 0.02 * j, dtype=np.float32)
                dists = [AD(observed_agent_id=o, observation_step=step, mean=mean[i], std=std[i])
                         for i, o in enumerate(agents)]
                t = 1_700_000_000_000_000_000 + step * 50_000_000 + j * 1000
                w.write(f"/{a}/policy_evaluation", t, PE(header=H(stamp=T(sec=step, nanosec=j), frame_id=""),
                                                         agent_id=a, distributions=dists))
                count += 1
    return count


def main() -> int:
    from rosbags.highlevel import AnyReader

    from snd_monitor.io.bag import BagReader
    from snd_monitor.io.cdr import decode_policy_evaluation
    from snd_monitor.tools import analyze

    with tempfile.TemporaryDirectory(prefix="bench_analyze_") as tmp:
        bag = Path(tmp) / "bench"
        t0 = time.perf_counter()
        n = write_bag(bag)
        t_gen = time.perf_counter() - t0
        size_mb = sum(p.stat().st_size for p in bag.iterdir()) / 1e6
        print(f"generated {n} PolicyEvaluation messages ({N_AGENTS} agents x {N_AGENTS} distributions, "
              f"{size_mb:.1f} MB mcap) in {t_gen:.1f} s")

        t0 = time.perf_counter()
        with AnyReader([bag]) as reader:
            seen = 0
            for conn, _t, raw in reader.messages():
                reader.deserialize(raw, conn.msgtype)
                seen += 1
        t_base = time.perf_counter() - t0
        assert seen == n

        t0 = time.perf_counter()
        with BagReader(bag) as reader:
            dists = sum(len(decode_policy_evaluation(raw)[1]) for _topic, _t, raw in reader.messages())
        t_decode = time.perf_counter() - t0

        # what the analysis does on a clean bag: read, column decode, one vectorised join (add_clean)
        from snd_monitor.core.sampling import Rejected, SampleAssembler
        from snd_monitor.io.cdr import decode_policy_evaluation_columns

        t0 = time.perf_counter()
        with BagReader(bag) as reader:
            raws = [raw for _topic, _t, raw in reader.messages()]
        columns = decode_policy_evaluation_columns(raws)
        t_columns = time.perf_counter() - t0
        del raws
        policy_ids = sorted(set(columns.agent_ids))
        per_message = np.array([policy_ids.index(a) for a in columns.agent_ids])
        asm = SampleAssembler([f"agent_{i}" for i in range(N_AGENTS)])
        t0 = time.perf_counter()
        joined = asm.add_clean(policy_ids, columns.names, np.repeat(per_message, np.diff(columns.offsets)),
                               columns.observed_index, columns.steps, columns.mean, columns.std)
        t_join = time.perf_counter() - t0
        assert joined is not None and len(joined[1]) == STEPS * N_AGENTS

        # the per-entry path (irregular bags fall back to it): per-message decode + SampleAssembler.add
        asm = SampleAssembler([f"agent_{i}" for i in range(N_AGENTS)])
        t0 = time.perf_counter()
        with BagReader(bag) as reader:
            for _topic, _t, raw in reader.messages():
                pid, entries = decode_policy_evaluation(raw)
                for observed, step, mean, std in entries:
                    try:
                        asm.add(pid, observed, step, mean, std)
                    except Rejected:
                        pass
        t_per_entry = time.perf_counter() - t0

        config = analyze.Config(window=100, stride=10)
        t0 = time.perf_counter()
        results = analyze.analyze_bags([bag], config, progress=False)
        t_analysis = time.perf_counter() - t0
        r = results[0]
        assert r.usable and len(r.samples) == STEPS * N_AGENTS, r.error

        t0 = time.perf_counter()
        analyze.compute_windows(r.samples, config, r.start_ns)
        t_windows = time.perf_counter() - t0

        t0 = time.perf_counter()
        analyze.write_outputs(results, config, Path(tmp) / "out")
        t_out = time.perf_counter() - t0

    base_rate, decode_rate, rate = n / t_base, n / t_decode, n / t_analysis
    ratio = rate / base_rate
    print(f"baseline rosbags read+deserialise: {t_base:6.2f} s  {base_rate:9.0f} msg/s")
    print(f"per-message decode (BagReader+numpy): {t_decode:6.2f} s  {decode_rate:9.0f} msg/s  "
          f"({dists} distributions, x{decode_rate / base_rate:.2f} vs baseline)")
    print(f"analysis (read+assemble+windows):  {t_analysis:6.2f} s  {rate:9.0f} msg/s  "
          f"({len(r.samples)} samples, {len(r.rows)} windows W=100 S=10)")
    print(f"  of which read + column decode: ~{t_columns:5.2f} s, vectorised join (add_clean): ~{t_join:5.2f} s, "
          f"sliding DiversityWindow (add_many per chunk): ~{t_windows:5.2f} s")
    print(f"per-entry path for irregular bags (decode + SampleAssembler.add x{dists}): {t_per_entry:6.2f} s "
          f"(not used on this clean bag)")
    print(f"outputs (CSV, JSON, 3 PNGs):       {t_out:6.2f} s (not in the throughput)")
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"{dt.date.today().isoformat()}")
    print(f"SUMMARY bench_analyze: {rate:.0f} msg/s analysed vs {base_rate:.0f} msg/s bare rosbags "
          f"read+deserialise: ratio {ratio:.2f} (target >= 0.5: {'met' if ratio >= 0.5 else 'NOT met'})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
