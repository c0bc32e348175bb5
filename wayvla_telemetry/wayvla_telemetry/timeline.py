"""Fig. 4 of the paper from bags: (a) per-request timelines on a common time axis, one row per decoder,
waiting split into planner / expert / transport and motion; (b) mean request and commanded-motion bars.
Definitions of the segments are those of `report` (its module docstring)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from wayvla_telemetry.bagfile import BagError  # noqa: E402
from wayvla_telemetry.report import Episode, load_episode, summarize  # noqa: E402

COLORS = {"planner": "#d95f02", "expert": "#7570b3", "transport": "#1b9e77", "motion": "#4a90d9"}
LABELS = {"block_ar": "Block-AR", "token_ar": "Token-AR"}


def _request_segments(ep: Episode) -> list[tuple[str, int, int]]:
    """(kind, start ns, end ns) of each request's waiting, split into its parts."""
    segs = []
    for r in ep.requests:
        if r.sent is None or r.plan_received is None or r.decode_end is None:
            continue
        planner_end = r.decode_end + round(r.injected_ms * 1e6)
        segs.append(("planner", r.sent, planner_end))
        segs.append(("transport", planner_end, r.plan_received))
        if r.expert_done is not None:
            segs.append(("expert", r.plan_received, r.expert_done))
    return [s for s in segs if s[2] > s[1]]


def plot_timeline(bags: Sequence[str | Path], out: str | Path, seconds: float = 0.0) -> Path:
    """Write the two-panel figure to `out` (PNG); one timeline row per decoder (its first bag)."""
    eps = [load_episode(b) for b in bags]
    rows: dict[str, Episode] = {}
    for e in eps:
        rows.setdefault(e.decoder, e)
    summary = summarize(eps)
    order = sorted(rows, key=lambda d: (d != "token_ar", d))  # the slow decoder on top, as in the paper
    span = max((e.end - e.start) / 1e9 for e in rows.values())
    span = min(span, seconds) if seconds > 0 else span

    fig, (ax, bx) = plt.subplots(2, 1, figsize=(12, 2.2 + 1.3 * len(order) + 0.9 * len(summary)),
                                 gridspec_kw={"height_ratios": [1.2 * len(order), 0.8 * len(summary) + 0.4]})
    for i, dec in enumerate(order):
        e = rows[dec]
        y = len(order) - 1 - i
        for kind, a, b in _request_segments(e):
            ax.broken_barh([((a - e.start) / 1e9, (b - a) / 1e9)], (y + 0.5, 0.4), color=COLORS[kind], lw=0)
        ax.broken_barh([((a - e.start) / 1e9, (b - a) / 1e9) for a, b in e.moving_intervals], (y + 0.1, 0.4),
                       color=COLORS["motion"], lw=0)
        duty = "-" if e.duty is None else f"{100 * e.duty:.0f}%"
        ax.text(span * 1.005, y + 0.5, f"duty {duty}", va="center", fontsize=9)
    ax.set_yticks([len(order) - 1 - i + 0.5 for i in range(len(order))],
                  [f"{LABELS.get(d, d)}\nwaiting / motion" for d in order])
    ax.set_ylim(0, len(order))
    ax.set_xlim(0, span)
    ax.set_xlabel("time since first request (s)")
    ax.set_title("(a) request timeline: waiting (planner / expert / transport) above, commanded motion below",
                 fontsize=10, loc="left")
    ax.legend(handles=[Patch(color=c, label=k) for k, c in COLORS.items()], loc="upper center", ncol=4,
              bbox_to_anchor=(0.5, -0.32), frameon=False, fontsize=9)
    ax.grid(axis="x", alpha=0.3)

    decs = sorted(summary, key=lambda d: (d != "token_ar", d))
    labels, y = [], 0.0
    for dec in decs:
        s = summary[dec]
        c = s["complete"]
        parts = [("planner", c["planner_ms"]), ("expert", c["expert_wait_ms"]), ("transport", c["transport_ms"])]
        left = 0.0
        for kind, ms in parts:
            if ms:
                bx.barh(y + 0.22, ms, left=left, height=0.4, color=COLORS[kind])
                left += ms
        bx.text(left, y + 0.22, f"  round trip {left:.0f} ms (planner {c['planner_ms'] or 0:.0f}, "
                f"expert {c['expert_wait_ms'] or 0:.0f}, transport {c['transport_ms'] or 0:.0f})", va="center",
                fontsize=8)
        if s["motion_ms"]:
            bx.barh(y - 0.22, s["motion_ms"], height=0.4, color=COLORS["motion"])
            bx.text(s["motion_ms"], y - 0.22, f"  motion {s['motion_ms']:.0f} ms", va="center", fontsize=8)
        labels.append((y, f"{LABELS.get(dec, dec)}\n({s['requests']} requests)"))
        y -= 1.0
    bx.set_yticks([p for p, _ in labels], [t for _, t in labels])
    xmax = max([1.0] + [s["complete"]["round_trip_ms"] or 0 for s in summary.values()]
               + [s["motion_ms"] or 0 for s in summary.values()])
    bx.set_xlim(0, xmax * 1.6)
    bx.set_xlabel("mean per request (ms)")
    bx.set_title("(b) mean request and commanded-motion durations", fontsize=10, loc="left")
    bx.grid(axis="x", alpha=0.3)
    fig.tight_layout()
    out = Path(out)
    if out.suffix.lower() != ".png":
        raise BagError(f"--out {out}: the timeline is written as PNG; give a path ending in .png")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out
