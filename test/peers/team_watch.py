"""Watcher for test/multihost_team.py, run on the monitor's host.

Prints one line per sim_bridge diagnostics message (``sim step N``) and per /snd report (``snd AGENTS``), flushed, until
SIGINT.
"""

from __future__ import annotations

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from snd_msgs.msg import SystemDiversity


def main() -> None:
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("team_watch")
    qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)

    def on_diag(msg) -> None:
        for st in msg.status:
            if st.name == "sim_bridge":
                values = {kv.key: kv.value for kv in st.values}
                print(f"sim step {values.get('step')}", flush=True)

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, qos)
    node.create_subscription(SystemDiversity, "/snd", lambda m: print(f"snd {','.join(m.agent_ids)}", flush=True),
                             qos)
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    main()
