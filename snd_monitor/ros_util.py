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


def run_node(make_node: Callable[[], Any], argv: list[str] | None = None, executor: str = "single") -> int:
    """Standard Jazzy-safe node main: init, build, spin until SIGINT/shutdown, clean up. Returns an exit code.

    ``make_node`` may raise ``ValueError`` for a bad parameter: it is printed as a clear startup error (exit 2).
    Jazzy (rclpy 7.1) has no ``with rclpy.init()``; we use init/try_shutdown explicitly.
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
