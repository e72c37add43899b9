"""launch/team.launch.py compiles; config/*.yaml are valid parameter files for the nodes they name."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import yaml
from ros_helpers import require_workspace

REPO = Path(__file__).resolve().parents[1]


def test_launch_file_compiles_and_starts_policy_nodes_and_the_monitor():
    source = (REPO / "launch" / "team.launch.py").read_text()
    tree = ast.parse(compile(source, "team.launch.py", "exec", ast.PyCF_ONLY_AST))
    names = {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)} | {
        n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef)}
    assert "generate_launch_description" in names
    executables = {n.value.value for n in ast.walk(tree) if isinstance(n, ast.keyword) and n.arg == "executable"
                   and isinstance(n.value, ast.Constant)}
    assert executables == {"policy_node", "monitor", "sim_bridge"}


@pytest.mark.ros
@pytest.mark.parametrize("yaml_name,factory", [("monitor.yaml", "monitor"), ("team.yaml", "policy")])
def test_config_files_set_declared_parameters(tmp_path, yaml_name, factory):
    require_workspace()
    import rclpy
    from rclpy.parameter import Parameter

    from snd_monitor.nodes.monitor_node import MonitorNode
    from snd_monitor.nodes.policy_node import PolicyNode

    path = REPO / "config" / yaml_name
    values = yaml.safe_load(path.read_text())["/**"]["ros__parameters"]
    context = rclpy.Context()
    rclpy.init(args=["--ros-args", "--params-file", str(path)], context=context)
    try:
        if factory == "monitor":
            node = MonitorNode(context=context)
        else:
            import sys

            sys.path.insert(0, str(Path(__file__).parent / "peers"))
            import affine_policies as ap

            policy = ap.write_policy(tmp_path / "p.pt", seed=0)
            node = PolicyNode(context=context, namespace="/cfg_agent",
                              parameter_overrides=[Parameter("policy", value=str(policy))])
        for key, value in values.items():
            assert node.has_parameter(key), f"{yaml_name}: {key} is not a parameter of the node"
            assert node.get_parameter(key).value == value, key
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
