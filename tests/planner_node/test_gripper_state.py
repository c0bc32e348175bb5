"""The policy reads the *commanded* gripper state, as it was trained (data.windows.current_gripper): a gripper
closed on an object is held open by it and measures wider than the closed threshold, so thresholding the
measured width told the planner "open" while the arm carried the pepper (45 % of the planner's first waypoints
had the wrong gripper on the scripted expert's own trajectory, 4 % with the commanded state)."""

from __future__ import annotations

import numpy as np
import pytest
from rclpy.executors import SingleThreadedExecutor
from sensor_msgs.msg import Image, JointState

from tests.support.ros_helpers import ros_test_node
from wayvla_core.profiles import get_profile
from wayvla_core.types import Observation
from wayvla_msgs.msg import PlanRequest
from wayvla_ros.qos import RELIABLE, SENSOR
from wayvla_ros.standin_policy import ScriptedExecutor, ScriptedPlanner

PROFILE = get_profile("dual_arm")
N = PROFILE.n_config


class RecordingPlanner(ScriptedPlanner):
    def __init__(self) -> None:
        super().__init__("dual_arm")
        self.seen: list[Observation] = []

    def plan(self, observation: Observation, instruction: str | None = None, decoder: str = "block_ar"):
        self.seen.append(observation)
        return super().plan(observation, instruction, decoder)


def _joint_state(widths: list[float]) -> JointState:
    return JointState(name=list(PROFILE.joint_names), position=[0.0] * N + widths)


@pytest.mark.integration
def test_the_planner_node_reads_the_gripper_state_from_the_commands() -> None:
    from wayvla_planner_node.node import PlannerNode

    holding = 0.06  # a closed gripper on a 6 cm object: wider than the 0.0425 m closed threshold
    with ros_test_node() as (n, _env):
        policy = RecordingPlanner()
        planner = PlannerNode(policy=policy, context=n.context)
        ex = SingleThreadedExecutor(context=n.context)
        ex.add_node(n)
        ex.add_node(planner)
        js_pub = n.create_publisher(JointState, "/joint_states", SENSOR)
        cmd_pub = n.create_publisher(JointState, "/wayvla/joint_command", RELIABLE)
        req_pub = n.create_publisher(PlanRequest, "/wayvla/plan_request", RELIABLE)
        img = Image(height=8, width=8, encoding="rgb8", step=24, data=bytes(8 * 8 * 3))
        img_pubs = [n.create_publisher(Image, f"/camera/{c}/image_raw", SENSOR) for c in ("external", "left_wrist")]

        def ask(rid: int, command: list[float] | None) -> Observation:
            before = len(policy.seen)
            for _ in range(200):
                js_pub.publish(_joint_state([holding, holding]))
                for p in img_pubs:
                    p.publish(img)
                if command is not None:
                    cmd_pub.publish(_joint_state(command))
                ex.spin_once(timeout_sec=0.02)
                ok = planner.observation("x")[0] is not None
                if ok and (command is None or planner.commanded_gripper() is not None):
                    break
            req_pub.publish(PlanRequest(request_id=rid))
            for _ in range(300):
                ex.spin_once(timeout_sec=0.02)
                if len(policy.seen) > before:
                    return policy.seen[-1]
            raise AssertionError("the planner node answered no request")

        try:
            # before any command: the measured widths decide (both read open)
            first = ask(1, None)
            assert first.gripper_closed is None
            # the executor commands the left gripper closed (it closed on an object), the right open
            obs = ask(2, [0.0, PROFILE.gripper_open_width])
        finally:
            planner.close()
            ex.remove_node(planner)
            planner.destroy_node()
    assert list(obs.gripper_closed) == [True, False]
    assert list(PROFILE.gripper_closed(obs.state[N:])) == [False, False]  # what the old reading would have said


def test_the_planner_prefix_encodes_the_commanded_gripper_state() -> None:
    from wayvla_core.policy import Planner, random_init

    planner = Planner(random_init("tiny", "dual_arm"))
    pm = planner.model.planner
    img = np.zeros((56, 56, 3), np.uint8)
    state = np.concatenate([np.zeros(N), [0.06, 0.06]])
    images = {c: img for c in planner.model.cfg.cameras}
    measured = pm.prepare([planner._observation(Observation(images, state, "x"), None)]).state_ids[0]
    told = Observation(images, state, "x", gripper_closed=np.array([True, False]))
    commanded = pm.prepare([planner._observation(told, None)]).state_ids[0]
    tok = pm.tok
    grip = slice(1 + N, 1 + N + PROFILE.n_gripper)
    assert measured[grip].tolist() == [tok.gripper_open_id] * 2
    assert commanded[grip].tolist() == [tok.gripper_closed_id, tok.gripper_open_id]
    with pytest.raises(ValueError, match="gripper_closed"):
        planner.plan(Observation(images, state, "x", gripper_closed=np.array([True])))


def test_while_the_arm_carries_the_pepper_the_policy_is_told_the_gripper_is_closed() -> None:
    """In wayvla-eval the planner and the expert get the command in force: the oracle plan, executed, closes the
    left gripper on the pepper; it then measures open by the width threshold, and the policy is told closed."""
    from wayvla_core.policy import Planner, random_init
    from wayvla_sim.rollout import EpisodeRunner, RolloutConfig, interpolate_actions

    class RecordingExecutor(ScriptedExecutor):
        horizon = PROFILE.max_duration

        def __init__(self) -> None:
            super().__init__("dual_arm")
            self.seen: list[Observation] = []
            import torch

            self.generator = torch.Generator()

        def actions(self, observation, instruction, state, waypoint, **kw):
            self.seen.append(observation)
            return interpolate_actions(state, waypoint, self.horizon, PROFILE)

    executor = RecordingExecutor()
    runner = EpisodeRunner(Planner(random_init("tiny", "dual_arm")), executor,
                           RolloutConfig(planner="scripted", step_budget=330, image_size=64))
    runner.run("pepper_banana", 1000)
    held = [o for o in executor.seen if o.gripper_closed is not None and o.gripper_closed[0]
            and not PROFILE.gripper_closed(o.state[N:])[0]]
    assert held, "the left gripper never held the pepper in 330 steps of the oracle plan"
