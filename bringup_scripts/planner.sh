#!/usr/bin/env bash
# planner.sh [--ros-args -p name:=value ...]: start the planner node (wayvla_planner_node) in the foreground.
# Ctrl-C / SIGTERM stop it cleanly (exit 0); a bad parameter exits 2 naming it.
set -euo pipefail
exec "$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/ros2_run.sh" wayvla_planner_node planner "$@"
