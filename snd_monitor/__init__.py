"""snd_monitor: System Neural Diversity (SND) for robot teams, live on ROS 2 and from rosbag2 recordings.

The metric core (:mod:`snd_monitor.diversity`) is pure numpy and imports nothing from ROS; the nodes
(``*_node`` modules) are thin rclpy shells around library objects.
"""

__version__ = "0.1.0"
