"""Start n policy nodes (one per robot namespace) and the SND monitor.

    ros2 launch snd_monitor team.launch.py n:=4 policy_dir:=/path/to/policies

Robot i runs ``policy_node`` in namespace /agent_<i> with ``policy:=<policy_dir>/agent_<i>.pt`` and the team
list agent_0..agent_<n-1>; the monitor watches the same agents. Parameters not given here come from
config/team.yaml (policy nodes) and config/monitor.yaml (monitor). Needs a ROS 2 install with launch and
launch_ros (not part of the PyPI wheels this repository is tested with).
"""

import os  # noqa: I001 - "launch" is the ROS package here, not this repo's launch/ folder

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def _nodes(context):
    n = int(LaunchConfiguration("n").perform(context))
    policy_dir = LaunchConfiguration("policy_dir").perform(context)
    action_mode = LaunchConfiguration("action_mode").perform(context)
    share = get_package_share_directory("snd_monitor")
    team_yaml = os.path.join(share, "config", "team.yaml")
    monitor_yaml = os.path.join(share, "config", "monitor.yaml")
    agents = [f"agent_{i}" for i in range(n)]
    actions = []
    for agent in agents:
        actions.append(Node(
            package="snd_monitor", executable="policy_node", name="policy_node", namespace=agent,
            output="screen",
            parameters=[team_yaml, {"agent_id": agent, "policy": os.path.join(policy_dir, f"{agent}.pt"),
                                    "team": agents, "action_mode": action_mode}],
        ))
    actions.append(Node(
        package="snd_monitor", executable="monitor", name="snd_monitor", output="screen",
        parameters=[monitor_yaml, {"agents": agents}],
    ))
    return actions


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("n", default_value="4", description="number of robots"),
        DeclareLaunchArgument("policy_dir", description="folder with agent_<i>.pt policy files"),
        DeclareLaunchArgument("action_mode", default_value="sample", description="sample or mean"),
        OpaqueFunction(function=_nodes),
    ])
