# Source me (bash): `source ./env.sh` gives a shell where the nodes and interfaces work.
# Activates .venv (ROS 2 Jazzy from PyPI) and overlays the colcon install/ tree.
_mn_root="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
if [ ! -f "$_mn_root/install/local_setup.bash" ]; then
  echo "env.sh: run tools/setup.sh first (no install/ tree yet)" >&2
  return 1 2>/dev/null || exit 1
fi
# colcon's and venv's scripts read unset variables: relax `set -u` while sourcing them.
case $- in *u*) _mn_nounset=1; set +u ;; *) _mn_nounset= ;; esac
# shellcheck disable=SC1091
source "$_mn_root/.venv/bin/activate"
# The wheels' ament index lives in the venv; the overlay's packages come after it.
export AMENT_PREFIX_PATH="$_mn_root/.venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
# shellcheck disable=SC1091
source "$_mn_root/install/local_setup.bash"
[ -n "$_mn_nounset" ] && set -u
unset _mn_nounset
# Stay on this machine unless the user opts in to a multi-machine setup (docs/ARCHITECTURE.md).
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
# No ros2cli wheel exists: put the package's executables (what `ros2 run muscle_naf X` runs)
# on PATH, so `muscle_sim_node`, `naf_agent_node`, `muscle_naf_bringup` work as commands.
export PATH="$_mn_root/install/muscle_naf/lib/muscle_naf:$PATH"
export MUSCLE_NAF_ROOT="$_mn_root"
unset _mn_root
