#!/usr/bin/env bash
# sim_bridge.sh [--ros-args -p name:=value ...]: start the sim_bridge node (wayvla_sim_bridge) in the foreground.
# Ctrl-C / SIGTERM stop it cleanly (exit 0); a bad parameter exits 2 naming it.
set -euo pipefail
exec "$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/ros2_run.sh" wayvla_sim_bridge sim_bridge "$@"
