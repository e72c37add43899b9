"""Ctrl-C ends a whole running team cleanly (issue 10.18).

The installed sim_bridge, policy_node, monitor and record, busy publishing, get SIGINT once, or twice in quick
succession, and every one exits 0 with no traceback on its output (no ``RCLError: publisher's context is invalid`` from
a timer, no ``KeyboardInterrupt`` in destroy_node).
"""

from __future__ import annotations

import os
import signal
import time

import pytest
from ros_helpers import Proc, executable, require_workspace, wait_for

AGENTS = ["agent_0", "agent_1"]
REPETITIONS = 3


@pytest.fixture
def listener():
    import rclpy

    rclpy.init()
    node = rclpy.create_node("shutdown_test")
    yield node
    node.destroy_node()
    rclpy.try_shutdown()


def start_team(tmp_path, rep: int) -> list[Proc]:
    from sim_bridge.policies import export_reference_policies

    policies = export_reference_policies("navigation", "heterogeneous", tmp_path / "pol", n_agents=len(AGENTS))
    team = "[" + ",".join(AGENTS) + "]"
    logs = tmp_path / f"rep{rep}"
    logs.mkdir()
    procs = [Proc([executable("record"), "-o", logs / "bag", "--storage", "mcap", "/snd",
                   *[f"/{a}/{t}" for a in AGENTS for t in ("observation", "policy_evaluation")]],
                  log=logs / "record.log")]
    procs.append(Proc([executable("monitor"), "--ros-args", "-p", f"agents:={team}", "-p", "diagnostics_period:=0.05"],
                      log=logs / "monitor.log"))
    for agent, policy in zip(AGENTS, policies, strict=True):
        procs.append(Proc([executable("policy_node"), "--ros-args", "-r", f"__ns:=/{agent}", "-p", f"policy:={policy}",
                           "-p", f"team:={team}", "-p", "flush_period:=0.001"], log=logs / f"{agent}.log"))
    # realtime at 200 Hz: the bridge's timer publishes observations, markers and rewards all the time
    procs.append(Proc([executable("sim_bridge"), "--ros-args", "-p", "scenario:=navigation", "-p", "mode:=realtime",
                       "-p", "rate:=200.0", "-p", 'scenario_args:="{n_agents: 2, max_steps: 1000000}"'],
                      log=logs / "sim_bridge.log"))
    return procs


@pytest.mark.parametrize("signals", [1, 2])
def test_sigint_once_or_twice_ends_every_node_with_exit_0(signals, tmp_path, listener):
    require_workspace()
    import rclpy
    from snd_msgs.msg import SystemDiversity

    reports: list = []
    listener.create_subscription(SystemDiversity, "/snd", reports.append, 10)
    spin = lambda: rclpy.spin_once(listener, timeout_sec=0.05)  # noqa: E731
    failures = []
    for rep in range(REPETITIONS):
        procs = start_team(tmp_path, rep)
        try:
            reports.clear()
            wait_for(lambda: len(reports) >= 5, 60, spin, "the team to run (5 /snd reports)")
            # every process past its imports (a Ctrl-C while Python is still importing is not a node's shutdown)
            recorder = procs[0]
            wait_for(lambda: "recording /snd" in recorder.output(), 60, spin,  # noqa: B023 - waited on at once
                     "the recorder to subscribe")
            for p in procs:
                assert p.popen.poll() is None, f"a process died before the signal:\n{p.output()}"
            gap = 0.02 + 0.1 * rep  # second Ctrl-C at different moments of the shutdown
            for p in procs:
                os.killpg(p.popen.pid, signal.SIGINT)
            if signals == 2:
                time.sleep(gap)
                for p in procs:
                    if p.popen.poll() is None:
                        os.killpg(p.popen.pid, signal.SIGINT)
            for p in procs:
                try:
                    code = p.popen.wait(20)
                except Exception:  # noqa: BLE001 - a hang is reported as a failure below
                    code = "hang"
                name = p.log_path.stem
                out = p.output()
                if code != 0 or "Traceback" in out or "RCLError" in out:
                    failures.append(f"rep {rep} {name}: exit {code}\n{out[-1500:]}")
        finally:
            for p in procs:
                p.stop()
    assert not failures, "\n\n".join(failures)
