#!/usr/bin/env bash
# make policy: scripted sim demonstrations -> waypoint extraction (inside the dataset) -> training of the
# `small` config (CONFIG=...) in the paper's three variants with the same data, initialization, seed and steps ->
# the bundled default: the Block-AR + NGM run trained on (DEFAULT_STEPS more steps, on DEFAULT_EPISODES demos
# per task: the first EPISODES and more), then fine-tuned in three stages (FINETUNE=0: none), the vision chain
# (VISION=0: none) and the pepper_banana focus stages (FOCUS=0: none; all below), the mean of the last two's
# weights, its fp16 export trained on pepper_banana's demos alone (PB_ONLY=0: none), that run exported as fp16
# safetensors.
# DEFAULT_STEPS=0 exports the variant as is.
#
#   bringup_scripts/make_policy.sh            # everything, with the settings below
#   EPISODES=48 STEPS=1500 VARIANTS="block_ar_ngm" bringup_scripts/make_policy.sh
#   PARALLEL=1 bringup_scripts/make_policy.sh   # tasks and variants in turn instead of side by side
#
# Every stage skips work that is already done (episodes on disk, finished training runs), and a
# training run that was interrupted resumes from its last saved state.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
. "$root/bringup_scripts/env.sh"
episodes="${EPISODES:-128}"         # per task (the paper: ~40); more layouts generalize better, 2 s each
seed_start="${SEED_START:-100}"     # training seeds 100.. (the tasks' evaluation seeds are 1000+)
steps="${STEPS:-2200}"
batch="${BATCH:-16}"                # planner windows and expert segments per step (paper: 80 + 80)
lr="${LR:-1e-3}"
seed="${SEED:-0}"
variants="${VARIANTS:-token_ar_suffix block_ar_suffix block_ar_ngm}"
parallel="${PARALLEL:-3}"           # 1: tasks and variants one after another; otherwise side by side
data="${DATA:-$root/data/demos}"
runs="${RUNS:-$root/runs/policy}"
config="${CONFIG:-small}"           # model config (tiny: the shortened run of the tests)
image_size="${IMAGE_SIZE:-224}"     # rendered demo camera size, px (the model resizes to its own)
export_to="${EXPORT_TO:-$root/wayvla_core/wayvla_core/checkpoints/default}"  # where block_ar_ngm is bundled
default_episodes="${DEFAULT_EPISODES:-256}"  # per task, for the default's further training (the first EPISODES + more)
default_steps="${DEFAULT_STEPS:-3000}"       # further steps of block_ar_ngm for the bundled default; 0 = none
default_lr="${DEFAULT_LR:-5e-4}"
default_data="${DEFAULT_DATA:-$root/data/demos$default_episodes}"
# The fine-tuning chain of the default, on its demos (README, "Trained policies"). Each stage is one run whose
# segments are learning-rate schedules resumed one after another: "900 2100" is a 900-step schedule, then resumed
# with a 2100-step one (the rate rises again); "2400@1600" a 2400-step schedule stopped at step 1600.
finetune="${FINETUNE:-1}"
visobj_segments="${VISOBJ_SEGMENTS:-900 2100}"        # 1: object positions read off the images (vision head)
firstwin_segments="${FIRSTWIN_SEGMENTS:-800 2400@1600}"  # 2: only first windows, objects from the first block
selffeed_segments="${SELFFEED_SEGMENTS:-1200 2700 3900}"  # 3: all windows again, half fed the planner's own blocks
# Then the vision chain (VISION=0: none): VISION_EPISODES demos per task (the default's and more), LAYOUTS labelled
# layouts per task (wayvla-sim-layouts), 4: the encoder alone on them (the banana's yaw decides the right arm's
# wrist branch, and the planner's own encoder never learned it), 5: the planner and expert on that encoder, frozen,
# 6: the same with every planner window fed its own decoded blocks (the plan's compounding errors), 7: more of 6.
vision="${VISION:-1}"
vision_episodes="${VISION_EPISODES:-512}"
vision_data="${VISION_DATA:-$root/data/demos$vision_episodes}"
layouts="${LAYOUTS:-8000}"
layouts_file="${LAYOUTS_FILE:-$root/data/layouts$layouts.npz}"
vision_segments="${VISION_SEGMENTS:-5000}"   # 4: encoder steps (128 frames each; ~5 min)
visfz_segments="${VISFZ_SEGMENTS:-1500}"     # 5: planner + expert steps on the frozen encoder (~28 min)
visfz_sf1_segments="${VISFZ_SF1_SEGMENTS:-1500}"  # 6: the same, --self-feed-prob 1 (~29 min)
visfz_sf2_segments="${VISFZ_SF2_SEGMENTS:-2000}"  # 7: the same again, in another batch order (~34 min)
# Then on pepper_banana's demos and half as many of pepper_swap's (shelf_placement, which no stage solved, left out):
# pepper_banana gets two thirds of the batches instead of one (FOCUS=0: none).
focus="${FOCUS:-1}"
focus_swap="${FOCUS_SWAP:-$((vision_episodes / 2))}"
focus_data="${FOCUS_DATA:-$root/data/demos_pb${vision_episodes}_ps$focus_swap}"
visfz_pb_segments="${VISFZ_PB_SEGMENTS:-2000}"  # 8: visfz_sf2's flags on those demos (~30 min)
visfz_pb2_segments="${VISFZ_PB2_SEGMENTS:-1500}"  # 9: more of 8 in another batch order (~23 min); then the
# next stage starts from the mean of 8's and 9's weights (wayvla-average; AVERAGE=0: 9 as it is, bundled)
average="${AVERAGE:-1}"
# 10: that mean's fp16 export (the bundle of an earlier stop) trained on pepper_banana's demos alone (PB_ONLY=0: none,
# the mean is bundled; the README's tuning-seed table tells why this is the default now)
pb_only="${PB_ONLY:-1}"
pbonly_data="${PBONLY_DATA:-$root/data/demos_pb$vision_episodes}"
visfz_pbonly_segments="${VISFZ_PBONLY_SEGMENTS:-1500}"  # (~50 min)

