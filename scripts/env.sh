# Source me (bash):  . scripts/env.sh
# Activates .venv (ROS 2 Jazzy wheels), exports what the wheels need and sources the colcon overlay.
# Discovery stays on loopback unless the caller already chose: set ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET
# (or anything else) before sourcing to talk to real robots on the network. FASTRTPS_DEFAULT_PROFILES_FILE gets
# the package's robot-team profile (config/fastdds_robot_team.xml) unless the caller set it.
_snd_root="$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")/.." && pwd)"
if [ ! -x "$_snd_root/.venv/bin/python" ]; then
  echo "snd_monitor: no .venv yet; run 'make test' or 'make demo' once (they bootstrap)" >&2
  return 1 2>/dev/null || exit 1
fi
# shellcheck disable=SC1091
. "$_snd_root/.venv/bin/activate"
case ":${AMENT_PREFIX_PATH:-}:" in *":$VIRTUAL_ENV:"*) ;; *) export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}";; esac
case ":${CMAKE_PREFIX_PATH:-}:" in *":$VIRTUAL_ENV:"*) ;; *) export CMAKE_PREFIX_PATH="$VIRTUAL_ENV${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}";; esac
if [ -f "$_snd_root/install/setup.bash" ]; then
  # shellcheck disable=SC1091
  . "$_snd_root/install/setup.bash"
fi
# There is no `ros2 run` in the wheel set: put the package's executables (setup.py EXECUTABLES: policy_node,
# policy_host, monitor, sim_bridge, record, analyze, train, evaluate, ...) on PATH, where `ros2 run` looks.
case ":$PATH:" in *":$_snd_root/install/snd_monitor/lib/snd_monitor:"*) ;;
  *) [ -d "$_snd_root/install/snd_monitor/lib/snd_monitor" ] && export PATH="$_snd_root/install/snd_monitor/lib/snd_monitor:$PATH";;
esac
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
# Fast DDS reliability timing for robot teams on lossy links (20 ms heartbeats, immediate NACK/heartbeat answers;
# see the comments in the file). A profile file the user chose (set, even empty) is kept.
if [ -z "${FASTRTPS_DEFAULT_PROFILES_FILE+set}" ]; then
  if [ -f "$_snd_root/install/snd_monitor/share/snd_monitor/config/fastdds_robot_team.xml" ]; then
    export FASTRTPS_DEFAULT_PROFILES_FILE="$_snd_root/install/snd_monitor/share/snd_monitor/config/fastdds_robot_team.xml"
  elif [ -f "$_snd_root/config/fastdds_robot_team.xml" ]; then
    export FASTRTPS_DEFAULT_PROFILES_FILE="$_snd_root/config/fastdds_robot_team.xml"
  fi
fi
export SND_MONITOR_ROOT="$_snd_root"
unset _snd_root
