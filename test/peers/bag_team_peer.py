"""Peer process for the bag/record/analyze tests: publishes a team's observations, and a disturbance.

    python bag_team_peer.py --agents agent_0,agent_1,agent_2 --steps 120 --rate 40 --obs-dim 4 \
        --subscribers 4 --wind-at 60

Publishes snd_msgs/Observation on /<id>/observation for steps 0..steps-1 (deterministic synthetic values,
float32-exact), and std_msgs/Float64 on /sim/disturbance: 0.0 at step 0, 2.0 from --wind-at on (latched).
Before the first step it waits until every observation topic has --subscribers subscribers, so nothing is lost
to discovery. Prints 'done <steps>' on stdout at the end.
"""

from __future__ import annotations

import argparse
import math
import sys
import time


def observation_values(agent_index: int, step: int, obs_dim: int) -> list[float]:
    """Deterministic observation of agent ``agent_index`` at ``step`` (smooth in step, distinct per agent)."""
    return [math.sin(0.05 * step + 0.7 * agent_index + 0.3 * k) * (1.0 + 0.1 * k) for k in range(obs_dim)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--agents", required=True)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--rate", type=float, default=40.0)
    ap.add_argument("--obs-dim", type=int, default=4)
    ap.add_argument("--subscribers", type=int, default=1)
    ap.add_argument("--wind-at", type=int, default=-1)
    ap.add_argument("--first-step", type=int, default=0)
    ap.add_argument("--timeout", type=float, default=60.0)
    args = ap.parse_args(argv)
    agents = args.agents.split(",")

    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from snd_msgs.msg import Observation
    from std_msgs.msg import Float64

    from snd_monitor.nodes.ros_util import float32_array, stream_qos

    rclpy.init()
    node = rclpy.create_node("bag_team_peer")
    try:
        pubs = {a: node.create_publisher(Observation, f"/{a}/observation", stream_qos()) for a in agents}
        wind_qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                              durability=DurabilityPolicy.TRANSIENT_LOCAL)
        wind = node.create_publisher(Float64, "/sim/disturbance", wind_qos)
        deadline = time.monotonic() + args.timeout
        while min(p.get_subscription_count() for p in pubs.values()) < args.subscribers:
            if time.monotonic() > deadline:
                counts = {a: p.get_subscription_count() for a, p in pubs.items()}
                print(f"timeout waiting for subscribers: {counts}", file=sys.stderr)
                return 1
            rclpy.spin_once(node, timeout_sec=0.05)
        time.sleep(0.5)  # let the subscribers' other endpoints (their publishers) match too
        period = 1.0 / args.rate
        next_t = time.monotonic()
        for k in range(args.steps):
            step = args.first_step + k
            if k == 0 or k == args.wind_at:
                wind.publish(Float64(data=2.0 if k == args.wind_at else 0.0))
            for i, a in enumerate(agents):
                msg = Observation()
                msg.header.stamp = node.get_clock().now().to_msg()
                msg.header.frame_id = "world"
                msg.agent_id = a
                msg.step = step
                msg.data = float32_array(observation_values(i, step, args.obs_dim))
                pubs[a].publish(msg)
            next_t += period
            while True:
                left = next_t - time.monotonic()
                if left <= 0:
                    break
                rclpy.spin_once(node, timeout_sec=min(left, 0.02))
        end = time.monotonic() + 0.5
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        print(f"done {args.steps}", flush=True)
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
