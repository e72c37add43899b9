"""`demo`: a whole simulated team, live, in one command.

Starts real nodes as separate processes, all from the install tree: the pymunk ``sim_bridge`` (lockstep), one
``policy_node`` per robot (the scenario's reference policies, exported to TorchScript), the ``monitor`` and
``record``. While it runs, a terminal view shows SND and HSE with a sparkline, the distance matrix, per-agent
contributions, the sim step and diagnostics warnings. At the end (or on Ctrl-C) every process is stopped (SIGINT,
then SIGKILL for stragglers: no orphans), the bag is closed, and the analyser writes the CSV and figures.

Default: ``navigation`` with 4 agents (``--n-agents N`` up to 64), each with its own goal; a third of the way in
the goals are merged at their centroid (the task then needs no diversity: SND falls to 0), later they are spread
again (SND comes back). ``--scenario wind_flocking`` switches the wind on and off instead (with the hand-written
role policies SND moves only a little there: the roles differ whatever the wind). Above 8 agents the policies run
in one ``policy_host`` process (``--policy-processes``), and the view summarises the matrix and draws the
contributions as bars. Discovery stays on loopback (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) unless the caller
set the variable.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from collections import deque
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from snd_monitor.nodes.ros_util import package_executable

SPARK = "▁▂▃▄▅▆▇█"
BAR = " ▏▎▍▌▋▊▉█"  # eighths of a cell
FULL_MATRIX_MAX = 8  # agents; above this the view summarises the matrix
MAX_AGENTS = 64

# Per scenario: kwargs, a disturbance schedule as (fraction of the run, wind) and the monitor window (steps).
DEFAULTS: dict[str, dict[str, Any]] = {
    "wind_flocking": {"kwargs": {"max_steps": 100000},
                      "schedule": [(0.0, "wind", 0.0), (0.3, "wind", 2.0), (0.65, "wind", 0.0)]},
    "navigation": {"kwargs": {"n_agents": 4, "max_steps": 100000},
                   "schedule": [(0.0, "goal_spread", 1.0), (0.35, "goal_spread", 0.0), (0.7, "goal_spread", 1.0)]},
    "rowing": {"kwargs": {"n_agents": 4, "max_steps": 200}, "schedule": []},
    "joint_passage_size": {"kwargs": {}, "schedule": []},
    "joint_passage": {"kwargs": {}, "schedule": []},
}


def sparkline(values, width: int = 48) -> str:
    """Unicode sparkline of the last ``width`` values, scaled to their own min..max."""
    vals = list(values)[-width:]
    if not vals:
        return ""
    lo, hi = min(vals), max(vals)
    span = hi - lo or 1.0
    return "".join(SPARK[min(len(SPARK) - 1, int((v - lo) / span * (len(SPARK) - 1) + 0.5))] for v in vals)


def bar(fraction: float, width: int) -> str:
    """A horizontal bar of ``fraction`` (0..1) of ``width`` cells, in eighths of a cell."""
    eighths = int(round(max(0.0, min(1.0, fraction)) * width * 8))
    return (BAR[-1] * (eighths // 8) + (BAR[eighths % 8] if eighths % 8 else "")).ljust(width)


def team_view(agent_ids, matrix: np.ndarray, contributions, width: int = 40, top: int = 5) -> list[str]:
    """Terminal lines for the distance matrix and the contributions of a team of any size.

    Up to FULL_MATRIX_MAX agents: the whole matrix and one contribution bar per agent. Larger teams: the
    matrix summarised (off-diagonal min / median / max, closest and farthest pair), a strip with one block
    per agent (its contribution, scaled from the smallest to the largest) and bars for the ``top`` largest and
    smallest.
    """
    ids = list(agent_ids)
    n = len(ids)
    contrib = np.asarray(contributions, dtype=float)
    lines = []
    name_w = max(len(a) for a in ids) if ids else 0
    if n <= FULL_MATRIX_MAX:
        lines.append("distance matrix:" + "".join(f"{a:>10}" for a in ids))
        for a, row in zip(ids, matrix, strict=True):
            lines.append(f"{a:>16}" + "".join(f"{v:10.3f}" for v in row))
        shown = list(range(n))
    else:
        iu = np.triu_indices(n, 1)
        off = matrix[iu]
        lo, hi = int(np.argmin(off)), int(np.argmax(off))
        lines.append(f"distance matrix {n}x{n}: off-diagonal min {off[lo]:.3f}  median {np.median(off):.3f}  "
                     f"max {off[hi]:.3f}")
        lines.append(f"  closest pair {ids[iu[0][lo]]}-{ids[iu[1][lo]]}, farthest pair {ids[iu[0][hi]]}-"
                     f"{ids[iu[1][hi]]}")
        lines.append(f"contributions, one block per agent ({ids[0]}..{ids[-1]}), from "
                     f"{100 * contrib.min():.1f}% (lowest block) to {100 * contrib.max():.1f}%:")
        lines.append(f"  {sparkline(contrib, width=n)}")
        order = np.argsort(-contrib, kind="stable")
        shown = list(order[:top]) + [i for i in order[-top:] if i not in order[:top]]
    if contrib.size:
        peak = contrib.max() if contrib.max() > 0 else 1.0
        lines.append("contributions:" if n <= FULL_MATRIX_MAX else f"largest {top} and smallest {top}:")
        for i in shown:
            lines.append(f"  {ids[i]:>{name_w}} {bar(contrib[i] / peak, width)} {100 * contrib[i]:5.1f}%")
    return lines


class Team:
    """The child processes of one demo run, each in its own process group, stopped in a fixed order."""

    def __init__(self, log_dir: Path):
        self.log_dir = log_dir
        self.procs: list[tuple[str, subprocess.Popen, BinaryIO]] = []

    def start(self, name: str, args: list[str]) -> subprocess.Popen:
        """Start process ``name`` from ``args`` in a new session, logging to ``<log_dir>/<name>.log``."""
        log = open(self.log_dir / f"{name}.log", "wb")  # noqa: SIM115 - closed in stop()
        proc = subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                                env=dict(os.environ))
        self.procs.append((name, proc, log))
        return proc

    def dead(self) -> list[str]:
        """Names of started processes that have exited."""
        return [name for name, proc, _ in self.procs if proc.poll() is not None]

    def stop(self, names: list[str] | None = None, timeout: float = 10.0) -> None:
        """SIGINT the named processes (all when None), wait, then SIGKILL whatever is left."""
        chosen = [(n, p, f) for n, p, f in self.procs if names is None or n in names]
        for _, proc, _ in chosen:
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGINT)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + timeout
        for name, proc, log in chosen:
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                print(f"[demo] {name} did not stop on SIGINT; killing it", file=sys.stderr)
            try:
                os.killpg(proc.pid, signal.SIGKILL)  # the group too: no orphans
            except ProcessLookupError:
                pass
            proc.wait()
            log.close()
        self.procs = [t for t in self.procs if t not in chosen]


class LiveView:
    """Subscribes to /snd, /diagnostics and /sim/events inside the demo process and renders a terminal view."""

    def __init__(self, window: int):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from snd_msgs.msg import SystemDiversity
        from std_msgs.msg import String

        self.node = rclpy.create_node("snd_demo_view")
        qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        self.latest = None
        self.snd_hist: deque[float] = deque(maxlen=120)
        self.hse_hist: deque[float] = deque(maxlen=120)
        self.warnings: dict[str, str] = {}
        self.events: deque[str] = deque(maxlen=4)
        self.sim_step = 0
        self.reports = 0
        self.node.create_subscription(SystemDiversity, "/snd", self._on_snd, qos)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, qos)
        self.node.create_subscription(String, "/sim/events", self._on_event, qos)

    def _on_snd(self, msg) -> None:
        self.latest = msg
        self.reports += 1
        self.snd_hist.append(msg.snd)
        self.hse_hist.append(msg.hse)

    def _on_event(self, msg) -> None:
        self.events.append(msg.data)

    def _on_diag(self, msg) -> None:
        for st in msg.status:
            level = st.level if isinstance(st.level, int) else int.from_bytes(st.level, "little")
            if st.name == "sim_bridge":
                for kv in st.values:
                    if kv.key == "step":
                        self.sim_step = int(kv.value)
            key = f"{st.name}/{st.hardware_id}"
            if level >= 1:
                self.warnings[key] = st.message
            else:
                self.warnings.pop(key, None)

    def render_text(self, elapsed: float, duration: float) -> str:
        """Terminal status text: time, sim step, report count and the latest SND report per agent."""
        lines = [f"snd_monitor demo  t={elapsed:5.1f}/{duration:.0f} s  sim step {self.sim_step}  "
                 f"reports {self.reports}"]
        msg = self.latest
        if msg is None:
            lines.append("waiting for the first /snd report ...")
        else:
            n = len(msg.agent_ids)
            lines.append(f"SND {msg.snd:7.3f}  {sparkline(self.snd_hist)}")
            lines.append(f"HSE {msg.hse:7.3f}  {sparkline(self.hse_hist)}")
            lines.append(f"window steps {msg.first_step}..{msg.last_step}, {msg.samples} samples, "
                         f"metric {msg.metric}")
            if n:
                matrix = np.asarray(msg.distance_matrix, dtype=float).reshape(n, n)
                lines += team_view(msg.agent_ids, matrix, msg.contributions)
        for e in self.events:
            lines.append(f"event: {e}")
        warnings = sorted(self.warnings.items())
        for k, v in warnings[:6]:
            lines.append(f"WARN {k}: {v[:100]}")
        if len(warnings) > 6:
            lines.append(f"... and {len(warnings) - 6} more warnings")
        return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    """The ``demo`` command line."""
    ap = argparse.ArgumentParser(prog="demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="navigation", choices=sorted(DEFAULTS))
    ap.add_argument("--policies", default="heterogeneous", choices=["heterogeneous", "homogeneous"])
    ap.add_argument("--n-agents", type=int, default=None,
                    help=f"team size for navigation / rowing (default 4, at most {MAX_AGENTS})")
    ap.add_argument("--policy-processes", default="auto", choices=["auto", "host", "separate"],
                    help=f"host: one policy_host process for the team; separate: one policy_node per robot; "
                         f"auto: separate up to {FULL_MATRIX_MAX} robots, host above")
    ap.add_argument("--duration", type=float, default=60.0, help="run time in seconds (default 60)")
    ap.add_argument("--out", type=Path, default=Path("demo_output"), help="output folder (default demo_output/)")
    ap.add_argument("--rate", type=float, default=20.0, help="sim step rate cap, Hz (default 20)")
    ap.add_argument("--window", type=int, default=100, help="monitor window, observation steps (default 100)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-view", action="store_true", help="plain progress lines instead of the live view")
    return ap


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``demo``: the live team, the monitor and a recording, then the analysis; returns the status."""
    args = build_parser().parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if args.duration <= 0 or args.rate <= 0 or args.window < 2:
        print("demo: --duration and --rate must be > 0 and --window >= 2", file=sys.stderr)
        return 2
    import rclpy

    from sim_bridge.policies import export_reference_policies

    out = args.out.resolve()
    bag = out / "bag"
    if bag.exists():
        import shutil

        shutil.rmtree(bag)
    (out / "logs").mkdir(parents=True, exist_ok=True)
    cfg = DEFAULTS[args.scenario]
    kwargs = dict(cfg["kwargs"])
    if args.n_agents is not None:
        if "n_agents" not in kwargs or not 1 <= args.n_agents <= MAX_AGENTS:
            print(f"demo: --n-agents takes 1..{MAX_AGENTS} and applies to navigation and rowing", file=sys.stderr)
            return 2
        kwargs["n_agents"] = args.n_agents
    policies = export_reference_policies(args.scenario, args.policies, out / "policies", **kwargs)
    agent_ids = [f"agent_{i}" for i in range(len(policies))]
    use_host = args.policy_processes == "host" or (args.policy_processes == "auto"
                                                   and len(agent_ids) > FULL_MATRIX_MAX)
    total_steps = int(args.duration * args.rate)
    schedule = "; ".join(f"{int(frac * total_steps)}:{key}={value}" for frac, key, value in cfg["schedule"])
    kwargs_yaml = "{" + ", ".join(f"{k}: {v}" for k, v in kwargs.items()) + "}"
    team_list = "[" + ", ".join(f"'{a}'" for a in agent_ids) + "]"

    team = Team(out / "logs")
    policy_procs: list[str] = []
    interrupted = False

    def on_signal(signum, frame):  # noqa: ARG001 - signal handler signature
        nonlocal interrupted
        interrupted = True

    old_int = signal.signal(signal.SIGINT, on_signal)
    old_term = signal.signal(signal.SIGTERM, on_signal)
    rclpy.init()
    view = None
    try:
        topics = ["/snd", "/sim/disturbance", "/sim/events", "/sim/episode", "/sim/reward", "/diagnostics"]
        topics += [f"/{a}/{t}" for a in agent_ids for t in ("observation", "action", "policy_evaluation")]
        team.start("record", [package_executable("record"), "-o", str(bag), "--storage", "mcap", *topics])
        team.start("monitor", [package_executable("monitor"), "--ros-args", "-p", f"agents:={team_list}",
                               "-p", f"window:={args.window}", "-p", "publish_every:=5"])
        if use_host:
            team.start("policy_host", [package_executable("policy_host"), "--ros-args", "-p", f"agents:={team_list}",
                                       "-p", f"policy_dir:={out / 'policies'}", "-p", f"team:={team_list}",
                                       "-p", "action_mode:=mean", "-p", f"seed:={args.seed}"])
            policy_procs = ["policy_host"]
        else:
            for agent, policy in zip(agent_ids, policies, strict=True):
                team.start(agent, [package_executable("policy_node"), "--ros-args", "-r", f"__ns:=/{agent}",
                                   "-p", f"agent_id:={agent}", "-p", f"policy:={policy}", "-p",
                                   f"team:={team_list}", "-p", "action_mode:=mean", "-p", f"seed:={args.seed}",
                                   # listen once the monitor and the recorder read the evaluations (10.15)
                                   "-p", "min_evaluation_subscribers:=2"])
            policy_procs = list(agent_ids)
        time.sleep(3.0)  # let policy nodes and the monitor come up and discover before the first step
        bridge_args = [package_executable("sim_bridge"), "--ros-args", "-p", f"scenario:={args.scenario}",
                       "-p", f'scenario_args:="{kwargs_yaml}"', "-p", f"seed:={args.seed}", "-p", "mode:=lockstep",
                       "-p", f"rate:={args.rate}", "-p", f"max_total_steps:={total_steps}",
                       # step 0 waits until every policy node *and* the recorder subscribe: nothing unrecorded
                       "-p", f"min_observation_subscribers:={len(policy_procs) + 1}"]
        if schedule:
            bridge_args += ["-p", f"disturbance_schedule:={schedule}"]
        team.start("sim_bridge", bridge_args)
        view = LiveView(args.window)
        live = None
        if sys.stdout.isatty() and not args.no_view:
            from rich.live import Live
            from rich.text import Text

            live = Live(Text(""), refresh_per_second=4, screen=False)
            live.start()
        t0 = time.monotonic()
        last_print = 0.0
        while not interrupted and time.monotonic() - t0 < args.duration:
            rclpy.spin_once(view.node, timeout_sec=0.05)
            elapsed = time.monotonic() - t0
            if live is not None:
                from rich.text import Text

                live.update(Text(view.render_text(elapsed, args.duration)))
            elif elapsed - last_print >= 5.0:
                last_print = elapsed
                snd = f"{view.latest.snd:.3f}" if view.latest is not None else "-"
                print(f"[demo] t={elapsed:5.1f}s step={view.sim_step} SND={snd} {sparkline(view.snd_hist, 30)}",
                      flush=True)
            dead = team.dead()
            if dead:
                print(f"[demo] process(es) exited early: {dead}; see {out / 'logs'}", file=sys.stderr)
                break
        if live is not None:
            live.stop()
            print(view.render_text(time.monotonic() - t0, args.duration))
        early_exit = bool(team.dead())
    finally:
        # Stop order: the sim first (no new observations), then policies and monitor, the recorder last.
        team.stop(["sim_bridge"])
        team.stop([*policy_procs, "monitor"])
        team.stop(["record"], timeout=20.0)
        team.stop()
        if view is not None:
            view.node.destroy_node()
        rclpy.try_shutdown()
        signal.signal(signal.SIGINT, old_int)
        signal.signal(signal.SIGTERM, old_term)

    from snd_monitor.tools import analyze

    print(f"[demo] analysing {bag}", flush=True)
    code = analyze.main([str(bag), "--out", str(out / "analysis"), "--window", str(args.window),
                         "--stride", str(max(1, args.window // 4))])
    print(f"[demo] bag:      {bag}")
    print(f"[demo] CSV:      {out / 'analysis' / 'snd.csv'}")
    print(f"[demo] figures:  {', '.join(str(p) for p in sorted((out / 'analysis').glob('*.png')))}")
    print(f"[demo] logs:     {out / 'logs'}")
    if early_exit and not interrupted:
        return 1
    return code


if __name__ == "__main__":
    sys.exit(main())
