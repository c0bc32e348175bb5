"""Co-located mode: the planner and executor nodes in one process, one executor, one model.

Both nodes keep their names, parameters and topics (so the stack looks the same on the graph); the
executor's expert shares the planner's weights (`Executor.sharing`) and, for the first segment of a
plan, the prefix K/V the planner computed for that plan, when the segment starts from the state the
plan was decoded from (within `prefix_state_tolerance`); otherwise it prefills afresh.

    ros2 run wayvla_bringup colocated --ros-args -p checkpoint:=... -p replan_mode:=overlap
Parameters are shared: the ones both nodes know (checkpoint, seed, ...) apply to both.
"""

from __future__ import annotations

import sys
import threading

import numpy as np
import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

from wayvla_executor_node.node import ExecutorNode
from wayvla_planner_node.node import PlannerNode
from wayvla_ros.fast_exit import exit_after, load_interruptibly
from wayvla_ros.params import ParameterError
from wayvla_ros.policy_factory import make_policies, resolve_cameras

PREFIX_STATE_TOLERANCE = 1e-3  # rad: the segment's measured start state vs the plan's observation state


class SharedPrefixes:
    """request_id -> the planner's prefix of that plan (kept for the last few plans)."""

    def __init__(self, keep: int = 4) -> None:
        self.keep = keep
        self._items: dict[int, object] = {}
        self._lock = threading.Lock()
        self.reused = self.recomputed = 0

    def put(self, request_id: int, prefix: object) -> None:
        with self._lock:
            self._items[request_id] = prefix
            for rid in sorted(self._items)[: -self.keep]:
                del self._items[rid]

    def get(self, request_id: int, state: np.ndarray) -> object | None:
        with self._lock:
            prefix = self._items.get(request_id)
        ps = getattr(prefix, "state", None)
        if ps is None or np.shape(ps) != np.shape(state) or np.max(np.abs(ps - state)) > PREFIX_STATE_TOLERANCE:
            self.recomputed += 1
            return None
        self.reused += 1
        return prefix


def build(args: list[str] | None = None) -> tuple[PlannerNode, ExecutorNode, SharedPrefixes]:
    # Parameters come from the command line (--ros-args -p ...); the model is created once from the
    # planner's checkpoint parameter, then handed to both nodes.
    planner_node = PlannerNode(policy=_Deferred(), name="planner")
    p = planner_node.params
    policies = load_interruptibly(lambda: make_policies(p["checkpoint"], ("planner", "executor"), p["profile"],
                                                        p["seed"], p["torch_threads"]), planner_node.context)
    planner_node.planner = policies["planner"]
    p["cameras"] = resolve_cameras(policies["planner"], p["cameras"])
    if hasattr(policies["planner"], "temperature"):
        policies["planner"].temperature = p["temperature"]
    if hasattr(policies["planner"], "value_bins"):
        policies["planner"].value_bins = p["value_bins"]
    planner_node._compile(p["planner_compile"])  # the shared model's decode passes (its expert: executor_node's)
    executor_node = ExecutorNode(policy=policies["executor"], name="executor")
    prefixes = SharedPrefixes()

    def on_decoded(request_id: int, plan: object, obs: object) -> None:
        prefix = getattr(policies["planner"], "last_prefix", None)
        if prefix is not None and obs is not None and getattr(prefix, "stamp_s", None) == obs.stamp_s:
            prefixes.put(request_id, prefix)

    planner_node.on_plan_decoded = on_decoded
    executor_node.prefix_for = prefixes.get
    return planner_node, executor_node, prefixes


class _Deferred:
    """Placeholder policy until the shared model is built (a plan request before that is not possible:
    the executor node, the only requester in this process, does not exist yet)."""

    deferred = True  # the planner node leaves its cameras to build(), which knows the model

    def plan(self, *a, **k):
        raise RuntimeError("co-located planner used before its model was loaded")


def main() -> None:
    exit_after(_run)


def _run() -> int:
    # rclpy's C-level handlers turn SIGINT and SIGTERM into a context shutdown (as wayvla_ros.run does)
    rclpy.init(args=sys.argv, signal_handler_options=SignalHandlerOptions.ALL)
    try:
        planner_node, executor_node, prefixes = build()
    except ParameterError as e:
        print(f"[FATAL] {e}", file=sys.stderr, flush=True)
        rclpy.try_shutdown()
        return 2
    except (KeyboardInterrupt, ExternalShutdownException):
        rclpy.try_shutdown()  # stopped while loading: a clean stop
        return 0
    executor = SingleThreadedExecutor()  # decoding and the expert have threads of their own (wayvla_ros.run)
    executor.add_node(planner_node)
    executor.add_node(executor_node)
    executor_node.get_logger().info("co-located with the planner: one model, shared first-segment prefix")
    try:
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        # printed, not logged: the context (and so /rosout) is already shut down here
        print(f"[executor] prefix K/V reused for {prefixes.reused} first segments, "
              f"recomputed for {prefixes.recomputed}", file=sys.stderr, flush=True)
        for n in (executor_node, planner_node):
            n.close()
        executor.shutdown(timeout_sec=1.0)
        for n in (executor_node, planner_node):
            n.destroy_node()
        rclpy.try_shutdown()
    return 0
