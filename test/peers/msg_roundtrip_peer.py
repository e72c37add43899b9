"""Peer process for test_messages.py.

`pub` publishes one message of every snd_msgs type (latched), `sub` receives them and prints each as JSON on one line.
Values are float32-exact so a field-by-field comparison is exact.
"""

from __future__ import annotations

import json
import sys
import time

TOPICS = {
    "Observation": "/rt/observation",
    "Action": "/rt/action",
    "ActionDistribution": "/rt/action_distribution",
    "PolicyEvaluation": "/rt/policy_evaluation",
    "SystemDiversity": "/rt/system_diversity",
}


def sample_messages() -> dict:
    """One filled message per type, every field non-default."""
    from snd_msgs.msg import Action, ActionDistribution, Observation, PolicyEvaluation, SystemDiversity
    from std_msgs.msg import Header

    def header(frame: str) -> Header:
        h = Header(frame_id=frame)
        h.stamp.sec, h.stamp.nanosec = 1_700_000_000, 123_456_789
        return h

    dist = ActionDistribution(observed_agent_id="agent_2", observation_step=2**40 + 3,
                              mean=[0.5, -1.25, 3.0], std=[0.0, 0.125, 2.5])
    return {
        "Observation": Observation(header=header("world"), agent_id="agent_0", step=2**63 + 11,
                                   data=[1.5, -2.0, 0.25, 1e-3]),
        "Action": Action(header=header("base"), agent_id="agent_1", step=77, data=[-0.5, 0.75]),
        "ActionDistribution": dist,
        "PolicyEvaluation": PolicyEvaluation(
            header=header("p"), agent_id="agent_3",
            distributions=[dist, ActionDistribution(observed_agent_id="agent_0", observation_step=5,
                                                    mean=[1.0], std=[0.5])]),
        "SystemDiversity": SystemDiversity(
            header=header("snd"), first_step=10, last_step=109, snd=1.3333333333333333, hse=2.0000001,
            metric="wasserstein", hse_clustering="single", agent_ids=["a", "b"],
            distance_matrix=[0.0, 1.3333333333333333, 1.3333333333333333, 0.0], contributions=[0.5, 0.5],
            samples=400, window_steps=100),
    }


def main(mode: str) -> int:
    import rclpy
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from snd_monitor.nodes.ros_util import message_to_dict

    qos = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    rclpy.init()
    node = rclpy.create_node(f"roundtrip_{mode}")
    msgs = sample_messages()
    try:
        if mode == "pub":
            pubs = {k: node.create_publisher(type(m), TOPICS[k], qos) for k, m in msgs.items()}
            for k, m in msgs.items():
                pubs[k].publish(m)
            print("published", flush=True)
            while rclpy.ok():
                rclpy.spin_once(node, timeout_sec=0.1)
        else:
            got: dict = {}
            for k, m in msgs.items():
                node.create_subscription(type(m), TOPICS[k], lambda msg, k=k: got.setdefault(k, msg), qos)
            deadline = time.monotonic() + 30
            while len(got) < len(msgs) and time.monotonic() < deadline:
                rclpy.spin_once(node, timeout_sec=0.1)
            for k, m in got.items():
                print(json.dumps({"type": k, "msg": message_to_dict(m)}), flush=True)
            return 0 if len(got) == len(msgs) else 1
    except KeyboardInterrupt:
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
