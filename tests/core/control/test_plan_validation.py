"""Plan validation: every malformed plan is rejected with a reason that names what is wrong."""

from __future__ import annotations

import numpy as np
import pytest

from tests.support.fakes import GRIPPERS, LIMITS, NAMES, PROFILE, plan_msg
from wayvla_core.control.validation import PlanLimits, PlanRejected, validate_plan

PL = PlanLimits(PROFILE.config_names, PROFILE.gripper_names, LIMITS.position_lo[:14], LIMITS.position_hi[:14])
Q = np.linspace(-0.5, 0.5, 14)


def test_a_valid_plan_is_accepted_and_reordered_to_the_profile_order() -> None:
    perm = np.random.default_rng(0).permutation(14)
    msg = plan_msg([Q[perm], Q[perm] * 0.5], [5, 32], ends=True, names=[NAMES[i] for i in perm],
                   grippers=GRIPPERS[::-1], closed=[[True, False], [False, False]])
    plan = validate_plan(msg, PL)
    assert plan.ends and [w.duration for w in plan.waypoints] == [5, 32]
    assert np.allclose(plan.waypoints[0].q, Q) and np.allclose(plan.waypoints[1].q, Q * 0.5)
    assert plan.waypoints[0].gripper_closed.tolist() == [False, True]  # back in left/right order


def test_an_empty_plan_is_valid() -> None:
    assert validate_plan(plan_msg([], [], ends=True), PL).waypoints == []


@pytest.mark.parametrize(("msg", "words"), [
    (plan_msg([Q], [5], names=NAMES[:13]), "joint_names"),
    (plan_msg([Q], [5], names=NAMES[:13] + ["elbow"]), "joint_names"),
    (plan_msg([Q], [5], grippers=["left_gripper"]), "gripper_names"),
    (plan_msg([Q[:13]], [5]), "13 joint values"),
    (plan_msg([np.where(np.arange(14) == 3, np.nan, Q)], [5]), "non-finite"),
    (plan_msg([np.where(np.arange(14) == 0, np.inf, Q)], [5]), "non-finite"),
    (plan_msg([np.where(np.arange(14) == 1, 2.5, Q)], [5]), "left_joint_2"),
    (plan_msg([Q], [0]), "duration 0"),
    (plan_msg([Q], [33]), "duration 33"),
    (plan_msg([Q] * 8, [5] * 8), "at most K = 7"),
    (plan_msg([Q], [5], closed=[[True]]), "gripper flags"),
])
def test_malformed_plans_are_rejected_with_a_reason(msg, words: str) -> None:
    with pytest.raises(PlanRejected, match=words.replace("(", r"\(")):
        validate_plan(msg, PL)
