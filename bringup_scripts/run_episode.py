"""run_episode.py [--timeout S] [--startup-timeout S] [--stack-pid PID] [--result JSON]: follow the running sim task
until it succeeds or its step budget is spent (polling /sim/task_status), printing progress; writes the outcome as
JSON.

The episode starts when the stack is up: at the executor's first state the task is reset to its own task and seed
(/sim/reset), so the sim time spent while the models load (long on a loaded machine) costs no step budget, and the
wall-clock limit starts then; the wait for the executor is bounded by --startup-timeout (--no-reset keeps the sim's
clock running from its start). With --stack-pid (the process that runs the stack, e.g. sim_stack.sh), the wait and the
episode end as soon as that process is gone: a node that failed to start stops the stack, and nothing waits for it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import rclpy
from rclpy.qos import qos_profile_sensor_data

from wayvla_msgs.msg import ExecutorState
from wayvla_msgs.srv import ResetTask, TaskStatus
from wayvla_ros.processes import running


def call(node, client, request, timeout_s: float = 10.0):
    fut = client.call_async(request)
    deadline = time.monotonic() + timeout_s
    while not fut.done() and time.monotonic() < deadline:
        rclpy.spin_once(node, timeout_sec=0.1)
    return fut.result()


def restart_task(node) -> bool:
    """Reset the sim to the task and seed it runs: the episode's steps count from now."""
    st = call(node, node.create_client(TaskStatus, "/sim/task_status"), TaskStatus.Request())
    reset = node.create_client(ResetTask, "/sim/reset")
    if st is None or not reset.wait_for_service(timeout_sec=10.0):
        print("run_episode: the sim bridge did not answer /sim/task_status or /sim/reset", file=sys.stderr)
        return False
    res = call(node, reset, ResetTask.Request(task=st.task, seed=st.seed))
    if res is None or not res.success:
        print(f"run_episode: resetting {st.task}/{st.seed} failed: {res.message if res else 'no answer'}",
              file=sys.stderr)
        return False
    print(f"run_episode: {st.task}/{st.seed} reset; the episode starts now", flush=True)
    return True


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--timeout", type=float, default=300.0, help="wall-clock limit, s")
    ap.add_argument("--startup-timeout", type=float, default=180.0,
                    help="wall-clock limit for the executor's first state, s")
    ap.add_argument("--no-reset", action="store_true", help="do not reset the task when the executor is up")
    ap.add_argument("--stack-pid", type=int, help="stop waiting when this process (the stack's) is gone")
    ap.add_argument("--result", type=Path, help="write the outcome here as JSON")
    a = ap.parse_args()

    def stack_gone() -> bool:
        return a.stack_pid is not None and not running(a.stack_pid)

    rclpy.init()
    node = rclpy.create_node("run_episode")
    cli = node.create_client(TaskStatus, "/sim/task_status")
    states: list[ExecutorState] = []
    node.create_subscription(ExecutorState, "/wayvla/executor_state", states.append, qos_profile_sensor_data)
    outcome = {"success": False, "reason": "no answer from /sim/task_status"}
    last_print = -10.0
    try:
        t_start = time.monotonic()
        while not cli.wait_for_service(timeout_sec=0.5):
            if stack_gone():
                print(f"run_episode: the stack (pid {a.stack_pid}) stopped before the sim was up: a node failed to "
                      "start; see the logs in the run directory", file=sys.stderr)
                return 1
            if time.monotonic() - t_start > 60.0:
                print("run_episode: /sim/task_status did not appear within 60 s", file=sys.stderr)
                return 1
        t_start = time.monotonic()
        while not states and time.monotonic() - t_start < a.startup_timeout:
            rclpy.spin_once(node, timeout_sec=0.1)
            if stack_gone():
                print(f"run_episode: the stack (pid {a.stack_pid}) stopped before the executor was up: a node failed "
                      "to start; see the logs in the run directory", file=sys.stderr)
                return 1
        if not states:
            print(f"run_episode: no /wayvla/executor_state within {a.startup_timeout:.0f} s (is the executor up? "
                  "see its log)", file=sys.stderr)
            return 1
        print(f"run_episode: the executor is up after {time.monotonic() - t_start:.1f} s", flush=True)
        if not a.no_reset and not restart_task(node):
            return 1
        t0 = time.monotonic()
        while time.monotonic() - t0 < a.timeout:
            fut = cli.call_async(TaskStatus.Request())
            deadline = time.monotonic() + 5.0
            while not fut.done() and time.monotonic() < deadline:
                rclpy.spin_once(node, timeout_sec=0.1)
            st = fut.result()
            if st is not None:
                outcome = {"task": st.task, "seed": st.seed, "success": bool(st.success), "steps": int(st.steps),
                           "step_budget": int(st.step_budget), "sim_time_s": round(st.sim_time, 2),
                           "wall_time_s": round(time.monotonic() - t0, 1)}
                # the step at which the task was first solved (the bridge latches it): polled every 0.5 s, the
                # verdict must not count a success reached after the budget
                first = dict(kv.split("=", 1) for kv in st.message.split() if "=" in kv).get("first_success_step")
                # -1 (not solved yet) is not a digit string: then only a success seen now counts, at this step
                first = int(first) if first and first.isdigit() else (st.steps if st.success else None)
                outcome["first_success_step"] = first
                if first is not None:
                    within = not st.step_budget or first <= st.step_budget
                    outcome["success"] = within
                    outcome["reason"] = "success" if within else f"solved after the step budget (step {first})"
                    break
                if st.step_budget and st.steps >= st.step_budget:
                    outcome["reason"] = "step budget spent"
                    break
                if time.monotonic() - last_print >= 5.0:
                    last_print = time.monotonic()
                    print(f"episode: {st.task}/{st.seed} step {st.steps}/{st.step_budget}", flush=True)
            if stack_gone():
                outcome["reason"] = "the stack stopped during the episode (a process exited: see the run's logs)"
                break
            time.sleep(0.5)
        else:
            outcome["reason"] = f"wall-clock limit of {a.timeout:.0f} s"
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    print(f"episode: {outcome.get('reason')}: success={outcome['success']} "
          f"after {outcome.get('steps', '?')} of {outcome.get('step_budget', '?')} steps")
    if a.result:
        a.result.write_text(json.dumps(outcome, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
