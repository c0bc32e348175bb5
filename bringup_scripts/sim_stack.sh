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
# On exit (Ctrl-C, SIGTERM, to the script or its process group, once or twice) every process gets SIGINT and
# is waited for, the recorder last: the script returns once the bag is closed. Logs go to --logs (default
# runs/stack_<time>/).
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

pids=() names=()
recorder=""
sleeper="" timer=""
stopping=0
# wait_for PID NAME SECONDS: wait for it to exit (SIGKILL after SECONDS, said aloud)
wait_for() {
  local waited=0
  while kill -0 "$1" 2>/dev/null; do
    if [ "$waited" -ge $(( $3 * 10 )) ]; then
      echo "sim_stack: $2 (pid $1) did not stop within $3 s; killing it" >&2
      kill -KILL "$1" 2>/dev/null
      break
    fi
    sleep 0.1
    waited=$(( waited + 1 ))
  done
  wait "$1" 2>/dev/null
}
# descendants PID...: every process below them (a node's helper processes, e.g. the executor's expert worker)
descendants() {
  local p kids
  for p in "$@"; do
    kids=$(ps -o pid= --ppid "$p" 2>/dev/null | tr -d ' ' | tr '\n' ' ')
    [ -n "${kids// /}" ] && { echo "$kids"; descendants $kids; }
  done
}
# pid:start-time of a process (a pid the kernel has reused since is not that process)
ident() { local st; st=$(sed 's/.*) //' "/proc/$1/stat" 2>/dev/null | cut -d' ' -f20) && [ -n "$st" ] && echo "$1:$st"; }
same() { [ "$(sed 's/.*) //' "/proc/${1%%:*}/stat" 2>/dev/null | cut -d' ' -f20)" = "${1##*:}" ]; }
# remember: add the processes below the nodes now; run while the stack runs, because a node killed by a signal to
# the whole group leaves its helpers (the expert worker, multiprocessing's resource tracker) to init, off the tree
known=""
remember() {
  local p i
  for p in $(descendants "${pids[@]}" $recorder); do
    i=$(ident "$p") || continue
    case " $known " in *" $i "*) ;; *) known="$known $i" ;; esac
  done
}
# Returns only once every process it started has exited and the bag is closed, whichever signal came (to this
# script or to its whole process group, as Ctrl-C in a terminal or `timeout` sends) and however often: the nodes
# are stopped first (the executor first: the sim holds its last command), then the recorder, so the bag holds
# everything they said and is closed before the script exits. A signal during the stop only says so.
cleanup() {
  set +e
  trap 'echo "sim_stack: still stopping (waiting for every process and the bag to close)" >&2' INT TERM
  [ $stopping = 1 ] && return
  stopping=1
  [ -n "$sleeper" ] && kill "$sleeper" 2>/dev/null
  [ -n "$timer" ] && kill "$timer" 2>/dev/null
  local i p left waited=0
  remember
  for ((i=${#pids[@]}-1; i>=0; i--)); do kill -INT "${pids[$i]}" 2>/dev/null; done
  for ((i=${#pids[@]}-1; i>=0; i--)); do wait_for "${pids[$i]}" "${names[$i]}" 10; done
  # the recorder drains its queue and closes the bag: that can take a while for a long run on a loaded machine
  if [ -n "$recorder" ]; then
    kill -INT "$recorder" 2>/dev/null
    wait_for "$recorder" recorder 120
  fi
  while :; do  # and the processes the nodes started (each node stops its own; this waits for them)
    left=""
    for p in $known; do same "$p" && left="$left ${p%%:*}"; done
    [ -z "$left" ] && break
    if [ "$waited" -ge 100 ]; then
      echo "sim_stack: processes of the nodes still running after 10 s:$left; killing them" >&2
      kill -KILL $left 2>/dev/null
      break
    fi
    sleep 0.1
    waited=$(( waited + 1 ))
  done
  echo "sim_stack: stopped"
}
trap cleanup EXIT
trap 'exit 0' INT TERM
start() {  # start NAME PACKAGE EXECUTABLE ARGS...
  local name="$1"; shift
  "$root/bringup_scripts/ros2_run.sh" "$@" > "$logs/$name.log" 2>&1 &
  pids+=($!) names+=("$name")
}
start sim_bridge wayvla_sim_bridge sim_bridge --ros-args "${sim_args[@]}"
if [ -n "$record" ]; then
  if [ -x "$root/bringup_scripts/record.sh" ]; then
    "$root/bringup_scripts/record.sh" "$record" > "$logs/record.log" 2>&1 &
    recorder=$!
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
watch=(); for i in "${!pids[@]}"; do watch+=("${names[$i]}=${pids[$i]}"); done
python "$root/bringup_scripts/reset_task.py" "$task" "$seed" --watch "${watch[@]}" \
  || { echo "sim_stack: task reset failed; see $logs" >&2; exit 1; }
echo "sim_stack: running$([ -n "$duration" ] && echo " for $duration s" || echo "; Ctrl-C stops everything")"
if [ -n "$duration" ]; then
  sleep "$duration" & timer=$!
  while kill -0 "$timer" 2>/dev/null; do remember; sleep 1 & sleeper=$!; wait $sleeper || true; done
else
  while :; do
    for pid in "${pids[@]}" $recorder; do
      kill -0 "$pid" 2>/dev/null || { echo "sim_stack: a process exited (pid $pid); stopping; see $logs" >&2; exit 1; }
    done
    remember
    sleep 1 & sleeper=$!; wait $sleeper || true
  done
fi
