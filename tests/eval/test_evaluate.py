"""Closed-loop evaluation (wayvla-eval) on a random-init tiny policy: short episodes, no success required."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.support.ros_helpers import child_pids
from wayvla_eval.evaluate import EpisodeRunner, RolloutConfig, approach_summary, load_policy, main

torch.set_num_threads(1)
TASK, BUDGET = "pepper_banana", 70
FIELDS = {"task", "seed", "success", "failure", "steps", "plans", "segments", "plans_rejected", "nan_actions",
          "max_command_step_ratio", "commands_out_of_limits", "wall_s", "duty_cycle"}


@pytest.fixture(scope="module")
def policy():
    return load_policy("random:tiny")


def recording(executor):
    """Wrap Executor.actions to record (state, waypoint) of every segment."""
    calls, orig = [], executor.actions

    def actions(obs, instruction, state, wp, **kw):
        calls.append((np.asarray(state).copy(), wp))
        return orig(obs, instruction, state, wp, **kw)

    executor.actions = actions
    return calls


def test_episode_runs_within_limits_and_replans_after_the_plan(policy):
    planner, executor, _ = policy
    runner = EpisodeRunner(planner, executor, RolloutConfig(step_budget=BUDGET))
    calls = recording(executor)
    try:
        r = runner.run(TASK, 1000)
    finally:
        del executor.actions
    assert FIELDS <= set(r)
    assert r["steps"] == BUDGET and r["failure"] == "timeout" and not r["success"]
    assert r["plans"] >= 1 and r["segments"] >= 2
    assert r["commands_out_of_limits"] == 0 and r["unsafe_commands_refused"] == 0
    assert 0 < r["max_command_step_ratio"] <= 1.01  # the arms moved, never faster than the velocity limit
    # replan=plan: one plan, its segments executed in turn, each from the measured state (not the plan's targets)
    assert r["segments"] > r["plans"]
    assert r["prefix_reused"] == r["plans"]  # each plan's first segment reuses the planner's prefill
    states = [s for s, _ in calls]
    assert not np.allclose(states[0], states[1])
    # progress diagnostics: a random policy in 70 ticks grasps nothing; the TCPs start well away from the objects
    assert r["stages"] == {"pepper grasped": False, "pepper at target": False, "pepper released": False,
                           "banana grasped": False, "banana at target": False, "banana released": False}
    assert all(0.05 < d < 1.0 for d in r["closest_tcp_m"].values()), r["closest_tcp_m"]


def test_receding_horizon_and_endpoint_erasure(policy):
    planner, executor, _ = policy
    runner = EpisodeRunner(planner, executor, RolloutConfig(replan="receding", erase_endpoint=True, step_budget=BUDGET))
    calls = recording(executor)
    try:
        r = runner.run(TASK, 1001)
    finally:
        del executor.actions
    assert r["segments"] >= 2 and r["plans"] >= r["segments"]  # receding: one segment per plan
    for state, wp in calls:  # q~_i := s_i on every segment
        np.testing.assert_allclose(wp.q, state[:14])


@pytest.mark.parametrize("task", ["pepper_banana", "pepper_swap", "shelf_placement"])
def test_the_oracle_plan_executed_by_interpolation_solves_the_task(policy, task):
    # Perfect plans (the scripted expert's waypoints) through the executor's controller, ruckig smoother and
    # plan validation, with each segment a straight line to its waypoint: the execution path itself must be able
    # to solve every task. (With the old smoother, which lagged the action stream by up to 0.15 rad, this failed.)
    planner, executor, _ = policy
    runner = EpisodeRunner(planner, executor, RolloutConfig(planner="scripted", executor="interpolate"))
    calls = recording(executor)
    try:
        r = runner.run(task, 1000)
    finally:
        del executor.actions
    assert r["success"] and r["failure"] is None, (r["stages"], r["closest_tcp_m"], r["holds"])
    assert calls == [] and r["plans_rejected"] == 0 and r["holds"] == 0  # no expert, no hold, every plan valid
    assert r["commands_out_of_limits"] == 0 and r["max_command_step_ratio"] <= 1.01
    assert r["mean_backbone_passes"] == 0.0 and r["waypoints"] >= 30
    # each arm came closest to the object the expert's plan gives it (shelf_placement: not the distractor)
    wanted = [a["expert"] for a in r["approach"].values()]
    assert all(wanted) and len(set(wanted)) == 2, r["approach"]
    assert all(a["closest"] == a["expert"] and a["closest_m"] < 0.03 for a in r["approach"].values()), r["approach"]


def test_the_oracle_goes_on_from_the_first_waypoint_not_executed(policy):
    # receding horizon runs one segment per plan: the oracle's next plan starts at the following waypoint
    planner, executor, _ = policy
    cfg = RolloutConfig(replan="receding", planner="scripted", executor="interpolate")
    runner = EpisodeRunner(planner, executor, cfg)
    ran, submit = [], runner._submit
    runner._submit = lambda job: (ran.append(job.waypoint), submit(job))[1]
    r = runner.run(TASK, 1000)
    assert r["success"], (r["stages"], r["closest_tcp_m"])
    oracle = runner._oracle
    assert len(ran) == r["segments"] >= 20 and r["plans"] >= len(ran)
    for got, want in zip(ran, oracle, strict=False):  # the oracle's waypoints in order, none skipped or repeated
        assert got.duration == want.duration and np.array_equal(got.q, want.q)


def test_the_ablations_are_named_in_the_report(capsys):
    assert main(["--checkpoint", "random:tiny", "--task", TASK, "--seeds", "1", "--workers", "1", "--step-budget", "20",
                 "--planner", "scripted", "--executor", "interpolate"]) == 0
    assert "planner=scripted, executor=interpolate" in capsys.readouterr().out
    with pytest.raises(ValueError, match="planner must be one of"):
        RolloutConfig(planner="oracle")
    with pytest.raises(ValueError, match="executor must be one of"):
        RolloutConfig(executor="linear")


def test_failure_kinds(policy):
    planner, executor, _ = policy
    runner = EpisodeRunner(planner, executor, RolloutConfig(step_budget=40))
    orig_plan = planner.plan

    def bad_plan(obs, *a, **k):  # a plan whose first waypoint is far outside the joint limits
        p = orig_plan(obs, *a, **k)
        p.waypoints[0].q = p.waypoints[0].q + 50.0
        return p

    planner.plan = bad_plan
    try:
        r = runner.run(TASK, 1002)
    finally:
        del planner.plan
    assert r["failure"] == "invalid_plan" and r["plans_rejected"] >= 1 and r["segments"] == 0
    executor.actions = lambda *a, **k: np.full((32, 16), np.nan)
    runner.cfg = RolloutConfig(step_budget=15)
    try:
        r = runner.run(TASK, 1002)
    finally:
        del executor.actions
    assert r["failure"] == "nan_action" and r["nan_actions"] >= 1 and r["commands_out_of_limits"] == 0

    def sim_fails(n):
        raise RuntimeError("physics exploded")

    runner.sim.step = sim_fails
    try:
        r = runner.run(TASK, 1002)
    finally:
        del runner.sim.step
    assert r["failure"] == "sim_error" and "physics exploded" in r["errors"][-1]

    def boom(*a, **k):
        raise RuntimeError("planner crashed")

    planner.plan = boom
    try:
        r = runner.run(TASK, 1002)
    finally:
        del planner.plan
    assert r["failure"] == "policy_error" and "planner crashed" in r["errors"][0]


def test_cli_reports_success_rate_and_failures(capsys):
    # two worker processes (spawned), results back in seed order
    assert main(["--checkpoint", "random:tiny", "--task", TASK, "--seeds", "2", "--step-budget", "40",
                 "--workers", "2", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["mode"] == "in_process" and rep["policy"]["conditioning"] == "ngm"
    s = rep["summary"][TASK]
    assert s["episodes"] == 2 and s["successes"] + sum(s["failures"].values()) == 2
    assert [e["seed"] for e in rep["episodes"]] == [1000, 1001]
    assert main(["--checkpoint", "random:tiny", "--task", TASK, "--seeds", "1", "--step-budget", "30",
                 "--workers", "1"]) == 0
    text = capsys.readouterr().out
    assert "path: in-process" in text and "success 0/1" in text and text.strip().endswith("%")
    assert "sub-goals reached: pepper grasped 0/1" in text and "closest TCP (median): pepper " in text


def test_tuning_seeds_and_inference_settings_are_the_ones_asked_for(capsys):
    from wayvla_eval import evaluate

    assert main(["--checkpoint", "random:tiny", "--task", TASK, "--seeds", "2", "--seed-start", "9000",
                 "--step-budget", "10", "--workers", "1", "--denoise-steps", "3", "--waypoint-pull", "0.5",
                 "--temperature", "0.7", "--expert-samples", "3", "--value-bins", "median", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert [e["seed"] for e in rep["episodes"]] == [9000, 9001] and rep["config"]["denoise_steps"] == 3
    w = evaluate._WORKER  # the worker's expert integrates with 3 Euler steps, its planner samples at 0.7
    assert (w.executor.steps, w.executor.waypoint_pull, w.planner.temperature, w.executor.samples) == (3, 0.5, 0.7, 3)
    assert w.planner.value_bins == "median" and rep["config"]["value_bins"] == "median"
    with pytest.raises(SystemExit, match="miss pepper_banana's evaluation seeds 1000..1049"):
        main(["--checkpoint", "random:tiny", "--task", TASK, "--seeds", "5", "--seed-start", "996"])
    with pytest.raises(ValueError, match="denoise_steps must be >= 1"):
        RolloutConfig(denoise_steps=0)
    with pytest.raises(ValueError, match="waypoint_pull must be in"):
        RolloutConfig(waypoint_pull=2.0)
    with pytest.raises(ValueError, match="temperature must be in"):
        RolloutConfig(temperature=-1.0)
    with pytest.raises(ValueError, match="expert_samples must be in 1..64"):
        RolloutConfig(expert_samples=0)
    with pytest.raises(ValueError, match="value_bins must be one of"):
        RolloutConfig(value_bins="mean")


def test_onnx_inference_plays_the_eager_episode(capsys):
    from wayvla_eval import evaluate

    runs = {}
    for mode in ("eager", "onnx"):
        assert main(["--checkpoint", "random:tiny", "--task", TASK, "--seeds", "1", "--step-budget", "40",
                     "--workers", "1", "--compile", mode, "--json"]) == 0
        runs[mode] = json.loads(capsys.readouterr().out)
    w = evaluate._WORKER  # the onnx run's prefill, planner passes and expert step ran through ONNX Runtime
    assert w.planner.compile_status.startswith("ONNX Runtime for the prefill, "), w.planner.compile_status
    assert "; ONNX Runtime for 19-token passes" in w.planner.compile_status, w.planner.compile_status
    assert w.executor.compile_status.startswith("ONNX Runtime for x (1, "), w.executor.compile_status
    assert "; ONNX Runtime for the prefill" in w.executor.compile_status, w.executor.compile_status
    assert runs["onnx"]["config"]["compile"] == "onnx"
    eager, onnx = runs["eager"]["episodes"][0], runs["onnx"]["episodes"][0]
    # within float rounding: the same plans, the same commands, so the same episode
    for k in ("steps", "plans", "segments", "max_command_step_ratio", "closest_tcp_m", "stages"):
        assert onnx[k] == pytest.approx(eager[k], abs=1e-4), k
    with pytest.raises(ValueError, match=r"compile must be one of \('eager', 'onnx'\)"):
        RolloutConfig(compile="loop")


def test_bad_arguments_are_explained(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit, match="unknown task"):
        main(["--checkpoint", "random:tiny", "--task", "nope", "--seeds", "1"])
    with pytest.raises(SystemExit, match="--seeds must be"):
        main(["--checkpoint", "random:tiny", "--task", TASK, "--seeds", "51"])
    with pytest.raises(SystemExit) as e:
        main(["--checkpoint", "/nonexistent", "--task", TASK, "--seeds", "1"])
    assert e.value.code == 2 and "--checkpoint: policy '/nonexistent' is not a checkpoint directory" in \
        capsys.readouterr().err


def test_sub_goals_that_differ_by_seed_are_counted_over_the_episodes_that_have_them(capsys):
    """shelf_placement picks two of its three blocks per seed: each block's sub-goals are reported out of the
    episodes that ask for it (a summary keyed by the first episode's blocks crashed the whole evaluation)."""
    assert main(["--checkpoint", "random:tiny", "--task", "shelf_placement", "--seeds", "6", "--step-budget", "2",
                 "--workers", "1", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    s = rep["summary"]["shelf_placement"]
    asked = [k for e in rep["episodes"] for k in e["stages"] if k.endswith(" grasped")]
    assert len(set(asked)) == 3, asked  # these seeds do not all ask for the same two blocks
    assert sum(s["stages_of"][k] for k in s["stages_of"] if k.endswith(" grasped")) == 2 * 6
    assert all(s["stages"][k] <= s["stages_of"][k] for k in s["stages"])
    assert set(s["closest_tcp_m_median"]) == {k.removesuffix(" grasped") for k in asked}


def test_approaches_are_counted_by_the_object_each_arm_came_closest_to() -> None:
    def ep(*pairs):
        return {"approach": {side: {"expert": e, "closest": c, "closest_m": 0.01}
                             for side, (e, c) in zip(("left", "right"), pairs, strict=True)}}

    results = [ep(("red_block", "red_block"), ("blue_block", "red_block")),  # own; the left arm's
               ep(("green_block", "blue_block"), ("red_block", "red_block")),  # the distractor; own
               ep((None, "blue_block"), ("red_block", "green_block"))]  # nothing asked of the left; a distractor
    assert approach_summary(results) == {"own": 2, "other": 1, "distractor": 2}


def _alive(pid: int) -> bool:
    try:
        return (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.integration
@pytest.mark.parametrize("delay_s", [0.0, 3.0], ids=["while-the-workers-import", "while-they-run"])
def test_workers_end_when_the_evaluation_is_killed(tmp_path, delay_s: float):
    """A killed wayvla-eval (SIGKILL to the parent alone, as `kill` or a job runner does) leaves no worker
    running episodes on the machine, also when it dies before the workers have finished importing (they were
    reparented then, and a worker that read its parent's pid itself watched the wrong one)."""
    proc = subprocess.Popen([sys.executable, "-m", "wayvla_eval.evaluate", "--checkpoint", "random:tiny",
                             "--task", TASK, "--seeds", "20", "--workers", "2"], stdin=subprocess.DEVNULL,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    workers: list[int] = []
    try:
        deadline = time.monotonic() + 120
        while len(workers) < 2 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
            workers = [c for c in child_pids(proc.pid)
                       if b"spawn_main" in (Path("/proc") / str(c) / "cmdline").read_bytes()]
        assert len(workers) >= 2, "the evaluation never started its two workers"
        time.sleep(delay_s)  # the workers are importing, loading the policy or running episodes
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        deadline = time.monotonic() + 15
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(_alive(w) for w in workers), "workers outlived the killed evaluation"
    finally:
        if proc.poll() is None:
            proc.kill()
        for w in filter(_alive, workers):  # a failed run must not leave them behind
            with contextlib.suppress(ProcessLookupError):
                os.kill(w, signal.SIGKILL)
