"""Small rclpy-side helpers shared by the nodes and tools: message <-> plain data, QoS profiles, node main().

Everything here imports rclpy lazily or is rclpy-specific; the metric core never imports this module.
"""

from __future__ import annotations

import array
import sys
from collections.abc import Callable
from typing import Any

import numpy as np


def message_to_dict(msg: Any) -> Any:
    """Recursively turn a generated ROS message into plain Python data (dicts, lists, numbers, str, bytes).

    Arrays (``array.array`` / numpy) become lists; nested messages become dicts keyed by field name.
    """
    if hasattr(msg, "get_fields_and_field_types"):
        return {name: message_to_dict(getattr(msg, name)) for name in msg.get_fields_and_field_types()}
    if isinstance(msg, (list, tuple)):
        return [message_to_dict(m) for m in msg]
    if isinstance(msg, (array.array, np.ndarray)):
        return [v.item() if hasattr(v, "item") else v for v in msg]
    return msg


def float32_array(values: Any) -> array.array:
    """A ``float32[]`` field value from any array-like (fast path: rclpy stores float32[] as array('f'))."""
    return array.array("f", np.asarray(values, dtype=np.float32).tobytes())


def float64_array(values: Any) -> array.array:
    """A ``float64[]`` field value from any array-like."""
    return array.array("d", np.asarray(values, dtype=np.float64).tobytes())


def run_node(make_node: Callable[[], Any], argv: list[str] | None = None,
             executor: str | None = "single") -> int:
    """Standard Jazzy-safe node main: init, build, spin until SIGINT/shutdown, clean up. Returns an exit code.

    ``make_node`` may raise ``ValueError`` for a bad parameter: printed as a clear startup error (exit 2).
    Jazzy (rclpy 7.1) has no ``with rclpy.init()``; we use init/try_shutdown explicitly. ``executor`` is
    "single" or "events"; None takes the node's ``executor_kind`` attribute (a node parameter), else "single".
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    rclpy.init(args=argv if argv is not None else sys.argv)
    node = None
    try:
        try:
            node = make_node()
        except ValueError as err:
            print(f"startup error: {err}", file=sys.stderr)
            return 2
        if executor is None:
            executor = getattr(node, "executor_kind", "single")
        if executor == "events":
            from rclpy.experimental import EventsExecutor

            exe = EventsExecutor()
        else:
            exe = SingleThreadedExecutor()
        exe.add_node(node)
        try:
            exe.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        return 0
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if close is not None:
                close()
            node.destroy_node()
        rclpy.try_shutdown()


# ----------------------------------------------------------------------------------------------------------
# parameters and QoS shared by policy_node and monitor
# ----------------------------------------------------------------------------------------------------------

#: KEEP_LAST depth of the per-robot streams (observation, policy_evaluation): 50 messages = 1 s at 50 Hz, so
#: a subscriber that stalls (GC, CPU contention with 16 nodes on 2 cores) for up to a second loses nothing;
#: at 16 robots the monitor holds at most 16 x 50 PolicyEvaluation messages (16 entries each) in DDS queues.
STREAM_DEPTH = 50
#: Depth of /snd, /snd/value, /snd/distance_matrix, action and /diagnostics (latest values matter; 10 absorbs
#: a short stall of a plotting tool without back-pressure on the monitor).
REPORT_DEPTH = 10


def stream_qos(depth: int = STREAM_DEPTH):
    """RELIABLE, KEEP_LAST ``depth``, VOLATILE: per-robot observation / policy_evaluation / action streams."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def latched_qos():
    """RELIABLE, KEEP_LAST 1, TRANSIENT_LOCAL: the latest value for late subscribers (/snd/latest)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def declare_typed_parameters(node: Any, specs: list[tuple[str, Any, str, str]]) -> dict[str, Any]:
    """Declare parameters with explicit types and defaults; returns ``{name: value}``.

    ``specs``: ``(name, default, type, description)`` with type one of bool, int, double, string,
    string_array, double_array. An override of the wrong type (``-p evaluate_every:=abc``) raises ValueError
    naming the parameter, so the node constructor fails with a clear startup error. Empty arrays are
    declared by type (rclpy would otherwise infer BYTE_ARRAY) and read back as ``[]``.
    """
    from rcl_interfaces.msg import ParameterDescriptor
    from rclpy.exceptions import ParameterException
    from rclpy.parameter import Parameter

    types = {"bool": Parameter.Type.BOOL, "int": Parameter.Type.INTEGER, "double": Parameter.Type.DOUBLE,
             "string": Parameter.Type.STRING, "string_array": Parameter.Type.STRING_ARRAY,
             "double_array": Parameter.Type.DOUBLE_ARRAY}
    values: dict[str, Any] = {}
    for name, default, type_name, description in specs:
        ptype = types[type_name]
        descriptor = ParameterDescriptor(description=f"{description} ({type_name}, default {default!r})",
                                         type=ptype.value)
        try:
            if isinstance(default, list) and not default:
                param = node.declare_parameter(name, ptype, descriptor)
            else:
                param = node.declare_parameter(name, default, descriptor)
        except ParameterException as err:
            raise ValueError(f"parameter {name!r} must be {type_name}: {err}") from err
        value = param.value
        if value is None:
            value = default
        if type_name.endswith("_array"):
            value = list(value)
        values[name] = value
    return values


def lazy_node_factory(make_class: Callable[[], type], doc: str) -> Callable[..., Any]:
    """A function that builds a node of the class ``make_class()`` returns, creating that class on first use, so
    importing a node module needs no rclpy (the class body subclasses rclpy.node.Node).

    Keyword arguments go to rclpy.node.Node (namespace, parameter_overrides, context, ...)."""
    made: list[type] = []

    def factory(**kwargs: Any) -> Any:
        if not made:
            made.append(make_class())
        return made[0](**kwargs)

    factory.__doc__ = doc
    return factory


def publish_diagnostics(node: Any, publisher: Any, statuses: list) -> None:
    """Publish ``statuses`` (diagnostic_msgs/DiagnosticStatus) as one DiagnosticArray stamped with the node's clock."""
    from diagnostic_msgs.msg import DiagnosticArray

    arr = DiagnosticArray(status=statuses)
    arr.header.stamp = node.get_clock().now().to_msg()
    publisher.publish(arr)


def package_executable(name: str) -> str:
    """Path of an installed snd_monitor executable, found the way `ros2 run` finds it (ament index prefix +
    lib/snd_monitor/)."""
    from pathlib import Path

    from ament_index_python.packages import get_package_prefix

    return str(Path(get_package_prefix("snd_monitor")) / "lib" / "snd_monitor" / name)