t0=$(date +%s)
chain="" last_episodes=""  # the fine-tuning stages of the exported run and their demos per task, for its metadata
# in_turn_or_side_by_side WHAT FUNC ITEM...: FUNC ITEM for every item, one after another (PARALLEL=1) or all
# in the background, each logged to $runs/<item>.log; a failing item fails the whole command, naming it
in_turn_or_side_by_side() {
  local what="$1" fn="$2" item i failed=0 pids=() items=()
  shift 2
  if [ "$parallel" = 1 ]; then
    for item in "$@"; do "$fn" "$item"; done
    return
  fi
  mkdir -p "$runs"
  for item in "$@"; do
    "$fn" "$item" > "$runs/$item.log" 2>&1 &
    pids+=("$!"); items+=("$item")
    echo "make policy: $what $item in the background (log: ${runs#"$root"/}/$item.log)"
  done
  for i in "${!pids[@]}"; do
    wait "${pids[$i]}" || { failed=1; echo "make policy: ${items[$i]} failed:" >&2; tail -20 "$runs/${items[$i]}.log" >&2; }
  done
  [ "$failed" = 0 ] || { echo "make policy: $what failed (logs in ${runs#"$root"/}/)" >&2; exit 1; }
}

record_task() {  # record_task TASK: only the seeds without a complete bag (an interrupted run picks up there)
  wayvla-sim-demos --task "$1" --episodes "$episodes" --seed-start "$seed_start" --out "$data" \
    --image-size "$image_size" --skip-existing
}
# the three tasks side by side: one single-threaded MuJoCo sim each (128 per task: ~6 min instead of ~16 on 2 cores)
in_turn_or_side_by_side "recording demonstrations of" record_task pepper_banana pepper_swap shelf_placement
wayvla-waypoints stats "$data"

