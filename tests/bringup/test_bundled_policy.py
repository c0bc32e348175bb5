"""The bundled default checkpoint loads, plans a valid plan on a simulated observation, and `make demo`'s
pieces run end to end in a shortened form (one short recorded episode, no success required)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
import pytest

from wayvla_core.checkpoint import read_config
from wayvla_core.control.validation import PlanLimits, validate_plan
from wayvla_core.policy import Executor, Planner
from wayvla_core.profiles import get_profile
from wayvla_core.types import Observation
from wayvla_ros.plan_msgs import plan_to_msg
from wayvla_core.policy_spec import default_checkpoint
from wayvla_sim.sim import DualArmSim

ROOT = Path(__file__).resolve().parents[2]


def test_bundled_checkpoint_is_the_trained_block_ar_ngm_policy() -> None:
    ckpt = default_checkpoint()
    assert ckpt is not None and ckpt == ROOT / "wayvla_core" / "wayvla_core" / "checkpoints" / "default"
    cfg = read_config(ckpt)
    meta = cfg["metadata"]
    assert (meta["decoder"], meta["conditioning"], meta["config"]) == ("block_ar", "ngm", "small")
    assert meta["git_revision"]
    # trained by wayvla-train, or the mean of such runs (wayvla-average: each run's own command kept)
    runs = meta["averaged_from"] if meta["command"].startswith("wayvla-average ") else [meta]
    assert runs and all(r["command"].startswith("wayvla-train ") for r in runs)
    assert all("--decoder block_ar" in r["command"] and "--conditioning ngm" in r["command"] for r in runs)
    assert cfg["dtype"] == "float16"
    assert "/work/" not in json.dumps(meta)  # committed: no paths of the machine it was trained on
    assert (ckpt / "model.safetensors").stat().st_size < 12 * 2**20


def test_bundled_policy_plans_a_valid_plan_and_actions_within_limits() -> None:
    ckpt = default_checkpoint()
    planner = Planner.from_checkpoint(ckpt)
    executor = Executor.sharing(planner)
    prof = get_profile("dual_arm")
    sim = DualArmSim(image_size=224, cameras=("external", "left_wrist"))
    instruction = sim.reset("pepper_banana", sim.task.eval_seeds[0])
    state = sim.joint_positions()
    obs = Observation(images={c: sim.render(c) for c in ("external", "left_wrist")}, state=state,
                      instruction=instruction)
    plan = planner.plan(obs, instruction, decoder="block_ar")
    assert plan.backbone_passes <= 8 and 1 <= len(plan.waypoints) <= 7
    lim = prof.limits()
    msg = plan_to_msg(plan, 1, prof.config_names, prof.gripper_names, stamp_s=0.0)
    checked = validate_plan(msg, PlanLimits(prof.config_names, prof.gripper_names,
                                            lim.position_lo[:14], lim.position_hi[:14]))
    assert len(checked.waypoints) == len(plan.waypoints)
    actions = executor.actions(obs, instruction, state, plan.waypoints[0])
    assert actions.shape == (32, 16) and np.isfinite(actions).all()
    sim.close()


@pytest.mark.integration
def test_demo_runs_a_short_recorded_episode_and_reports(tmp_path: Path) -> None:
    out = subprocess.run([str(ROOT / "bringup_scripts" / "demo.sh"), "--timeout", "12"], capture_output=True,
                         text=True, timeout=240, stdin=subprocess.DEVNULL, cwd=ROOT)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    text = out.stdout
    assert "policy wayvla_core/wayvla_core/checkpoints/default" in text
    assert "Plan ms" in text and "Duty %" in text and "block_ar" in text
    bag = ROOT / text.split("demo: bag ")[1].split(",")[0]
    assert (bag / "metadata.yaml").is_file() and (bag / "timeline.png").stat().st_size > 10_000
    assert "success=" in text
