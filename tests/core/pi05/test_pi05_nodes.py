"""The planner and executor nodes start on a pi0.5 checkpoint directory (``checkpoint:=DIR``, the robot profile
passed as usual) and answer a plan request; their logs carry the load report."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.support.ros_helpers import ros_test_node
from tests.support.stack import Recorder, fake_sim, node, stop_all


@pytest.mark.integration
# four processes on a shared 2-core machine: one rerun tells a starved start-up from a broken stack
@pytest.mark.flaky(reruns=1)
def test_planner_and_executor_nodes_serve_an_openpi_checkpoint(tmp_path: Path, openpi_dir: Path) -> None:
    spec = [f"checkpoint:={openpi_dir}", "profile:=dual_arm"]
    with ros_test_node() as (n, env):  # env carries $WAYVLA_PALIGEMMA_TOKENIZER (the tiny SentencePiece model)
        rec = Recorder(n)
        procs = [fake_sim(env, tmp_path / "sim.log"),
                 node("wayvla_planner_node", "planner", spec, env, tmp_path / "planner.log"),
                 node("wayvla_executor_node", "executor", [*spec, "denoise_steps:=2", "planner_timeout_s:=60.0"], env,
                      tmp_path / "executor.log")]
        try:
            logs = lambda: "\n".join(p.output()[-3000:] for p in procs)  # noqa: E731
            # the executor's first request can go out before this test node has matched its publisher (DDS
            # discovery), so wait for a plan that answers a request seen here, not for the first plan
            answered = lambda: {m.request_id for _, m in rec.plans} & {m.request_id for _, m in rec.requests}  # noqa: E731
            assert rec.wait_for(lambda: bool(answered()), timeout=240), \
                ([m.request_id for _, m in rec.plans], [m.request_id for _, m in rec.requests], logs())
            assert rec.wait_for(lambda: "moving" in rec.phases() and len(rec.commands) >= 5, timeout=120), logs()
        finally:
            stop_all(procs)
    assert not rec.violations, rec.violations[:3]
    # a request that arrives before the planner has its sensors gets an empty plan (no pass): the first decoded one
    first = next((i for i, (_, m) in enumerate(rec.plans) if m.backbone_passes), None)
    assert first is not None and all(not m.waypoints for _, m in rec.plans[:first]), \
        [(m.request_id, m.backbone_passes) for _, m in rec.plans]
    plan = rec.plans[first][1]
    assert plan.decoder == "block_ar" and 1 <= plan.backbone_passes <= 8
    for log in ("planner.log", "executor.log"):
        text = (tmp_path / log).read_text(errors="replace")
        assert "wayvla: pi0.5 checkpoint" in text and "exactly that padding" in text, text[-3000:]