# reached DIR STEP: a checkpoint written at STEP or later
reached() {
  [ -f "$1/config.json" ] && python - "$1" "$2" <<'PY'
import json, sys
meta = json.load(open(f"{sys.argv[1]}/config.json")).get("metadata", {})
sys.exit(0 if meta.get("step", 0) >= int(sys.argv[2]) else 1)
PY
}
finished() { reached "$1" "$steps"; }  # finished DIR: trained to the variants' $steps

train_variant() {  # train_variant VARIANT: train (or resume) one variant to $steps steps
  local variant="$1" decoder="${1%_*}" conditioning="${1##*_}" out="$runs/$1"
  local resume=(); [ -f "$out/train_state.pt" ] && resume=(--resume)
  echo "make policy: training $variant ($decoder + $conditioning, $steps steps, batch $batch+$batch, seed $seed)"
  python -m wayvla_core.train --config "$config" --data "$data" --out "$out" --decoder "$decoder" \
    --conditioning "$conditioning" --steps "$steps" --batch-planner "$batch" --batch-expert "$batch" \
    --lr "$lr" --seed "$seed" --save-every 25 --val-every 100 --val-batches 4 --threads 1 "${resume[@]}"
}

to_train=()
for variant in $variants; do
  if finished "$runs/$variant"; then
    echo "make policy: $variant already trained for $steps steps"
  else
    to_train+=("$variant")
  fi
done
# side by side, one thread each (on 2 cores three 1-thread runs beat three 2-thread runs in turn)
in_turn_or_side_by_side "training" train_variant "${to_train[@]}"

# train_stage NAME INIT SEGMENTS ARGS...: the run $runs/NAME from INIT's weights, segment by segment (see the top)
train_stage() {
  local name="$1" init="$2" segments="$3" out="$runs/$1" seg steps target stop resume
  shift 3
  for seg in $segments; do
    steps="${seg%@*}" target="${seg#*@}" stop=()
    [ "$target" != "$steps" ] && stop=(--stop-at "$target")
    if reached "$out" "$target"; then
      echo "make policy: $name already at step $target (schedule $steps)"
      continue
    fi
    resume=(); [ -f "$out/train_state.pt" ] && resume=(--resume)
    echo "make policy: training $name: schedule of $steps steps, to step $target"
    python -m wayvla_core.train --config "$config" --data "${stage_data:-$default_data}" --out "$out" --init "$init" \
      --decoder block_ar --conditioning ngm --steps "$steps" "${stop[@]}" --batch-planner "$batch" \
      --batch-expert "$batch" --seed "$seed" "$@" "${resume[@]}"
  done
}
# grow_demos FROM TO N WHAT: TO holds links to FROM's complete bags, then the seeds up to N per task recorded
grow_demos() {
  local bag
  grow_to="$2" grow_n="$3"
  mkdir -p "$2"
  for bag in "$1"/*/; do
    bag="${bag%/}"
    [ -f "$bag/metadata.yaml" ] && [ ! -e "$2/$(basename "$bag")" ] && ln -s "$(realpath "$bag")" "$2/"
  done
  in_turn_or_side_by_side "recording $4" record_grown pepper_banana pepper_swap shelf_placement
}
# focus_demos FROM TO N: TO holds links to FROM's pepper_banana bags and its first N pepper_swap ones (by seed)
focus_demos() {
  local bag k
  pb_demos "$1" "$2"
  for ((k = seed_start; k < seed_start + $3; k++)); do
    bag="$1/$(printf 'pepper_swap_%04d' "$k")"
    if [ ! -d "$bag" ]; then echo "make policy: $bag is missing (FOCUS_SWAP=$3 > VISION_EPISODES?)" >&2; return 1; fi
    if [ ! -e "$2/$(basename "$bag")" ]; then ln -s "$(realpath "$bag")" "$2/"; fi
  done
}
pb_demos() {  # pb_demos FROM TO: TO holds links to FROM's pepper_banana bags
  local bag
  mkdir -p "$2"
  for bag in "$1"/pepper_banana_*/; do
    bag="${bag%/}"
    if [ ! -e "$2/$(basename "$bag")" ]; then ln -s "$(realpath "$bag")" "$2/"; fi
  done
}
record_grown() {  # record_grown TASK: one task's seeds of grow_demos (a function of one item, for the side by side)
  wayvla-sim-demos --task "$1" --episodes "$grow_n" --seed-start "$seed_start" --out "$grow_to" \
    --image-size "$image_size" --skip-existing
}
# The bundled default: block_ar_ngm trained further on more layouts (the comparison of the three variants above
# stays at the same data and steps). Its demos: links to the first EPISODES per task, then the rest recorded.
export_from="$runs/block_ar_ngm"
if [ "$default_steps" -gt 0 ] && finished "$runs/block_ar_ngm"; then
  grow_demos "$data" "$default_data" "$default_episodes" "the default's demonstrations of"
  export_from="$runs/block_ar_ngm_default"
  echo "make policy: the default: block_ar_ngm + $default_steps steps on $default_episodes demos per task"
  train_stage block_ar_ngm_default "$runs/block_ar_ngm" "$default_steps" --lr "$default_lr" --save-every 25 \
    --val-every 100 --val-batches 4
