"""A whole team on a real ROS 2 install: the sim_bridge (optional), n policy nodes, the SND monitor and a recorder.

    ros2 launch snd_monitor team.launch.py n:=4 policy_dir:=/path/to/policies
    ros2 launch snd_monitor team.launch.py n:=4 policy_dir:=/tmp/pol sim:=true record:=true bag:=/tmp/run1

Robot i runs ``policy_node`` in namespace /agent_<i> with ``policy:=<policy_dir>/agent_<i>.pt`` and the team
list agent_0..agent_<n-1>; the monitor watches the same agents. With ``sim:=true`` the pymunk ``sim_bridge``
stands in for the robots (config/sim_bridge.yaml: the navigation team of `demo`); with ``record:=true``
``ros2 bag record`` writes the topics `analyze` needs to ``bag``. Export reference policies for the sim with
``python -c "from sim_bridge.policies import export_reference_policies as e; e('navigation', 'heterogeneous',
'/tmp/pol', n_agents=4)"``. Parameters not given here come from config/team.yaml (policy nodes),
config/monitor.yaml (monitor) and config/sim_bridge.yaml. Needs launch and launch_ros (not part of the PyPI
wheels this repository is tested with; `demo` does the same without them).
"""

import os  # noqa: I001 - "launch" is the ROS package here, not this repo's launch/ folder

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node


def _nodes(context):
    arg = lambda name: LaunchConfiguration(name).perform(context)  # noqa: E731
    n = int(arg("n"))
    share = get_package_share_directory("snd_monitor")
    config = lambda name: os.path.join(share, "config", name)  # noqa: E731
    agents = [f"agent_{i}" for i in range(n)]
    actions = []
    for agent in agents:
        actions.append(Node(
            package="snd_monitor", executable="policy_node", name="policy_node", namespace=agent,
            output="screen",
            parameters=[config("team.yaml"), {"agent_id": agent, "policy": os.path.join(arg("policy_dir"),
                                                                                      f"{agent}.pt"),
                                              "team": agents, "action_mode": arg("action_mode")}],
        ))
    actions.append(Node(
        package="snd_monitor", executable="monitor", name="snd_monitor", output="screen",
        parameters=[config("monitor.yaml"), {"agents": agents}],
    ))
    if arg("sim").lower() == "true":
        actions.append(Node(package="snd_monitor", executable="sim_bridge", name="sim_bridge", output="screen",
                            parameters=[config("sim_bridge.yaml")]))
    if arg("record").lower() == "true":
        topics = ["/snd", "/diagnostics", "/sim/disturbance", "/sim/events", "/sim/episode", "/sim/reward"]
        topics += [f"/{a}/{t}" for a in agents for t in ("observation", "action", "policy_evaluation")]
        actions.append(ExecuteProcess(cmd=["ros2", "bag", "record", "-s", "mcap", "-o", arg("bag"), *topics],
                                      output="screen"))
    return actions


def generate_launch_description():
    return LaunchDescription([
        DeclareLaunchArgument("n", default_value="4", description="number of robots"),
        DeclareLaunchArgument("policy_dir", description="folder with agent_<i>.pt policy files"),
        DeclareLaunchArgument("action_mode", default_value="sample", description="sample or mean"),
        DeclareLaunchArgument("sim", default_value="false", description="start the pymunk sim_bridge"),
        DeclareLaunchArgument("record", default_value="false", description="record a rosbag2 (mcap)"),
        DeclareLaunchArgument("bag", default_value="snd_run", description="bag directory for record:=true"),
        OpaqueFunction(function=_nodes),
    ])
