"""QoS probe for test/multihost_team.py --qos-probe.

``pub QOS N RATE`` publishes N std_msgs/String messages carrying their send time (time.time_ns(); one machine, one clock
across the namespaces) at RATE Hz after a subscriber matched; ``sub QOS SECONDS`` prints one JSON line: the latency (ms)
of every message it received. QOS: reliable | best_effort (KEEP_LAST 50, VOLATILE, like stream_qos).
"""

from __future__ import annotations

import json
import sys
import time

import rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import String


def main() -> None:
    role, kind = sys.argv[1], sys.argv[2]
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50, durability=DurabilityPolicy.VOLATILE,
                     reliability=ReliabilityPolicy.RELIABLE if kind == "reliable" else ReliabilityPolicy.BEST_EFFORT)
    rclpy.init()
    node = rclpy.create_node(f"probe_{role}")
    if role == "pub":
        count, rate = int(sys.argv[3]), float(sys.argv[4])
        pub = node.create_publisher(String, "/probe", qos)
        while pub.get_subscription_count() == 0:
            rclpy.spin_once(node, timeout_sec=0.05)
        time.sleep(1.0)
        t_next = time.monotonic()
        for i in range(count):
            pub.publish(String(data=f"{i} {time.time_ns()}"))
            t_next += 1.0 / rate
            while time.monotonic() < t_next:
                rclpy.spin_once(node, timeout_sec=max(0.0, t_next - time.monotonic()))
        t_end = time.monotonic() + 5.0
        while time.monotonic() < t_end:
            rclpy.spin_once(node, timeout_sec=0.05)
    else:
        seconds = float(sys.argv[3])
        got: dict[int, float] = {}

        def on_msg(msg) -> None:
            i, sent = msg.data.split()
            got[int(i)] = (time.time_ns() - int(sent)) * 1e-6

        node.create_subscription(String, "/probe", on_msg, qos)
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            rclpy.spin_once(node, timeout_sec=0.05)
        print(json.dumps({"latency_ms": got}), flush=True)
    node.destroy_node()
    rclpy.try_shutdown()


if __name__ == "__main__":
    main()
