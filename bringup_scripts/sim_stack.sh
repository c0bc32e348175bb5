#!/usr/bin/env bash
# sim_stack.sh: the whole stack in simulation — sim bridge, planner and executor (three processes, or
# planner + executor co-located in one), a task reset (which sets the instruction), until Ctrl-C.
#
#   bringup_scripts/sim_stack.sh [--colocated] [--task NAME] [--seed N] [--mode wait|overlap|plan]
#       [--duration SECONDS] [--record DIR] [--logs DIR]
#       [--sim-param k:=v]... [--planner-param k:=v]... [--executor-param k:=v]...
#
# --duration stops the stack after that many seconds (default: run until Ctrl-C / SIGTERM).
# --record DIR records every topic with bringup_scripts/record.sh (telemetry) into DIR.
# Every process gets SIGINT on exit and is waited for; logs go to --logs (default runs/stack_<time>/).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
. "$root/bringup_scripts/env.sh"
colocated=0 task=pepper_banana seed=0 mode="" duration="" record="" logs=""
sim_args=() planner_args=() executor_args=()
usage() { sed -n '2,13p' "$0" | sed 's/^# \{0,1\}//'; }
while [ $# -gt 0 ]; do
  case "$1" in
    --colocated) colocated=1 ;;
    --task) task="$2"; shift ;;
    --seed) seed="$2"; shift ;;
    --mode) mode="$2"; shift ;;
    --duration) duration="$2"; shift ;;
    --record) record="$2"; shift ;;
    --logs) logs="$2"; shift ;;
    --sim-param) sim_args+=(-p "$2"); shift ;;
    --planner-param) planner_args+=(-p "$2"); shift ;;
    --executor-param) executor_args+=(-p "$2"); shift ;;
    -h|--help) usage; exit 0 ;;
    *) echo "sim_stack.sh: unknown argument '$1'" >&2; usage >&2; exit 2 ;;
  esac
  shift
done
[ -n "$mode" ] && executor_args+=(-p "replan_mode:=$mode")
sim_args+=(-p "task:=$task" -p "seed:=$seed")
logs="${logs:-$root/runs/stack_$(date +%Y%m%d_%H%M%S)}"
mkdir -p "$logs"
echo "sim_stack: ROS_DOMAIN_ID=$ROS_DOMAIN_ID, task $task seed $seed, $([ $colocated = 1 ] && echo co-located || echo separate) planner/executor, logs in $logs"

pids=()
sleeper=""
stopping=0
cleanup() {
  [ $stopping = 1 ] && return
  stopping=1
  [ -n "${sleeper:-}" ] && kill "$sleeper" 2>/dev/null
  for ((i=${#pids[@]}-1; i>=0; i--)); do kill -INT "${pids[$i]}" 2>/dev/null || true; done
  for pid in "${pids[@]}"; do
    for _ in $(seq 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
    kill -KILL "$pid" 2>/dev/null || true
    wait "$pid" 2>/dev/null || true
  done
  echo "sim_stack: stopped"
}
trap cleanup EXIT
trap 'exit 0' INT TERM
start() {  # start NAME PACKAGE EXECUTABLE ARGS...
  local name="$1"; shift
  "$root/bringup_scripts/ros2_run.sh" "$@" > "$logs/$name.log" 2>&1 &
  pids+=($!)
}
start sim_bridge wayvla_sim_bridge sim_bridge --ros-args "${sim_args[@]}"
if [ -n "$record" ]; then
  if [ -x "$root/bringup_scripts/record.sh" ]; then
    "$root/bringup_scripts/record.sh" "$record" > "$logs/record.log" 2>&1 &
    pids+=($!)
  else
    echo "sim_stack: --record needs bringup_scripts/record.sh (telemetry); not recording" >&2
  fi
fi
if [ $colocated = 1 ]; then
  start colocated wayvla_bringup colocated --ros-args "${planner_args[@]}" "${executor_args[@]}"
else
  start planner wayvla_planner_node planner --ros-args "${planner_args[@]}"
  start executor wayvla_executor_node executor --ros-args "${executor_args[@]}"
fi
python "$root/bringup_scripts/reset_task.py" "$task" "$seed" || { echo "sim_stack: task reset failed; see $logs" >&2; exit 1; }
echo "sim_stack: running$([ -n "$duration" ] && echo " for $duration s" || echo "; Ctrl-C stops everything")"
if [ -n "$duration" ]; then
  sleep "$duration" & sleeper=$!; wait $sleeper || true
else
  while :; do
    for pid in "${pids[@]}"; do
      kill -0 "$pid" 2>/dev/null || { echo "sim_stack: a process exited (pid $pid); stopping; see $logs" >&2; exit 1; }
    done
    sleep 1 & sleeper=$!; wait $sleeper || true
  done
fi
