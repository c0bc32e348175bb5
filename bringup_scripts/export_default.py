"""Export a trained run as the bundled default checkpoint (fp16, repository-relative metadata); make_policy.sh's
last step:

    python bringup_scripts/export_default.py SRC DST ROOT SEED_START EPISODES DEFAULT_EPISODES DEFAULT_STEPS \
        STEPS CHAIN [LAST_EPISODES]

SRC's directory name says how it was trained: `block_ar_ngm` (the variant as is), `block_ar_ngm_default` (trained
DEFAULT_STEPS further on DEFAULT_EPISODES demos per task), or a fine-tuning stage after it, `selffeed` or
`visfz_pb_avg` (the stages CHAIN; LAST_EPISODES: demos per task of the last ones, default DEFAULT_EPISODES).
"""

from __future__ import annotations

import json
import sys

from wayvla_core.checkpoint import load_checkpoint, save_checkpoint


def main(argv: list[str]) -> int:
    if len(argv) not in (9, 10):
        print(__doc__, file=sys.stderr)
        return 2
    src, dst, root, seed_start, episodes, default_episodes, default_steps, steps, chain = argv[:9]
    model = load_checkpoint(src)
    name = src.rstrip("/").rsplit("/", 1)[-1]
    further = name != "block_ar_ngm"
    n = int(argv[9]) if len(argv) == 10 else int(default_episodes) if further else int(episodes)
    meta = dict(model.checkpoint_metadata, exported_from=src, exported_by="make policy",
                demo_seeds=f"{seed_start}..{int(seed_start) + n - 1} per task (wayvla-sim-demos)")
    if further:
        meta["trained_from"] = (f"block_ar_ngm after {steps} steps on {episodes} demos per task, "
                                f"then {default_steps} steps")
    if further and chain:  # selffeed and the stages after it
        meta["trained_from"] += f" on {default_episodes}, then the fine-tuning stages (schedules) {chain}"
    for m in (meta, *meta.get("averaged_from", [])):  # the installed script's path -> its command name
        cmd = m.get("command", "").split()
        if cmd and cmd[0].endswith(("train.py", "wayvla-train")):
            m["command"] = " ".join(["wayvla-train", *cmd[1:]])
        elif cmd and cmd[0].endswith("wayvla-average"):
            m["command"] = " ".join(["wayvla-average", *cmd[1:]])
    # paths relative to the repository: the checkpoint is committed and must not name this machine
    meta = json.loads(json.dumps(meta).replace(root.rstrip("/") + "/", ""))
    save_checkpoint(dst, model, fp16=True, metadata=meta)
    print(f"make policy: bundled default checkpoint written to {dst} (fp16, from {src})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
