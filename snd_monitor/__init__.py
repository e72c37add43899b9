"""snd_monitor: System Neural Diversity (SND) for robot teams, live on ROS 2 and from rosbag2 recordings.

Layout by concern, in the order data flows (observation -> policy -> distributions -> samples -> window -> report):

- :mod:`snd_monitor.core`: the pure pipeline (policy loading, sample assembly, metrics and window); no ROS import.
- :mod:`snd_monitor.io`: CDR decoding, rosbag2 reading/writing, the recorder.
- :mod:`snd_monitor.nodes`: the ROS 2 node shells (policy node, monitor) and QoS/parameter helpers.
- :mod:`snd_monitor.tools`: command-line tools (analyze, demo, reproduce, plots).

``snd_monitor.diversity``, ``.sampling``, ``.policy`` and ``.analyze`` stay importable as aliases of their new homes.
"""

__version__ = "0.1.0"