fi

final_step() { local s="${1##* }"; echo "${s#*@}"; }  # final_step SEGMENTS: the step the stage ends at

export_steps="$([ "$export_from" = "$runs/block_ar_ngm" ] && echo "$steps" || echo "$default_steps")"
if [ "$finetune" != 0 ] && [ "$export_from" = "$runs/block_ar_ngm_default" ] && reached "$export_from" "$default_steps"; then
  wayvla-sim-demos --annotate --out "$default_data"  # the object positions stages 1-3 learn to read
  base="$runs/block_ar_ngm_default_fp16"  # the chain starts from the default's export, as the bundle was
  [ -f "$base/config.json" ] || python "$root/bringup_scripts/export_default.py" "$export_from" "$base" "$root" \
    "$seed_start" "$episodes" "$default_episodes" "$default_steps" "$steps" ""
  noise=(--state-noise-prob 0.5 --state-noise-bins 12)
  objects=(--object-weight 3 --object-vision-weight 3)
  train_stage visobj "$base" "$visobj_segments" --lr 5e-4 "${noise[@]}" --plan-noise-prob 0.5 --plan-noise-bins 12 \
    --first-window-frac 0.5 "${objects[@]}" --save-every 50 --val-every 300 --val-batches 2
  train_stage firstwin "$runs/visobj" "$firstwin_segments" --lr 3e-4 --warmup 20 "${noise[@]}" --plan-noise-prob 0.5 \
    --plan-noise-bins 12 --first-window-frac 1.0 --object-first-block "${objects[@]}" --save-every 100 --val-every 400
  train_stage selffeed "$runs/firstwin" "$selffeed_segments" --lr 3e-4 --warmup 20 "${noise[@]}" \
    --first-window-frac 0.5 --self-feed-prob 0.5 --object-first-block "${objects[@]}" --save-every 100 --val-every 400
  export_from="$runs/selffeed" export_steps="$(final_step "$selffeed_segments")"
  chain="visobj $visobj_segments; firstwin $firstwin_segments; selffeed $selffeed_segments"
fi

