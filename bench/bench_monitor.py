"""Benchmark of the live monitor: sustained rate vs a bare rclpy subscriber, and report latency.

For teams of 4, 8 and 16 robots this process publishes PolicyEvaluation messages (one per robot and step, each
with the robot's policy on every teammate's observation, i.e. n entries) at increasing step rates (50, 100, 200,
... steps/s until a level fails, then 3 geometric bisections between the last sustained and the first failed
rate, i.e. a resolution of x2^(1/8) = 9 %), first to a
bare rclpy subscriber process (counts messages), then to the installed ``monitor`` executable (window 100,
publish_every 1). A rate is *sustained* when the bare subscriber receives every message, resp. when the monitor
completes every sample with none expired (read from /diagnostics). Ratio = highest sustained monitor rate /
highest sustained bare rate (target >= 0.8). Latency = time from publishing the last evaluation of a step to
receiving the first /snd report whose last_step covers it, at 50 Hz (target p99 < 10 ms for 8 robots).

Run: ``. scripts/env.sh && python bench/bench_monitor.py`` (about 3-4 minutes; prints a final summary line).
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import threading
import time
from datetime import UTC, datetime

import numpy as np

TEAMS = (4, 8, 16)
START_RATE = 50  # steps/s; messages/s = n * rate. Doubled per level up to MAX_RATE until a level fails ...
MAX_RATE = 3200
BISECT = 3  # ... then this many geometric bisections between the last OK and the first failed rate (x2^(1/8))
LEVEL_S = 2.0
LATENCY_S = 4.0  # the 50 Hz monitor level, whose latencies are reported, runs longer (200 steps, 1600 at n=8)
DRAIN_S = 1.0
FLUSH_STEPS = 60  # after a failed monitor level: > max_pending_steps steps at 50 Hz expire what it left behind
ACTION_DIM = 2


def bare_subscriber(n: int) -> int:
    """Child process: n plain subscriptions (same QoS as the monitor), prints the running count every 0.1 s."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from snd_msgs.msg import PolicyEvaluation

    from snd_monitor.nodes.ros_util import stream_qos

    rclpy.init()
    node = rclpy.create_node("bench_bare_subscriber")
    count = [0]

    def cb(_msg):
        count[0] += 1

    for i in range(n):
        node.create_subscription(PolicyEvaluation, f"/bench_a{i}/policy_evaluation", cb, stream_qos())
    node.create_timer(0.1, lambda: print(f"count {count[0]}", flush=True))
    exe = SingleThreadedExecutor()
    exe.add_node(node)
    try:
        exe.spin()
    except (KeyboardInterrupt, Exception):
        pass
    finally:
        rclpy.try_shutdown()
    return 0


class LineReader:
    """Keeps the last stdout line of a child process (thread)."""

    def __init__(self, proc):
        self.last = ""
        self._t = threading.Thread(target=self._run, args=(proc,), daemon=True)
        self._t.start()

    def _run(self, proc):
        for line in proc.stdout:
            self.last = line.strip()


