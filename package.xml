<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>snd_monitor</name>
  <version>0.1.0</version>
  <description>
    Live and offline System Neural Diversity (SND, Bettini, Shankar and Prorok, JMLR) of robot teams:
    per-robot policy nodes, an SND monitor, a pymunk simulation bridge of the paper's tasks, and rosbag2 analysis.
  </description>
  <maintainer email="snd-monitor@robotics-lab.org">snd_monitor developers</maintainer>
  <license>MIT</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>snd_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <!-- Not in rosdep's base keys on every platform; installed from PyPI by requirements.txt. -->
  <exec_depend>python3-torch</exec_depend>
  <exec_depend>python3-pymunk</exec_depend>
  <exec_depend>python3-gymnasium</exec_depend>
  <exec_depend>python3-pettingzoo</exec_depend>
  <exec_depend>python3-rosbags</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <test_depend>python3-pytest</test_depend>
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
