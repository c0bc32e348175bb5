"""Latency and duty-cycle telemetry from recorded bags: the paper's Table 3A, Table 5 and Fig. 4 figures.

One bag is one episode. The report reads four topics the nodes publish:
`/wayvla/plan_request` (PlanRequest, executor), `/wayvla/plan` (WaypointPlan, planner),
`/wayvla/executor_state` (ExecutorState, executor, 30 Hz) and `/wayvla/plan_rejected` (PlanRejection).
All node stamps and the bag's receive timestamps come from the same machine clock.

Definitions, per request r (matched by `request_id`):
- sent: PlanRequest.header.stamp (the bag receive time if the stamp is zero).
- plan received: bag receive time of the first WaypointPlan carrying r.
- Plan ms (plan latency): decode_end - decode_start of that plan.
- planner ms: sent -> decode_end + injected_delay_ms: all waiting on the planner (request delivery and
  queueing while the planner is busy, observation assembly, decoding, artificial latency).
  `request_wait_ms` (sent -> request_received) is reported separately in the JSON.
- transport ms: plan received - decode_end - injected delay (the plan's DDS delivery; same machine clock).
- expert wait ms: plan received -> expert done, where expert done is the header stamp of the first
  ExecutorState in phase `moving` with request_id r (the first segment's expert has run).
- round trip ms: sent -> expert done (= planner + transport + expert wait, exactly).
- motion s: wall time the executor spends in `moving` on r's plan (ExecutorState k holds from its
  stamp to the next state's stamp).
- expert ms (Table column): the expert latency of each executed segment, ExecutorState.expert_latency_ms
  read at the segment's first `moving` state, averaged over segments (a segment = (request_id, waypoint_index)).
Per episode:
- Duty %: share of wall time in `moving` between the first request sent and the last executor state.
- passes: WaypointPlan.backbone_passes (serial backbone passes, prefill included), mean and max per plan.
- end markers: plans with ends_plan set, out of all plans.
- rejected: PlanRejection messages (the executor's plans_rejected counter delta when none were recorded).
- holds: transitions into `holding` (or the executor's holds counter delta, whichever is larger).
Grouped by decoder (WaypointPlan.decoder): request figures are means over all requests of that decoder,
Duty % is the mean over episodes (bags), as the paper reports it.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from statistics import mean

from wayvla_telemetry.bagfile import CUSTOM_RAW, CUSTOM_SKIPPED, BagError, custom_list, iter_messages, open_bag
from wayvla_telemetry.typestore import Types

T_REQUEST, T_PLAN, T_STATE, T_REJECT = ("/wayvla/plan_request", "/wayvla/plan", "/wayvla/executor_state",
                                        "/wayvla/plan_rejected")
TOPICS = (T_REQUEST, T_PLAN, T_STATE, T_REJECT)
MOVING, HOLDING = "moving", "holding"


def _ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _ms(a: int | None, b: int | None) -> float | None:
    return None if a is None or b is None else (b - a) / 1e6


@dataclass
class Request:
    request_id: int
    decoder: str = ""
    sent: int | None = None  # ns, machine clock
    request_received: int | None = None
    decode_start: int | None = None
    decode_end: int | None = None
    injected_ms: float = 0.0
    plan_received: int | None = None
    expert_done: int | None = None
    passes: int | None = None
    ends_plan: bool | None = None
    waypoints: int | None = None
    rejected: bool = False
    motion_ns: int = 0

    @property
    def plan_ms(self) -> float | None:
        return _ms(self.decode_start, self.decode_end)

    @property
    def planner_ms(self) -> float | None:
        ms = _ms(self.sent or self.request_received or self.decode_start, self.decode_end)
        return None if ms is None else ms + self.injected_ms

    @property
    def request_wait_ms(self) -> float | None:
        return _ms(self.sent, self.request_received) if self.request_received else None

    @property
    def transport_ms(self) -> float | None:
        leg = _ms(self.decode_end, self.plan_received)
        return None if leg is None else leg - self.injected_ms

    @property
    def expert_wait_ms(self) -> float | None:
        return _ms(self.plan_received, self.expert_done)

    @property
    def round_trip_ms(self) -> float | None:
        return _ms(self.sent, self.expert_done)

    def row(self) -> dict:
        d = asdict(self)
        d.update(plan_ms=self.plan_ms, planner_ms=self.planner_ms, request_wait_ms=self.request_wait_ms,
                 transport_ms=self.transport_ms,
                 expert_wait_ms=self.expert_wait_ms, round_trip_ms=self.round_trip_ms, motion_ms=self.motion_ns / 1e6)
        return d


@dataclass
class Episode:
    bag: str
    decoder: str
    start: int  # first request sent, ns
    end: int  # last executor state, ns
    moving_ns: int
    requests: list[Request]
    segment_expert_ms: list[float]
    moving_intervals: list[tuple[int, int]] = field(default_factory=list)
    rejected: int = 0
    holds: int = 0
    raw_topics: list[str] = field(default_factory=list)
    unrecordable_topics: list[str] = field(default_factory=list)

    @property
    def duty(self) -> float | None:
        return None if self.end <= self.start else self.moving_ns / (self.end - self.start)


def _decode_all(reader, types: Types) -> tuple[dict[str, list], list[str]]:
    """{topic: [(bag time ns, message)]} for the telemetry topics, and the topics that could not be decoded."""
    conns = {c.topic: c for c in reader.connections if c.topic in TOPICS}
    undecodable: list[str] = []
    for c in conns.values():
        if c.msgdef.data:
            try:
                types.register_from_bag(c.msgtype, c.msgdef.data)
            except Exception:  # noqa: BLE001 - fall back on the installed definition
                pass
    out: dict[str, list] = {t: [] for t in TOPICS}
    for conn, t_ns, data in iter_messages(reader, list(conns)):
        try:
            out[conn.topic].append((t_ns, types.deserialize(data, conn.msgtype)))
        except Exception:  # noqa: BLE001 - a message the definition does not fit
            if conn.topic not in undecodable:
                undecodable.append(conn.topic)
    return out, undecodable


def load_episode(path: str | Path) -> Episode:
    """Read one bag into an Episode; BagError if it is not a bag or carries no executor telemetry."""
    types = Types(preload=())  # the bag's own definitions first; installed ones fill the gaps
    reader = open_bag(path)
    try:
        msgs, undecodable = _decode_all(reader, types)
        raw = [r["topic"] for r in custom_list(path, CUSTOM_RAW)]
        skipped = [r["topic"] for r in custom_list(path, CUSTOM_SKIPPED)]
    finally:
        reader.close()
    if undecodable:
        raise BagError(f"{path}: telemetry topics {undecodable} do not decode with their definitions")
    if not msgs[T_STATE] or not (msgs[T_REQUEST] or msgs[T_PLAN]):
        have = [t for t in TOPICS if msgs[t]]
        raise BagError(f"{path}: no executor telemetry (needs {T_STATE} and {T_REQUEST} or {T_PLAN}; the bag has "
                       f"{have or 'none of them'}); record with the planner and executor running")
    reqs: dict[int, Request] = {}

    def req(rid: int) -> Request:
        return reqs.setdefault(rid, Request(rid))

    for t_ns, m in msgs[T_REQUEST]:
        r = req(int(m.request_id))
        if r.sent is None:
            r.sent = _ns(m.header.stamp) or t_ns
    for t_ns, m in msgs[T_PLAN]:
        r = req(int(m.request_id))
        if r.plan_received is not None:
            continue  # a duplicate answer; the first one is the one the executor acted on
        r.plan_received, r.decoder = t_ns, m.decoder
        r.request_received = _ns(m.request_received) or None
        r.decode_start, r.decode_end = _ns(m.decode_start) or None, _ns(m.decode_end) or None
        r.injected_ms = float(m.injected_delay_ms)
        r.passes, r.ends_plan, r.waypoints = int(m.backbone_passes), bool(m.ends_plan), len(m.waypoints)
    for _, m in msgs[T_REJECT]:
        if int(m.request_id) in reqs:
            reqs[int(m.request_id)].rejected = True

    states = sorted(((_ns(m.header.stamp) or t, m) for t, m in msgs[T_STATE]), key=lambda x: x[0])
    sent = [r.sent for r in reqs.values() if r.sent is not None]
    start = min(sent) if sent else states[0][0]
    end = states[-1][0]
    moving_ns, intervals, seg_ms, seen_seg = 0, [], [], set()
    holds_seen, prev_phase = 0, None
    for k, (t, m) in enumerate(states):
        t_next = states[k + 1][0] if k + 1 < len(states) else t
        a, b = max(t, start), min(t_next, end)
        rid = int(m.request_id)
        if m.phase == MOVING:
            if rid in reqs and reqs[rid].expert_done is None:
                reqs[rid].expert_done = t
            if (rid, int(m.waypoint_index)) not in seen_seg:
                seen_seg.add((rid, int(m.waypoint_index)))
                if m.expert_latency_ms > 0:
                    seg_ms.append(float(m.expert_latency_ms))
            if b > a:
                moving_ns += b - a
                if rid in reqs:
                    reqs[rid].motion_ns += b - a
                if intervals and intervals[-1][1] == a:
                    intervals[-1] = (intervals[-1][0], b)
                else:
                    intervals.append((a, b))
        if m.phase == HOLDING and prev_phase not in (None, HOLDING):
            holds_seen += 1
        prev_phase = m.phase
    first, last = states[0][1], states[-1][1]
    holds = max(holds_seen, int(last.holds) - int(first.holds))
    rejected = len(msgs[T_REJECT]) or max(0, int(last.plans_rejected) - int(first.plans_rejected))
    decoders = [r.decoder for r in reqs.values() if r.decoder]
    decoder = max(set(decoders), key=decoders.count) if decoders else "unknown"
    for r in reqs.values():
        r.decoder = r.decoder or decoder
    return Episode(str(path), decoder, start, end, moving_ns, sorted(reqs.values(), key=lambda r: r.request_id),
                   seg_ms, intervals, rejected, holds, raw, skipped)


def _mean(xs: Sequence[float | None]) -> float | None:
    vals = [x for x in xs if x is not None and not math.isnan(x)]
    return mean(vals) if vals else None


def summarize(episodes: Sequence[Episode]) -> dict[str, dict]:
    """Per decoder: the Table 3A / Table 5 columns (request means over requests, Duty over episodes)."""
    by: dict[str, list[Episode]] = defaultdict(list)
    for e in episodes:
        by[e.decoder].append(e)
    out = {}
    for dec, eps in sorted(by.items()):
        reqs = [r for e in eps for r in e.requests]
        plans = [r for r in reqs if r.plan_received is not None]
        out[dec] = {
            "episodes": len(eps), "requests": len(reqs), "plans": len(plans),
            "unanswered": sum(r.plan_received is None for r in reqs),
            "plan_ms": _mean([r.plan_ms for r in reqs]),
            "planner_ms": _mean([r.planner_ms for r in reqs]),
            "round_trip_ms": _mean([r.round_trip_ms for r in reqs]),
            "expert_ms": _mean([x for e in eps for x in e.segment_expert_ms]),
            "expert_wait_ms": _mean([r.expert_wait_ms for r in reqs]),
            "transport_ms": _mean([r.transport_ms for r in reqs]),
            "motion_ms": _mean([r.motion_ns / 1e6 for r in reqs if r.expert_done is not None]),
            # over requests that completed the round trip, so that the three parts add up to it (Fig. 4b)
            "complete": {k: _mean([getattr(r, k) for r in reqs if r.round_trip_ms is not None and r.sent])
                         for k in ("planner_ms", "transport_ms", "expert_wait_ms", "round_trip_ms")},
            "duty_pct": None if (d := _mean([e.duty for e in eps])) is None else 100 * d,
            "passes_mean": _mean([r.passes for r in plans]),
            "passes_max": max((r.passes for r in plans if r.passes is not None), default=None),
            "end_markers": sum(bool(r.ends_plan) for r in plans),
            "rejected": sum(e.rejected for e in eps),
            "holds": sum(e.holds for e in eps),
        }
    return out


def report(paths: Sequence[str | Path]) -> dict:
    """Everything the CLI prints, as plain data: per-bag episodes with their requests, and the summary."""
    eps = [load_episode(p) for p in paths]
    return {
        "summary": summarize(eps),
        "episodes": [{"bag": e.bag, "decoder": e.decoder, "duty_pct": None if e.duty is None else 100 * e.duty,
                      "duration_s": (e.end - e.start) / 1e9, "moving_s": e.moving_ns / 1e9,
                      "requests": [r.row() for r in e.requests], "segment_expert_ms": e.segment_expert_ms,
                      "rejected": e.rejected, "holds": e.holds, "raw_topics": e.raw_topics,
                      "unrecordable_topics": e.unrecordable_topics} for e in eps],
    }


def _f(x: float | None, fmt: str = "{:.1f}") -> str:
    return "-" if x is None else fmt.format(x)


def format_text(rep: dict, per_request: bool = True) -> str:
    lines = []
    for e in rep["episodes"]:
        lines.append(f"{e['bag']}: {e['decoder']}, {len(e['requests'])} requests over {e['duration_s']:.1f} s, "
                     f"duty {_f(e['duty_pct'])} %, {e['rejected']} rejected, {e['holds']} holds")
        for key, what in (("raw_topics", "recorded raw (no decodable definition)"),
                          ("unrecordable_topics", "not recorded (type not available)")):
            if e[key]:
                lines.append(f"  note: {what}: {', '.join(e[key])}")
        if per_request:
            lines.append(f"  {'request':>8} {'plan ms':>8} {'planner':>8} {'transp.':>8} {'expert':>8} "
                         f"{'round trip':>10} {'motion ms':>9} {'passes':>6} end rej")
            for r in e["requests"]:
                lines.append(f"  {r['request_id']:>8} {_f(r['plan_ms']):>8} {_f(r['planner_ms']):>8} "
                             f"{_f(r['transport_ms']):>8} {_f(r['expert_wait_ms']):>8} {_f(r['round_trip_ms']):>10} "
                             f"{_f(r['motion_ms']):>9} {_f(r['passes'], '{:d}'):>6} "
                             f"{'-' if r['ends_plan'] is None else 'yes' if r['ends_plan'] else 'no':>3} "
                             f"{'yes' if r['rejected'] else 'no':>3}")
    lines.append("")
    cols = [("decoder", 10), ("episodes", 8), ("requests", 8), ("Plan ms", 8), ("round trip ms", 13),
            ("expert ms", 9), ("transport ms", 12), ("Duty %", 7), ("passes mean/max", 15), ("end markers", 11),
            ("rejected", 8), ("holds", 5)]
    lines.append("  ".join(f"{c:>{w}}" for c, w in cols))
    for dec, s in rep["summary"].items():
        vals = [dec, str(s["episodes"]), str(s["requests"]), _f(s["plan_ms"]), _f(s["round_trip_ms"]),
                _f(s["expert_ms"]), _f(s["transport_ms"]), _f(s["duty_pct"]),
                f"{_f(s['passes_mean'])}/{_f(s['passes_max'], '{:d}')}", f"{s['end_markers']} / {s['plans']}",
                str(s["rejected"]), str(s["holds"])]
        lines.append("  ".join(f"{v:>{w}}" for v, (_, w) in zip(vals, cols, strict=True)))
    return "\n".join(lines)


def format_json(rep: dict) -> str:
    return json.dumps(rep, indent=2)
