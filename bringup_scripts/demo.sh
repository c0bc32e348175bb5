#!/usr/bin/env bash
# make demo: bring up sim bridge, planner and executor, show that they see each other
# on the ROS graph, and stop them cleanly.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
. "$root/bringup_scripts/env.sh"
run_dir="$root/runs/demo_$(date +%Y%m%d_%H%M%S)"
mkdir -p "$run_dir"
echo "demo: ROS_DOMAIN_ID=$ROS_DOMAIN_ID, logs in ${run_dir#"$root"/}"
pids=()
cleanup() {
  for pid in "${pids[@]}"; do kill -INT "$pid" 2>/dev/null || true; done
  for pid in "${pids[@]}"; do wait "$pid" 2>/dev/null || true; done
}
trap cleanup EXIT
for spec in "wayvla_sim_bridge sim_bridge" "wayvla_planner_node planner" "wayvla_executor_node executor"; do
  set -- $spec
  "$root/bringup_scripts/ros2_run.sh" "$1" "$2" > "$run_dir/$2.log" 2>&1 &
  pids+=($!)
done
python "$root/bringup_scripts/graph_check.py" sim_bridge planner executor
