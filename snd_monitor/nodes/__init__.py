"""ROS 2 node shells (``class X(Node)``) around the core: policy node, policy host, monitor; QoS and parameters."""
