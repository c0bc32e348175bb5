"""The faithfulness study (paper §3, §5.3, Table 4): ``wayvla-faithfulness --checkpoint C [--checkpoint ..] --data D``.

Open loop, on the same frozen expert segments of held-out demonstrations for every model, with the flow noise ε
fixed per segment (and a second fixed ε' for B): B, S_endpoint (q̃_i := s_i), S_duration (d + 4, clipped to D),
S_image (absolute RMS change when the main camera's image is swapped with another segment's) and retention
(S_image relative to the suffix-conditioned model, when one is given). Closed loop (``wayvla-eval``'s code, same
seeds for both runs): SR_intact and U = SR(P) − SR(P̃) with every endpoint erased.

Held-out segments: the checkpoint's recorded validation episodes (``wayvla-train`` holds out ~10% of the episodes
and writes their names into the checkpoint metadata) when ``--data`` holds them; otherwise every episode under
``--data`` (pass a directory of held-out demonstrations). Actions are compared in normalized units: divided per
dimension by the first checkpoint's normalization half-range (q99 − q01)/2, so joints (rad) and gripper widths (m)
weigh alike.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from wayvla_core.metrics import FrozenSegment, faithfulness, retention, utility
from wayvla_core.policy_spec import PolicySpecError, load_policy
from wayvla_core.policy_spec import parse as parse_spec
from wayvla_core.types import Observation, Waypoint
from wayvla_eval.evaluate import add_common_args, episode_list, evaluate
from wayvla_sim.rollout import PLANNERS, RolloutConfig

DECODER_NAMES = {"block_ar": "Block-AR", "token_ar": "Token-AR"}
CONDITIONING_NAMES = {"suffix": "suffix", "naive": "naive", "ngm": "NGM"}


def held_out_keys(ds, val_names: list[str] | None) -> tuple[list[int], str]:
    """Indices into ``ds`` of the held-out segments, and a sentence saying where they came from."""
    names = [ce.episode.name for ce in ds.episodes]
    if val_names:
        keep = {k for k, n in enumerate(names) if n in set(val_names)}
        if keep:
            idx = [j for j, (k, _) in enumerate(ds.index) if k in keep]
            return idx, f"{len(keep)} held-out episode(s) recorded in the checkpoint"
        note = "the checkpoint's held-out episodes are not under --data; "
    else:
        note = "the checkpoint records no held-out episodes; "
    return list(range(len(ds.index))), note + f"all {len(names)} episode(s) under --data taken as held out"


def frozen_segments(ds, picks: list[int]) -> list[FrozenSegment]:
    out = []
    for j in picks:
        ex = ds[j]
        imgs = {c: np.asarray(ex["images"][i]) for i, c in enumerate(ds.camera_names)}
        wp = Waypoint(q=np.asarray(ex["waypoint_q"], np.float64),
                      gripper_closed=np.asarray(ex["waypoint_gripper"]) > 0.5, duration=int(ex["duration"]))
        out.append(FrozenSegment(imgs, ex["instruction"], np.asarray(ex["state"], np.float64), wp,
                                 np.asarray(ex["action_mask"], bool), ex["episode"], int(ex["step"]),
                                 np.asarray(ex["gripper_closed"], bool)))
    return out


def make_act(executor):
    """The metrics' executor function over one policy; the prefix (images, instruction, state) of each segment's
    own images is computed once and reused by every intervention that keeps them."""
    cache: dict[int, object] = {}

    def act(seg: FrozenSegment, wp: Waypoint, images: dict, noise: np.ndarray) -> np.ndarray:
        obs = Observation(images, seg.state, seg.instruction, gripper_closed=seg.gripper_closed)
        prefix = None
        if images is seg.images:
            if id(seg) not in cache:
                cache[id(seg)] = executor.prefix(obs, None, seg.state)
            prefix = cache[id(seg)]
        return executor.actions(obs, None, seg.state, wp, noise=noise, prefix=prefix)

    return act


def row_labels(infos) -> list[str]:
    labels = [f"{DECODER_NAMES.get(i.decoder, i.decoder)} + {CONDITIONING_NAMES.get(i.conditioning, i.conditioning)}"
              for i in infos]
    return [f"{lab} [{Path(i.spec).name}]" if labels.count(lab) > 1 else lab
            for lab, i in zip(labels, infos, strict=True)]


def fmt(x: float | None, spec: str, pct: bool = False) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "n/a"
    return format(100 * x if pct else x, spec) + ("%" if pct and spec.endswith("0f") else "")


def format_table(rows: list[dict]) -> str:
    head = ["System", "B", "S_endpoint (%)", "S_duration (%)", "S_image", "Retention", "SR_intact (%)", "U (pp)"]
    body = []
    for r in rows:
        body.append([r["system"], fmt(r["B"], ".3f"), fmt(r["S_endpoint"], ".1f", True),
                     fmt(r["S_duration"], ".1f", True), fmt(r["S_image"], ".3f"), fmt(r["retention"], ".0f", True),
                     fmt(r["SR_intact"], ".1f"), "n/a" if r["U_pp"] is None else f"{r['U_pp']:+.1f}"])
    w = [max(len(x[c]) for x in [head, *body]) for c in range(len(head))]
    line = lambda cells: "  ".join(c.ljust(w[i]) if i == 0 else c.rjust(w[i]) for i, c in enumerate(cells))  # noqa: E731
    return "\n".join([line(head), "  ".join("-" * x for x in w), *map(line, body)])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="wayvla-faithfulness", description=__doc__.split("\n")[0])
    ap.add_argument("--checkpoint", action="append", required=True,
                    help="policy spec (a checkpoint directory or random:<config>[:mode]); repeat for the table's rows")
    ap.add_argument("--data", type=Path, required=True, help="demonstration directory (training or held-out demos)")
    ap.add_argument("--segments", type=int, default=64, help="frozen segments (paper: 64)")
    ap.add_argument("--seeds", type=int, default=50, help="closed-loop seeds per task for SR_intact and U (0: skip)")
    ap.add_argument("--tasks", nargs="+", default=["pepper_banana"], help="closed-loop task(s), or 'all'")
    ap.add_argument("--noise-seed", type=int, default=0, help="seed of the fixed flow noise and the segment choice")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of the open-loop part")
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON report to this file")
    ap.add_argument("--planner", default="policy", choices=PLANNERS,
                    help="closed loop: the checkpoint's planner, or the oracle plans (U of the expert alone)")
    add_common_args(ap)
    a = ap.parse_args(argv)
    for spec in a.checkpoint:
        try:
            parse_spec(spec)
        except PolicySpecError as e:
            ap.error(f"--checkpoint: {e}")
    if a.segments < 1:
        raise SystemExit("--segments must be >= 1")
    if a.seeds < 0:
        raise SystemExit("--seeds must be >= 0")
    if not a.data.is_dir():
        raise SystemExit(f"--data {a.data} is not a directory of demonstration episodes")
    import torch
    from tqdm import tqdm

    from wayvla_core.data.dataset import DemoDataset
    from wayvla_sim.tasks import TASKS

    tasks = list(TASKS) if a.tasks == ["all"] else a.tasks
    episodes = episode_list(tasks, a.seeds) if a.seeds else []
    torch.set_num_threads(max(1, a.threads))
    policies = [load_policy(spec) for spec in a.checkpoint]
    infos = [p[2] for p in policies]
    t0 = time.perf_counter()

    # The same frozen segments (and noise) for every model: picked once, read at each model's image size.
    datasets: dict[tuple, DemoDataset] = {}

    def dataset_for(cfg) -> DemoDataset:
        key = (cfg.image_size, tuple(cfg.cameras))
        if key not in datasets:
            datasets[key] = DemoDataset(a.data, kind="expert", image_size=cfg.image_size, cameras=tuple(cfg.cameras),
                                        vocab_size=cfg.backbone.vocab_size, progress=True)
        return datasets[key]

    first = policies[0][1].model
    ds0 = dataset_for(first.cfg)
    pool, source = held_out_keys(ds0, infos[0].metadata.get("val_episodes"))
    splits = {tuple(sorted(i.metadata.get("val_episodes") or ())) for i in infos if not i.metadata.get("random_init")}
    if len(splits) > 1:
        source += "; WARNING: the checkpoints held out different episodes (segments follow the first checkpoint's)"
    rng = np.random.default_rng(a.noise_seed)
    picks = sorted(rng.choice(pool, size=min(a.segments, len(pool)), replace=False).tolist())
    D, A = first.cfg.action_horizon, first.profile.action_dim
    noise = rng.standard_normal((len(picks), D, A)).astype(np.float32)
    noise2 = rng.standard_normal((len(picks), D, A)).astype(np.float32)
    scale = first.norm_stats.scale

    rows = []
    for (_planner, executor, info), label in zip(policies, row_labels(infos), strict=True):
        m = executor.model
        if a.denoise_steps is not None:
            executor.steps = a.denoise_steps
        if (m.cfg.action_horizon, m.profile.action_dim) != (D, A):
            raise SystemExit(f"{info.spec}: action horizon/dims {(m.cfg.action_horizon, m.profile.action_dim)} differ "
                             f"from the first checkpoint's {(D, A)}; compare models of one profile and horizon")
        segs = frozen_segments(dataset_for(m.cfg), picks)
        f = faithfulness(make_act(executor), segs, noise, noise2, m.cfg.cameras[0], D, scale=scale,
                         progress=lambda it, lab=label: tqdm(it, desc=f"{lab}: segments", file=sys.stderr))
        row = {"system": label, "checkpoint": info.spec, "config": info.config, "conditioning": info.conditioning,
               "decoder": info.decoder, **{k: v for k, v in f.to_dict().items() if k != "per_segment"},
               "per_segment": f.per_segment, "retention": None, "SR_intact": None, "U_pp": None, "closed_loop": None}
        if episodes:
            kw = dict(workers=a.workers, decoder=info.decoder)
            def rollout(erase: bool) -> RolloutConfig:
                return RolloutConfig(a.replan, erase, a.step_budget, a.image_size, a.planner,
                                     denoise_steps=a.denoise_steps, compile=a.compile)

            intact = evaluate(info.spec, episodes, rollout(False), **kw, desc=f"{label}: intact")
            erased = evaluate(info.spec, episodes, rollout(True), **kw, desc=f"{label}: erased")
            u = utility(intact, erased)
            row.update(SR_intact=u["SR_intact"], U_pp=u["U_pp"], closed_loop=u,
                       failures_intact=[r["failure"] for r in intact], failures_erased=[r["failure"] for r in erased])
        rows.append(row)
    ref = next((r for r in rows if r["conditioning"] == "suffix"), None)
    for r in rows:
        r["retention"] = retention(r["S_image"], ref["S_image"]) if ref is not None else None

    report = {"segments": len(picks), "segment_source": source, "data": str(a.data),
              "segment_keys": [[s.episode, s.step] for s in frozen_segments(ds0, picks)] if a.json else None,
              "units": f"normalized actions (/(q99-q01)/2 of {infos[0].spec})", "noise_seed": a.noise_seed,
              "closed_loop": {"tasks": tasks, "seeds_per_task": a.seeds, "replan": a.replan,
                              "step_budget": a.step_budget, "planner": a.planner, "path": "in-process (wayvla-eval)"},
              "retention_reference": ref["system"] if ref else None, "rows": rows,
              "wall_s": round(time.perf_counter() - t0, 1)}
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps(report, indent=1))
    if a.json:
        print(json.dumps(report, indent=1))
        return 0
    print(f"wayvla-faithfulness: {len(picks)} frozen segments ({source}), fixed flow noise (seed {a.noise_seed}); "
          f"{report['units']}")
    cl = f"{a.seeds} seeds x {', '.join(tasks)}, replan={a.replan}, planner={a.planner}, in-process" if a.seeds \
        else "skipped (--seeds 0)"
    print(f"closed loop: {cl}; retention relative to {report['retention_reference'] or 'n/a (no suffix model given)'}")
    print(format_table(rows))
    print(f"wall_time: {report['wall_s']:.1f} s")
    return 0


__all__ = ["main", "held_out_keys", "frozen_segments", "make_act", "format_table", "asdict"]

if __name__ == "__main__":
    sys.exit(main())
