"""The expert's Euler step exported to ONNX and run by ONNX Runtime (``ActionExpert.compile_denoise("onnx")``, the
executor node's ``expert_compile:=onnx``) against the eager steps: the same actions within float32 rounding, for the
instruction it was exported with and for another (another prefix length: one export serves both), eager for
weights changed since (its graph holds the old ones; for other shapes see test_compiled_step.py), and eager with
the reason where the export or ONNX Runtime fails, disagrees or answers in another shape."""

from __future__ import annotations

import sys

import numpy as np
import pytest
import torch
from test_compiled_step import CountingStep, kept_function_matches_eager, scene

from wayvla_core.models.compiled import Exported
from wayvla_core.policy import Executor, random_init

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/core/conftest.py


def test_onnx_runtime_gives_the_eager_actions_for_any_instruction():
    torch.manual_seed(0)
    ex = Executor(random_init("tiny", "dual_arm", conditioning="ngm"), steps=6, seed=0)
    short, long_ = scene(ex, "warm up"), scene(ex, "put the pepper on the shelf, then the banana in the bowl", 1)
    eager = [ex.actions(o, None, o.state, w, noise=n) for o, w, n in (short, long_)]
    ex.compile("onnx")
    assert ex.compile_status.startswith("not exported yet")
    o, w, n = short
    first = ex.actions(o, None, o.state, w, noise=n)  # exports, checks against eager, runs the other steps
    assert ex.compile_status.startswith("ONNX Runtime for x (1, "), ex.compile_status
    assert "; ONNX Runtime for the prefill, " in ex.compile_status, ex.compile_status  # the prefix too
    # every Euler step of both calls, the longer prefix too
    assert kept_function_matches_eager(ex, (short, long_), eager, first) == 2 * 6


def test_a_batch_of_flow_samples_and_the_goal_routes_run_through_onnx_runtime():
    # every norm's (scale, shift, gate) and the goal route away from their zero init: a step fed another norm's
    # terms, or a sample another's, answers differently
    torch.manual_seed(2)
    model = random_init("tiny", "dual_arm", conditioning="ngm")
    with torch.no_grad():
        for name, p in model.expert.named_parameters():
            if ".dense." in name or name.startswith(("ngm.out", "final_norm")):
                p.normal_(std=0.1)
    ex = Executor(model, steps=4, seed=0, samples=3)
    o, w, _ = scene(ex, "warm up")
    eager = ex.actions(o, None, o.state, w)
    ex.compile("onnx")
    ex.generator.manual_seed(0)  # the same three draws of the noise
    got = ex.actions(o, None, o.state, w)
    assert ex.compile_status.startswith("ONNX Runtime for x (3, "), ex.compile_status
    assert "; ONNX Runtime for the goal routes, " in ex.compile_status, ex.compile_status
    np.testing.assert_allclose(got, eager, atol=1e-5, rtol=0)
    with torch.no_grad():  # the goal route's weights change: its graph holds the old ones, the eager routes run
        model.expert.ngm.fc1.weight.mul_(1.5)
        model.expert.goal_in.bias.add_(0.2)
    ex.generator.manual_seed(0)
    got = ex.actions(o, None, o.state, w)
    model.expert.compile_denoise("eager")
    model.planner.compile_prefill("eager")
    ex.generator.manual_seed(0)
    want = ex.actions(o, None, o.state, w)
    assert not np.allclose(want, eager, atol=1e-3)
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)


def test_weights_changed_since_the_export_run_the_eager_step():
    # (other batch sizes and step sizes: test_compiled_step.py's shapes test, run for onnx too)
    torch.manual_seed(1)
    ex = Executor(random_init("tiny", "dual_arm", conditioning="suffix"), steps=4, seed=0)
    o, w, n = scene(ex, "warm up")
    ex.compile("onnx")
    ex.actions(o, None, o.state, w, noise=n)
    compiled = ex.model.expert.compiled
    counted = compiled.fn = CountingStep(compiled.fn)
    with torch.no_grad():  # what an optimizer step or load_state_dict does: the exported graph holds the old values
        ex.model.expert.action_out.weight.mul_(1.5)
        ex.model.expert.blocks[0].mlp.down_proj.weight.mul_(0.5)
    got = ex.actions(o, None, o.state, w, noise=n)
    ex.model.expert.compile_denoise("eager")
    np.testing.assert_allclose(got, ex.actions(o, None, o.state, w, noise=n), atol=1e-6, rtol=0)
    assert counted.calls == 0


