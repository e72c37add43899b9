# Source me (bash):  . scripts/env.sh
# Activates .venv (ROS 2 Jazzy wheels), exports what the wheels need and sources the colcon overlay.
# Discovery stays on loopback unless the caller already chose: set ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET
# (or anything else) before sourcing to talk to real robots on the network.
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
# There is no `ros2 run` in the wheel set: put the package's executables (policy_node, monitor, sim_bridge,
# record, analyze, demo, reproduce) on PATH. They stay where `ros2 run snd_monitor <exe>` looks for them.
case ":$PATH:" in *":$_snd_root/install/snd_monitor/lib/snd_monitor:"*) ;;
  *) [ -d "$_snd_root/install/snd_monitor/lib/snd_monitor" ] && export PATH="$_snd_root/install/snd_monitor/lib/snd_monitor:$PATH";;
esac
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export SND_MONITOR_ROOT="$_snd_root"
unset _snd_root
