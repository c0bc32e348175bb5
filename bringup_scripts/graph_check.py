"""Wait until the named nodes are on the ROS graph and print who publishes and subscribes what."""

from __future__ import annotations

import sys
import time

import rclpy


def main(names: list[str], timeout: float = 60.0) -> int:
    rclpy.init()
    node = rclpy.create_node("wayvla_graph_check")
    deadline = time.monotonic() + timeout
    seen: set[str] = set()
    while time.monotonic() < deadline and not set(names) <= seen:
        rclpy.spin_once(node, timeout_sec=0.2)
        seen = {n for n, _ in node.get_node_names_and_namespaces()}
    missing = set(names) - seen
    if missing:
        print(f"graph check: nodes not seen within {timeout:.0f} s: {sorted(missing)}", file=sys.stderr)
        return 1
    time.sleep(1.0)
    for name in names:
        pubs = node.get_publisher_names_and_types_by_node(name, "/")
        subs = node.get_subscriber_names_and_types_by_node(name, "/")
        print(f"{name}: publishes {sorted(t for t, _ in pubs if not t.startswith('/rosout') and 'parameter' not in t)}")
        print(f"{' ' * len(name)}  subscribes {sorted(t for t, _ in subs if 'parameter' not in t)}")
    print(f"graph check: all of {names} are up and see each other")
    node.destroy_node()
    rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