def test_an_export_that_fails_leaves_the_eager_step_and_says_why(monkeypatch):
    torch.manual_seed(2)
    ex = Executor(random_init("tiny", "dual_arm", conditioning="ngm"), steps=3, seed=0)
    o, w, n = scene(ex, "warm up")
    expected = ex.actions(o, None, o.state, w, noise=n)
    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # not installed
    ex.compile("onnx")
    got = ex.actions(o, None, o.state, w, noise=n)
    assert ex.compile_status.startswith("eager: the ONNX export failed (RuntimeError: onnxruntime is not "
                                        "installed (requirements.txt has it: make setup))"), ex.compile_status
    np.testing.assert_allclose(got, expected, atol=1e-6, rtol=0)
    np.testing.assert_allclose(ex.actions(o, None, o.state, w, noise=n), expected, atol=1e-6, rtol=0)


@pytest.mark.parametrize(("spoil", "status"), [
    (lambda x: x + 1e-2, "eager: ONNX Runtime's result differs from the eager one by 1.00e-02 (> 1.0e-04)"),
    # an output that gained a dimension: broadcasting must not compare it, and nothing may crash
    (lambda x: x[None], "eager: the ONNX export failed (ValueError: its output 0 has shape (1, 1, "),
], ids=["disagrees", "another_shape"])
def test_an_onnx_runtime_step_that_disagrees_or_has_another_shape_is_not_used(monkeypatch, spoil, status):
    torch.manual_seed(3)
    ex = Executor(random_init("tiny", "dual_arm", conditioning="ngm"), steps=3, seed=0)
    o, w, n = scene(ex, "warm up")
    expected = ex.actions(o, None, o.state, w, noise=n)
    export = Exported._export
    monkeypatch.setattr(Exported, "_export", lambda self, m, a: (lambda run: lambda *t: spoil(run(*t)))(
        export(self, m, a)))
    ex.compile("onnx")
    got = ex.actions(o, None, o.state, w, noise=n)
    assert ex.compile_status.startswith(status), ex.compile_status
    assert ex.model.expert.compiled.fn is None
    np.testing.assert_allclose(got, expected, atol=1e-6, rtol=0)


def test_a_stack_too_large_for_one_onnx_file_runs_eager_without_exporting(monkeypatch):
    torch.manual_seed(4)
    ex = Executor(random_init("tiny", "dual_arm", conditioning="ngm"), steps=3, seed=0)
    o, w, n = scene(ex, "warm up")
    expected = ex.actions(o, None, o.state, w, noise=n)
    monkeypatch.setattr(Exported, "MAX_BYTES", 1000)  # a pi05 expert's stack is ~1.2 GB in fp32, its backbone ~8
    monkeypatch.setattr(torch.onnx, "export", lambda *a, **k: pytest.fail("exported a graph over the limit"))
    ex.compile("onnx")
    np.testing.assert_allclose(ex.actions(o, None, o.state, w, noise=n), expected, atol=1e-6, rtol=0)
    assert ex.compile_status.startswith("eager: the ONNX export failed (RuntimeError: the graph's weights ("), \
        ex.compile_status
    assert "exceed ONNX's 2 GB file limit" in ex.compile_status


def test_a_bfloat16_model_runs_eager_without_trying_an_export(monkeypatch):
    # ONNX Runtime's CPU kernels take no bfloat16: a pi0.5 checkpoint in bf16 would spend seconds a graph on exports
    # that fail; it runs eager at once and the status says why
    torch.manual_seed(5)
    ex = Executor(random_init("tiny", "dual_arm", conditioning="ngm").to(torch.bfloat16), steps=2, seed=0)
    o, w, n = scene(ex, "warm up")
    expected = ex.actions(o, None, o.state, w, noise=n)
    monkeypatch.setattr(torch.onnx, "export", lambda *a, **k: pytest.fail("tried to export a bfloat16 graph"))
    ex.compile("onnx")
    np.testing.assert_allclose(ex.actions(o, None, o.state, w, noise=n), expected, atol=0, rtol=0)
    why = "the ONNX export failed (RuntimeError: ONNX Runtime's CPU kernels do not take bfloat16"
    assert ex.compile_status.count(why) == 3, ex.compile_status  # the steps, the prefix, the goal routes
