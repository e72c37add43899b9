"""sim_bridge: the SND paper's robot teams in pymunk, as PettingZoo environments and a ROS 2 bridge node.

Pure-Python API (no ROS): ``make_env(name, **kwargs)`` returns a PettingZoo ParallelEnv; ``SCENARIOS`` maps
the scenario names ("navigation", "joint_passage_size", "joint_passage", "wind_flocking", "rowing") to their
classes; ``sim_bridge.policies`` holds the hand-written reference policies (TorchScript-exportable) and
``evaluate_success``. See docs/scenarios.md for observation/action layouts and physics choices.
"""

from .env import SCENARIOS, SimParallelEnv, make_env

__all__ = ["SCENARIOS", "SimParallelEnv", "make_env"]
