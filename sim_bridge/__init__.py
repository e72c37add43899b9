"""sim_bridge: the SND paper's robot teams in pymunk, as PettingZoo environments and a ROS 2 bridge node."""