class Bench:
    def __init__(self):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from snd_msgs.msg import ActionDistribution, PolicyEvaluation, SystemDiversity

        from snd_monitor.nodes.ros_util import float32_array, stream_qos

        rclpy.init()
        self.node = rclpy.create_node("bench_monitor_driver")
        self.listen = rclpy.create_node("bench_monitor_listener")
        self._types = (ActionDistribution, PolicyEvaluation)
        self._f32 = float32_array
        self.qos = stream_qos()
        self.reports: list[tuple[float, int]] = []  # (receive time, last_step)
        self.diag: dict[str, str] = {}
        self.listen.create_subscription(SystemDiversity, "/snd", self._on_snd, stream_qos(100))
        self.listen.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 10)
        self.exe = SingleThreadedExecutor()
        self.exe.add_node(self.listen)
        self._spin = threading.Thread(target=self._spin_forever, daemon=True)
        self._spin.start()
        self.pubs: list = []
        self.step = 0

    def _spin_forever(self):
        try:
            self.exe.spin()
        except Exception:  # noqa: BLE001 - shutdown
            pass

    def _on_snd(self, msg):
        self.reports.append((time.perf_counter(), int(msg.last_step)))

    def _on_diag(self, msg):
        for status in msg.status:
            if status.name == "snd_monitor: window":
                self.diag = {kv.key: kv.value for kv in status.values}

    def make_team(self, n: int):
        for p in self.pubs:
            self.node.destroy_publisher(p)
        ActionDistribution, PolicyEvaluation = self._types
        self.pubs = [self.node.create_publisher(PolicyEvaluation, f"/bench_a{i}/policy_evaluation", self.qos)
                     for i in range(n)]
        rng = np.random.default_rng(n)
        self.msgs = []
        for i in range(n):
            msg = PolicyEvaluation()
            msg.agent_id = f"bench_a{i}"
            entries = []
            for k in range(n):
                d = ActionDistribution()
                d.observed_agent_id = f"bench_a{k}"
                d.mean = self._f32(rng.normal(size=ACTION_DIM) + i)
                d.std = self._f32(rng.uniform(0.1, 1.0, size=ACTION_DIM))
                entries.append(d)
            msg.distributions = entries
            self.msgs.append(msg)

    def wait_subscribers(self, count: int, timeout: float = 30.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if all(p.get_subscription_count() >= count for p in self.pubs):
                return
            time.sleep(0.05)
        raise RuntimeError(f"subscribers did not appear within {timeout} s")

    def publish_step(self, step: int) -> None:
        """Publish the team's PolicyEvaluation messages of ``step`` (one per publisher)."""
        for msg, pub in zip(self.msgs, self.pubs, strict=True):
            msg.header.stamp.sec = step
            for d in msg.distributions:
                d.observation_step = step
            pub.publish(msg)

    def prepare_step(self, step: int) -> None:
        """Work for ``step`` done between steps, outside the publish timing (none here)."""

    def run_level(self, rate: float, seconds: float) -> dict:
        """Publish steps at ``rate`` for ``seconds``; returns sent counts, achieved rate, last-publish times."""
        steps = int(rate * seconds)
        period = 1.0 / rate
        t_last = {}
        first = self.step
        self.prepare_step(self.step)
        start = time.perf_counter()
        for j in range(steps):
            target = start + j * period
            now = time.perf_counter()
            if target > now:
                time.sleep(target - now)
            s = self.step
            self.publish_step(s)
            t_last[s] = time.perf_counter()
            self.step += 1
            self.prepare_step(self.step)
        elapsed = time.perf_counter() - start
        return {"steps": steps, "messages": steps * len(self.pubs), "achieved": steps / elapsed,
                "t_last": t_last, "first_step": first, "last_step": self.step - 1}

    def latencies(self, t_last: dict) -> np.ndarray:
        reports = list(self.reports)
        out = []
        idx = 0
        for s in sorted(t_last):
            while idx < len(reports) and reports[idx][1] < s:
                idx += 1
            if idx < len(reports) and reports[idx][0] >= t_last[s]:
                out.append(reports[idx][0] - t_last[s])
            elif idx < len(reports):
                # report received before our timestamp was taken (sub-microsecond race): count as 0
                out.append(0.0)
        return np.asarray(out)

    def close(self):
        import rclpy

        self.exe.shutdown(timeout_sec=2.0)
        self._spin.join(2.0)
        self.listen.destroy_node()
        self.node.destroy_node()
        rclpy.try_shutdown()


def installed_monitor() -> str:
    from snd_monitor.nodes.ros_util import package_executable

    return package_executable("monitor")


def stop(proc) -> None:
    if proc.poll() is None:
        proc.send_signal(2)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def ladder(run, log_row) -> list:
    """Find the highest sustained rate: doubling, then bisection; returns the rows in run order.

    Rates START_RATE, x2, ... until a level fails (or MAX_RATE passes), then BISECT geometric bisections
    between the highest sustained and the lowest failed rate. ``run(rate)`` -> (row, ok).
    """
    rows = []
    ok_rate, bad_rate = None, None
    rate = START_RATE
    while rate <= MAX_RATE:
        row, ok = run(rate)
        rows.append(row)
        log_row(row)
        if not ok:
            bad_rate = rate
            break
        ok_rate = rate
        rate *= 2
    if ok_rate is not None and bad_rate is not None:
        for _ in range(BISECT):
            rate = round((ok_rate * bad_rate) ** 0.5)
            if rate in (ok_rate, bad_rate):
                break
            row, ok = run(rate)
            rows.append(row)
            log_row(row)
            if ok:
                ok_rate = rate
            else:
                bad_rate = rate
    return rows


def bench_team(bench: Bench, n: int, log) -> dict:
    bench.make_team(n)
    result = {"n": n, "bare": [], "monitor": [], "latency": None}
    # --- bare subscriber
    bare = subprocess.Popen([sys.executable, __file__, "--bare", str(n)], stdout=subprocess.PIPE, text=True)
    reader = LineReader(bare)

    def run_bare(rate):
        before = int(reader.last.split()[1]) if reader.last else 0
        lvl = bench.run_level(rate, LEVEL_S)
        time.sleep(DRAIN_S)
        got = int(reader.last.split()[1]) - before
        ok = got == lvl["messages"] and lvl["achieved"] >= 0.9 * rate
        return (rate, lvl["achieved"], ok, got, lvl["messages"]), ok

    def log_bare(row):
        rate, achieved, ok, got, sent = row
        log(f"  n={n:2d} bare     {rate:5d} steps/s (achieved {achieved:7.1f}, {n * achieved:8.0f} msg/s): "
            f"received {got}/{sent} {'OK' if ok else 'LOSS'}")

    try:
        bench.wait_subscribers(1)
        time.sleep(0.5)
        result["bare"] = ladder(run_bare, log_bare)
    finally:
        stop(bare)
    time.sleep(0.5)
    # --- monitor
    agents = "[" + ",".join(f"bench_a{i}" for i in range(n)) + "]"
    mon = subprocess.Popen([installed_monitor(), "--ros-args", "-p", f"agents:={agents}", "-p", "window:=100",
                            "-p", "agent_timeout:=60.0", "-p", "diagnostics_period:=0.2", "-p",
                            "publish_every:=1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    def run_monitor(rate):
        before = dict(bench.diag)
        bench.reports.clear()
        lvl = bench.run_level(rate, LATENCY_S if rate == START_RATE else LEVEL_S)
        time.sleep(DRAIN_S + 0.3)
        after = dict(bench.diag)
        completed = int(after["complete_samples"]) - int(before.get("complete_samples", 0))
        expired = int(after["expired_samples"]) - int(before.get("expired_samples", 0))
        expected = n * lvl["steps"]
        ok = completed == expected and expired == 0 and lvl["achieved"] >= 0.9 * rate
        lat = bench.latencies(lvl["t_last"])
        if rate == START_RATE:
            result["latency"] = lat
        if not ok:  # samples the failed level left pending expire here, not in the next level
            bench.run_level(50, FLUSH_STEPS / 50)
            time.sleep(DRAIN_S)
        return (rate, lvl["achieved"], ok, completed, expected, expired, lat, len(bench.reports)), ok

    def log_monitor(row):
        rate, achieved, ok, completed, expected, expired, lat, reports = row
        p50 = np.percentile(lat, 50) * 1e3 if lat.size else float("nan")
        p99 = np.percentile(lat, 99) * 1e3 if lat.size else float("nan")
        log(f"  n={n:2d} monitor  {rate:5d} steps/s (achieved {achieved:7.1f}): samples {completed}/{expected}, "
            f"expired {expired} {'OK' if ok else 'FAIL'}; latency p50 {p50:.2f} ms p99 {p99:.2f} ms "
            f"({lat.size} steps, {reports} reports)")

    try:
        bench.wait_subscribers(1)
        bench.diag = {}
        deadline = time.monotonic() + 20
        while not bench.diag and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        result["monitor"] = ladder(run_monitor, log_monitor)
    finally:
        stop(mon)
    return result


def best(rows) -> float:
    """Highest achieved rate among the sustained levels (0 if none)."""
    return max((r[1] for r in rows if r[2]), default=0.0)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--bare"]:
        return bare_subscriber(int(argv[1]))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if "ROS_DOMAIN_ID" not in os.environ:
        os.environ["ROS_DOMAIN_ID"] = str(1 + os.getpid() % 101)  # 1..101 (ephemeral ports above)
    t0 = time.monotonic()
    cpu = next((ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name")),
               platform.processor())
    print(f"bench_monitor: {datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {platform.node()}, {cpu}, "
          f"{os.cpu_count()} cores, Python {platform.python_version()}, ROS_DOMAIN_ID {os.environ['ROS_DOMAIN_ID']}",
          flush=True)
    bench = Bench()
    results = []
    try:
        for n in TEAMS:
            results.append(bench_team(bench, n, lambda s: print(s, flush=True)))
    finally:
        bench.close()
    parts = []
    for r in results:
        b, m = best(r["bare"]), best(r["monitor"])
        ratio = m / b if b else float("nan")
        lat = r["latency"]
        p50 = np.percentile(lat, 50) * 1e3 if lat is not None and lat.size else float("nan")
        p99 = np.percentile(lat, 99) * 1e3 if lat is not None and lat.size else float("nan")
        capped = " (both sustained MAX_RATE)" if b >= MAX_RATE * 0.9 and m >= MAX_RATE * 0.9 else ""
        print(f"n={r['n']:2d}: max sustained steps/s monitor {m:.0f} vs bare {b:.0f} -> ratio {ratio:.2f}{capped}; "
              f"latency at 50 Hz p50 {p50:.2f} ms p99 {p99:.2f} ms")
        parts.append(f"n{r['n']} ratio {ratio:.2f} p99@50Hz {p99:.1f}ms")
    r8 = next(r for r in results if r["n"] == 8)
    p99_8 = np.percentile(r8["latency"], 99) * 1e3 if r8["latency"] is not None and r8["latency"].size else 1e9
    ratios_ok = all((best(r["monitor"]) / best(r["bare"]) if best(r["bare"]) else 0) >= 0.8 for r in results)
    print(f"SUMMARY bench_monitor: {'; '.join(parts)}; targets ratio>=0.8 {'met' if ratios_ok else 'NOT met'}, "
          f"p99(8 robots, 50 Hz)<10ms {'met' if p99_8 < 10 else 'NOT met'}; {time.monotonic() - t0:.0f} s",
          flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