if [ "$vision" != 0 ] && [ "$export_from" = "$runs/selffeed" ] && reached "$export_from" "$export_steps"; then
  grow_demos "$default_data" "$vision_data" "$vision_episodes" "the vision chain's demonstrations of"
  wayvla-sim-demos --annotate --out "$vision_data"
  # layouts from seed 30000: outside the demos' seeds and every task's evaluation seeds
  size="$(python -c "from wayvla_core.models.configs import get_config; print(get_config('$config').image_size)")"
  [ -f "$layouts_file" ] || wayvla-sim-layouts --task pepper_banana pepper_swap shelf_placement --count "$layouts" \
    --seed-start 30000 --image-size "$image_size" --size "$size" --out "$layouts_file"
  stage_data="$vision_data"
  yaw=(--object-yaw-weight 1 --object-yaw-names banana)
  train_stage vision "$runs/selffeed" "$vision_segments" --init-stats --vision-only --object-vision-weight 1 \
    "${yaw[@]}" --object-frames 128 --object-frames-pool "$layouts_file" --lr 1e-3 --warmup 50 --val-every 500 --threads 2
  frozen=(--init-stats --freeze-vision --lr 3e-4 --warmup 20 "${noise[@]}" --first-window-frac 0.5
          --object-first-block --object-weight 3 "${yaw[@]}" --threads 2)
  train_stage visfz "$runs/vision" "$visfz_segments" "${frozen[@]}" --self-feed-prob 0.5
  train_stage visfz_sf1 "$runs/visfz" "$visfz_sf1_segments" "${frozen[@]}" --self-feed-prob 1.0
  # seed 1: visfz_sf1's flags and data in another batch order (seed 0 would draw visfz_sf1's batches again)
  train_stage visfz_sf2 "$runs/visfz_sf1" "$visfz_sf2_segments" "${frozen[@]}" --self-feed-prob 1.0 --seed 1
  chain="$chain; then on $vision_episodes demos per task and $layouts layouts per task: vision $vision_segments; visfz $visfz_segments; visfz_sf1 $visfz_sf1_segments; visfz_sf2 $visfz_sf2_segments"
  export_from="$runs/visfz_sf2" export_steps="$(final_step "$visfz_sf2_segments")" last_episodes="$vision_episodes"
fi

if [ "$focus" != 0 ] && [ "$export_from" = "$runs/visfz_sf2" ] && reached "$export_from" "$export_steps"; then
  focus_demos "$vision_data" "$focus_data" "$focus_swap"
  stage_data="$focus_data"
  train_stage visfz_pb "$runs/visfz_sf2" "$visfz_pb_segments" "${frozen[@]}" --self-feed-prob 1.0
  train_stage visfz_pb2 "$runs/visfz_pb" "$visfz_pb2_segments" "${frozen[@]}" --self-feed-prob 1.0 --seed 1
  chain="$chain; then on $vision_episodes pepper_banana and $focus_swap pepper_swap demos: visfz_pb $visfz_pb_segments; visfz_pb2 $visfz_pb2_segments"
  export_from="$runs/visfz_pb2" export_steps="$(final_step "$visfz_pb2_segments")"
  if [ "$average" != 0 ] && reached "$export_from" "$export_steps"; then
    wayvla-average "$runs/visfz_pb" "$runs/visfz_pb2" --out "$runs/visfz_pb_avg"
    chain="$chain; the mean of visfz_pb's and visfz_pb2's weights"
    export_from="$runs/visfz_pb_avg"
  fi
  if [ "$pb_only" != 0 ] && [ "$export_from" = "$runs/visfz_pb_avg" ]; then
    pb_demos "$vision_data" "$pbonly_data"
    stage_data="$pbonly_data"
    base="$runs/visfz_pb_avg_fp16"  # the stage starts from the mean's fp16 export, as the bundle's run did
    [ -f "$base/config.json" ] || python "$root/bringup_scripts/export_default.py" "$export_from" "$base" \
      "$root" "$seed_start" "$episodes" "$default_episodes" "$default_steps" "$steps" "$chain" "$vision_episodes"
    # seed 2: another batch order than visfz_pb (0) and visfz_pb2 (1)
    train_stage visfz_pbonly "$base" "$visfz_pbonly_segments" "${frozen[@]}" --self-feed-prob 1.0 --seed 2
    chain="$chain; then its fp16 export on the $vision_episodes pepper_banana demos alone: visfz_pbonly $visfz_pbonly_segments"
    export_from="$runs/visfz_pbonly" export_steps="$(final_step "$visfz_pbonly_segments")"
  fi
fi

if [ "$export_from" = "$runs/visfz_pb_avg" ] || reached "$export_from" "$export_steps"; then
  python "$root/bringup_scripts/export_default.py" "$export_from" "$export_to" "$root" "$seed_start" "$episodes" \
    "$default_episodes" "$default_steps" "$steps" "$chain" ${last_episodes:+"$last_episodes"}
else
  echo "make policy: $export_from is not fully trained; the bundled default is unchanged"
fi
echo "make policy: done in $(( ($(date +%s) - t0) / 60 )) min"
