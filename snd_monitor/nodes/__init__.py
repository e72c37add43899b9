"""ROS 2 node shells (``class X(Node)``) around the core: the policy node and the monitor, and shared QoS/parameter helpers."""
