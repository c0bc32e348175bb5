"""`wayvla-telemetry`: latency and duty-cycle reports and timeline plots from recorded bags.

    wayvla-telemetry report BAG [BAG ...] [--json] [--summary]
    wayvla-telemetry timeline BAG [BAG ...] --out timeline.png
"""

from __future__ import annotations

import argparse
import sys

from wayvla_telemetry.bagfile import BagError


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="wayvla-telemetry", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    rp = sub.add_parser("report", help="per-request latencies and per-decoder means (paper Table 3A / Table 5)")
    rp.add_argument("bags", nargs="+", help="rosbag2 directories, one episode each")
    rp.add_argument("--json", action="store_true", help="print the full report as JSON")
    rp.add_argument("--summary", action="store_true", help="only the per-decoder table, no per-request rows")
    tp = sub.add_parser("timeline", help="Fig. 4(a) timeline and Fig. 4(b) mean request bars as a PNG")
    tp.add_argument("bags", nargs="+", help="rosbag2 directories; one timeline row per decoder")
    tp.add_argument("--out", required=True, help="PNG file to write")
    tp.add_argument("--seconds", type=float, default=0.0, help="show only the first S seconds (0 = all)")
    a = ap.parse_args(argv)
    try:
        if a.cmd == "report":
            from wayvla_telemetry.report import format_json, format_text, report
            rep = report(a.bags)
            print(format_json(rep) if a.json else format_text(rep, per_request=not a.summary))
        else:
            from wayvla_telemetry.timeline import plot_timeline
            path = plot_timeline(a.bags, a.out, seconds=a.seconds)
            print(f"wrote {path}")
    except BagError as e:
        print(f"wayvla-telemetry: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
