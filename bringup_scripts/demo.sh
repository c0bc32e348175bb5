#!/usr/bin/env bash
# make demo: the whole stack in simulation on the bundled default policy. Starts sim bridge + planner +
# executor (bringup_scripts/sim_stack.sh) with a recorder, runs one episode to success or its step budget,
# stops everything, and prints the bag's telemetry report; the timeline PNG is written beside the bag.
#
#   bringup_scripts/demo.sh [--task NAME] [--seed N (default: the task's first evaluation seed)] [--timeout S] [--mode wait|overlap|plan] [sim_stack args...]
#
# Default: `plan` (each plan executed to its end, then the next one decoded: the in-process evaluation's protocol,
# the one the bundled policy is measured with) with a 6-tick expert look-ahead. `--mode overlap` (receding
# horizon, the setting that keeps the arms moving most: bench/duty_cycle.py) also takes the look-ahead; `--mode
# wait` is the paper's robot protocol (a new plan after each first segment, arms held while the planner works).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
. "$root/bringup_scripts/env.sh"
task=pepper_banana seed="" timeout=240 mode=plan extra=()
while [ $# -gt 0 ]; do
  case "$1" in
    --task) task="$2"; shift ;;
    --seed) seed="$2"; shift ;;
    --timeout) timeout="$2"; shift ;;
    --mode) mode="$2"; shift ;;
    *) extra+=("$1") ;;
  esac
  shift
done
# the demo seed: the task's first evaluation seed (1000 / 2000 / 3000) unless --seed says otherwise
[ -n "$seed" ] || seed=$(python -c "from wayvla_sim.tasks import TASKS; import sys; print(TASKS[sys.argv[1]]().eval_seeds[0])" "$task" 2>/dev/null) \
  || { echo "demo: unknown --task $task" >&2; exit 2; }
run_dir="$root/runs/demo_$(date +%Y%m%d_%H%M%S)"
mkdir -p "$run_dir/bag"
ckpt=$(python -c 'from wayvla_core.policy_spec import default_checkpoint as d; print(d() or "")')
policy="${ckpt#"$root"/}"
[ -n "$ckpt" ] || policy="random-init tiny (no bundled checkpoint)"
echo "demo: task $task seed $seed, replan_mode $mode, policy $policy, run in ${run_dir#"$root"/}"

[ "$mode" != wait ] && extra=(--executor-param lookahead_ticks:=6 "${extra[@]}")
"$root/bringup_scripts/sim_stack.sh" --task "$task" --seed "$seed" --mode "$mode" --record "$run_dir/bag" --logs "$run_dir" \
  "${extra[@]}" > "$run_dir/sim_stack.log" 2>&1 &
stack=$!
# Stop the stack and wait until sim_stack.sh has returned (every process exited, the bag closed), whichever signal
# came and however often: a signal while waiting only says so, and the wait goes on.
stop_stack() {
  set +e
  trap 'echo "demo: still stopping the stack (waiting for the bag to close)" >&2' INT TERM
  kill -TERM "$stack" 2>/dev/null
  while kill -0 "$stack" 2>/dev/null; do wait "$stack"; done
  set -e
}
trap stop_stack EXIT
trap 'exit 130' INT TERM
# the executor may take minutes to be up (a first torch.compile on a loaded machine); a stack that stopped ends the
# wait at once
python "$root/bringup_scripts/run_episode.py" --timeout "$timeout" --startup-timeout 900 --stack-pid "$stack" \
  --result "$run_dir/episode.json"
trap - EXIT
stop_stack
trap - INT TERM

bag=$(ls -d "$run_dir"/bag/*/ 2>/dev/null | head -1)
[ -n "$bag" ] || { echo "demo: no bag was recorded; see $run_dir/record.log" >&2; exit 1; }
bag="${bag%/}"
echo
wayvla-telemetry report "$bag"
wayvla-telemetry timeline "$bag" --out "$bag/timeline.png" > /dev/null
echo
python - "$run_dir/episode.json" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
steps = r.get("first_success_step") if r.get("first_success_step") is not None else r.get("steps", "?")
print(f"demo: {r.get('task')} seed {r.get('seed')}: success={r['success']} ({r.get('reason')}, "
      f"{steps}/{r.get('step_budget', '?')} steps, {r.get('wall_time_s', '?')} s)")
PY
echo "demo: bag ${bag#"$root"/}, timeline ${bag#"$root"/}/timeline.png"
