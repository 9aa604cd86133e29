# Source me from bash: `. ./env.sh` — activates the project's venv (ROS 2 Jazzy from PyPI, torch, the built
# gem_msgs and gem_ros) and puts the node and tools on PATH. `make setup` creates everything it points at.
_gem_root="$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")" && pwd)"
if [ ! -x "$_gem_root/.venv/bin/python" ]; then
  echo "env.sh: $_gem_root/.venv is missing; run 'make setup' first" >&2
  return 1 2>/dev/null || exit 1
fi
. "$_gem_root/.venv/bin/activate"
export AMENT_PREFIX_PATH="$_gem_root/.venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
case ":$PATH:" in *":$_gem_root/.venv/lib/gem_ros:"*) ;; *) export PATH="$_gem_root/.venv/lib/gem_ros:$PATH" ;; esac
# Keep DDS discovery on this machine unless the user asks for more.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
unset _gem_root
