# Source this file (bash or zsh): the wayvla workspace environment.
#   . bringup_scripts/env.sh
# Activates .venv (the ROS 2 Jazzy prefix), overlays install/, loads the stack's DDS profile (UDP on
# this host only) and picks a ROS_DOMAIN_ID for this run unless one is set.
_wayvla_root="$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")/.." && pwd)"
if [ ! -x "$_wayvla_root/.venv/bin/python" ] || [ ! -f "$_wayvla_root/install/local_setup.sh" ]; then
  echo "wayvla env.sh: the workspace is not set up; run 'make setup' first" >&2
  return 1 2>/dev/null || exit 1
fi
export VIRTUAL_ENV="$_wayvla_root/.venv"
case ":$PATH:" in *":$VIRTUAL_ENV/bin:"*) ;; *) export PATH="$VIRTUAL_ENV/bin:$PATH" ;; esac
export AMENT_PREFIX_PATH="${AMENT_PREFIX_PATH:+$AMENT_PREFIX_PATH:}$VIRTUAL_ENV"
export CMAKE_PREFIX_PATH="${CMAKE_PREFIX_PATH:+$CMAKE_PREFIX_PATH:}$VIRTUAL_ENV"
# colcon's local_setup.sh reads unset variables: source it with nounset off.
case $- in *u*) _wayvla_nounset=1; set +u ;; *) _wayvla_nounset= ;; esac
COLCON_CURRENT_PREFIX="$_wayvla_root/install" . "$_wayvla_root/install/local_setup.sh"
[ -n "$_wayvla_nounset" ] && set -u
unset _wayvla_nounset
# Command-line tools that ament_python installs beside the node executables.
for _wayvla_pkg in wayvla_telemetry; do
  case ":$PATH:" in *":$_wayvla_root/install/$_wayvla_pkg/lib/$_wayvla_pkg:"*) ;;
    *) export PATH="$_wayvla_root/install/$_wayvla_pkg/lib/$_wayvla_pkg:$PATH" ;; esac
done
unset _wayvla_pkg
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
# The DDS transport, chosen on purpose: bringup_scripts/fastdds_profile.xml (UDPv4 on the loopback interface only,
# no shared memory, no data sharing, discovery on this host), so a stopped or stalled peer never blocks a
# publisher (tests/bringup/test_peer_stall.py). rmw_fastrtps adds shared memory to every participant whatever the
# profile says under ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST; SYSTEM_DEFAULT leaves the profile as it is, and the
# profile keeps discovery on localhost itself.
export FASTRTPS_DEFAULT_PROFILES_FILE="$_wayvla_root/bringup_scripts/fastdds_profile.xml"
export FASTDDS_DEFAULT_PROFILES_FILE="$FASTRTPS_DEFAULT_PROFILES_FILE"
export ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT
unset FASTDDS_BUILTIN_TRANSPORTS
# A per-run domain so concurrent runs on one machine do not see each other.
export ROS_DOMAIN_ID="${ROS_DOMAIN_ID:-$(( ( $$ % 90 ) + 10 ))}"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
export PYTHONUNBUFFERED=1
export WAYVLA_ROOT="$_wayvla_root"
unset _wayvla_root
