#!/usr/bin/env bash
# executor.sh [--ros-args -p name:=value ...]: start the executor node (wayvla_executor_node) in the foreground.
# Ctrl-C / SIGTERM stop it cleanly (exit 0); a bad parameter exits 2 naming it.
set -euo pipefail
exec "$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/ros2_run.sh" wayvla_executor_node executor "$@"
