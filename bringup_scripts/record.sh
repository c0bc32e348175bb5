#!/usr/bin/env bash
# record.sh [OUTDIR] [recorder --ros-args ...]
# Records the running stack's topics (everything on the graph but /parameter_events, including topics
# that appear later) into OUTDIR/<YYYYmmdd-HHMMSS>/ (default OUTDIR: bags/). Stop with Ctrl-C or
# SIGTERM: the recorder drains its queue and closes the bag, which is then readable by any rosbags
# reader and by `wayvla-telemetry report`.
# Extra arguments go to the recorder, e.g.:  record.sh bags --ros-args -p split_duration_s:=60.0
set -euo pipefail
here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
if [ -z "${WAYVLA_ROOT:-}" ]; then
  . "$here/env.sh"
fi
outdir="bags"
if [ $# -gt 0 ] && [ "$1" != "--ros-args" ]; then
  outdir="$1"
  shift
fi
mkdir -p "$outdir" || { echo "record.sh: cannot create output directory '$outdir'" >&2; exit 1; }
bag="$outdir/$(date +%Y%m%d-%H%M%S)"
if [ -e "$bag" ]; then
  bag="$bag-$$"
fi
echo "record.sh: recording to $bag (ROS_DOMAIN_ID=${ROS_DOMAIN_ID}); stop with Ctrl-C"
if [ $# -gt 0 ] && [ "$1" = "--ros-args" ]; then
  shift
fi
exec "$here/ros2_run.sh" wayvla_telemetry recorder --ros-args -p "output:=$bag" \
  -p "exclude:=['/parameter_events']" "$@"
