"""ros_util.decode_policy_evaluation (the monitor's raw-subscription decoder) agrees with rclpy's deserializer."""

from __future__ import annotations

import numpy as np
import pytest
from ros_helpers import require_workspace

pytestmark = pytest.mark.ros


def make(agent_id, entries, frame_id=""):
    from snd_msgs.msg import ActionDistribution, PolicyEvaluation

    from snd_monitor.ros_util import float32_array

    msg = PolicyEvaluation(agent_id=agent_id)
    msg.header.frame_id = frame_id
    msg.header.stamp.sec = 12345
    msg.distributions = [ActionDistribution(observed_agent_id=o, observation_step=s, mean=float32_array(m),
                                            std=float32_array(d)) for o, s, m, d in entries]
    return msg


@pytest.mark.parametrize("frame_id,ids", [("", ["a", "bb", "ccc"]), ("map", ["agent_0", "x", "agent_12"]),
                                          ("odom_frame", ["q"])])
def test_uniform_batches_decode_exactly(frame_id, ids):
    require_workspace()
    from rclpy.serialization import serialize_message

    from snd_monitor.ros_util import decode_policy_evaluation

    rng = np.random.default_rng(len(ids))
    entries = [(o, int(rng.integers(0, 2**40)), rng.normal(size=3), rng.uniform(size=3)) for o in ids]
    batch = decode_policy_evaluation(serialize_message(make("robot_7", entries, frame_id)))
    assert batch.agent_id == "robot_7" and batch.observed == ids and batch.steps == [e[1] for e in entries]
    assert batch.mean.shape == (len(ids), 3) and batch.mean.dtype == np.float32
    np.testing.assert_array_equal(batch.mean, np.array([e[2] for e in entries], np.float32))
    np.testing.assert_array_equal(batch.std, np.array([e[3] for e in entries], np.float32))


def test_ragged_empty_and_broken_payloads():
    require_workspace()
    from rclpy.serialization import serialize_message

    from snd_monitor.ros_util import decode_policy_evaluation

    entries = [("a", 1, [1.0, 2.0], [0.5, 0.5]), ("b", 2, [1.0, 2.0, 3.0], [0.1]), ("c", 3, [], [])]
    raw = serialize_message(make("r", entries))
    batch = decode_policy_evaluation(raw)
    assert batch.mean is None and len(batch.ragged) == 3
    for (_o, _s, m, d), (bm, bd) in zip(entries, batch.ragged, strict=True):
        np.testing.assert_array_equal(bm, np.array(m, np.float32))
        np.testing.assert_array_equal(bd, np.array(d, np.float32))
    empty = decode_policy_evaluation(serialize_message(make("r", [])))
    assert empty.observed == [] and empty.steps == []
    with pytest.raises(ValueError):
        decode_policy_evaluation(raw[: len(raw) // 2])
    with pytest.raises(ValueError):
        decode_policy_evaluation(b"\x00\x00" + raw[2:])  # big-endian flag
