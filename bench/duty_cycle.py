"""Motion duty cycle and request round trip in simulation: {token_ar, block_ar} x {wait, overlap,
overlap + expert look-ahead}, with the paper's robot latencies replayed (planner padded to 1094 ms Token-AR /
125 ms Block-AR, expert padded to 160 ms; Table 3A, Fig. 4) and with our real latencies.

Duty = fraction of 30 Hz control ticks in phase `moving` (ExecutorState). Round trip = request sent ->
first commanded tick of the plan that answers it (planner + expert + transport). Paper anchor (wait):
28.7 % Token-AR, 65.6 % Block-AR; our target: that ordering in wait mode, >= 95 % Block-AR overlap.

    . bringup_scripts/env.sh && python bench/duty_cycle.py [--seconds 20] [--latencies paper real]
"""

from __future__ import annotations

import argparse
import os
import tempfile
from pathlib import Path

import numpy as np
from _node_stack import Proc, domain, record_stack

from wayvla_ros.convert import seconds_from_stamp

PAPER_PLANNER_MS = {"token_ar": 1094.0, "block_ar": 125.0}
PAPER_EXPERT_MS = 160.0
SCRIPTED = "python:wayvla_ros.standin_policy:make"
MODES = {"wait": ("wait", 0), "overlap": ("overlap", 0), "overlap_lookahead": ("overlap", 6)}


def run(node, env, logs: Path, decoder: str, mode: str, latency: str, a: argparse.Namespace) -> dict[str, float]:
    replan, lookahead = MODES[mode]
    ck = {"checkpoint": a.checkpoint} if a.checkpoint else {}
    if latency == "paper" and not a.checkpoint:
        # Replayed latencies: only the timing and the segment lengths matter. A scripted policy with the
        # paper's ~0.5 s of commanded motion per segment (Fig. 4b) keeps random-model collisions out of it.
        ck = {"checkpoint": SCRIPTED}
    planner = {**ck, "decoder": decoder}
    executor = {**ck, "replan_mode": replan, "lookahead_ticks": lookahead}
    if latency == "paper":
        planner |= {"injected_delay_ms": PAPER_PLANNER_MS[decoder], "injected_delay_mode": "pad"}
        executor |= {"expert_delay_ms": PAPER_EXPERT_MS, "expert_delay_mode": "pad"}
    tag = f"{decoder}_{mode}_{latency}"
    lis = record_stack(node, env, logs, tag, planner, executor, a.seconds)
    states = lis.states
    duty = float(np.mean([m.phase == "moving" for _, m in states]))
    first_move: dict[int, float] = {}
    for t, m in states:
        if m.phase == "moving":
            first_move.setdefault(m.request_id, t)
    trips = [first_move[r] - t for r, t in lis.requests.items() if r in first_move and first_move[r] >= t]
    plan_ms = [1000 * (seconds_from_stamp(p.decode_end) - seconds_from_stamp(p.decode_start)) + p.injected_delay_ms
               for p in lis.plans.values()]
    expert_ms = [m.expert_latency_ms for _, m in states if m.phase == "moving" and m.segment_tick == 1]
    holds = states[-1][1].holds - states[0][1].holds if states else 0
    seg_len: dict[tuple[int, int], int] = {}  # (plan, waypoint) -> ticks commanded
    for _, m in states:
        if m.phase == "moving":
            key = (m.request_id, m.waypoint_index)
            seg_len[key] = max(seg_len.get(key, 0), m.segment_tick)
    seg = list(seg_len.values())
    starts = [i for i in range(1, len(states)) if states[i][1].phase == "moving" and states[i][1].segment_tick == 1]
    waits = sum(1 for i in starts if states[i - 1][1].phase != "moving")  # the arms stood before this segment
    out = {"duty": 100 * duty, "round_trip_ms": 1000 * float(np.median(trips)) if trips else float("nan"),
           "plan_ms": float(np.median(plan_ms)) if plan_ms else float("nan"),
           "expert_ms": float(np.median(expert_ms)) if expert_ms else float("nan"),
           "segment_ms": 1000 / 30 * float(np.median(seg)) if seg else float("nan"),
           "expert_waits": waits, "segments": len(starts), "requests": len(lis.requests), "holds": holds}
    print(f"{tag}: duty {out['duty']:.1f} %, round trip {out['round_trip_ms']:.0f} ms, plan {out['plan_ms']:.0f} ms, "
          f"expert {out['expert_ms']:.0f} ms against {out['segment_ms']:.0f} ms segments (the arms waited for it "
          f"before {waits} of {len(starts)} segments), {out['requests']} requests, {holds} holds", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=20.0, help="measured seconds per configuration")
    ap.add_argument("--latencies", nargs="+", default=["paper", "real"], choices=("paper", "real"))
    ap.add_argument("--decoders", nargs="+", default=["token_ar", "block_ar"], choices=("token_ar", "block_ar"))
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES))
    ap.add_argument("--checkpoint", default="",
                    help="policy for every run; '' = a scripted policy for the paper latencies and the bundled "
                         "default (else random-init tiny) for the real latencies")
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--scripted-duration", type=int, default=15,
                    help="segment length (ticks) of the scripted policy used with the paper latencies")
    a = ap.parse_args()
    logs = Path(tempfile.mkdtemp(prefix="bench_duty_cycle_"))
    results: dict[str, dict[str, float]] = {}
    with domain() as (node, env):
        env = dict(env, WAYVLA_SCRIPTED_DURATION=str(a.scripted_duration))
        sim = Proc("wayvla_sim_bridge", "sim_bridge", {"image_size": a.image_size}, env, logs / "sim.log")
        try:
            for latency in a.latencies:
                for decoder in a.decoders:
                    for mode in a.modes:
                        results[f"{decoder}_{mode}_{latency}"] = run(node, env, logs, decoder, mode, latency, a)
        finally:
            sim.stop()
    print(f"machine_load_average_1min: {os.getloadavg()[0]:.1f} ({os.cpu_count()} cores); logs in {logs}")
    for tag, r in results.items():
        print(f"round_trip_{tag}: {r['round_trip_ms']:.0f} ms "
              f"(plan {r['plan_ms']:.0f} ms, expert {r['expert_ms']:.0f} ms)")
    for tag, r in results.items():
        print(f"expert_waits_{tag}: {r['expert_waits']} of {r['segments']} segments started after the arms stood "
              f"(expert {r['expert_ms']:.0f} ms, segments {r['segment_ms']:.0f} ms)")
    for tag, r in results.items():
        print(f"duty_{tag}: {r['duty']:.1f} %")
    head = "block_ar_overlap_lookahead_paper"
    if head in results:
        print(f"duty_{head}: {results[head]['duty']:.1f} % (target >= 95 %; paper wait anchors 28.7 % / 65.6 %)")


if __name__ == "__main__":
    main()
