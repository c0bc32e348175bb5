"""The planner's decode passes through ONNX Runtime (``PlannerModel.compile_passes("onnx")``, the planner node's
``planner_compile:=onnx``) against the eager inference path: the same greedy plans (token ids) and logits within
1e-4, for Block-AR and Token-AR alike (the baseline gets what Block-AR gets), for the instruction the passes were
exported with and another (other cached lengths: one export per pass length serves both); eager for another
batch and for weights changed since, and with the reason where the export fails."""

from __future__ import annotations

import sys

import pytest
import torch
from test_fast_paths import LOGIT_ATOL, observation, planner

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/core/conftest.py


def decode_all(m, xs, decoder: str, blocks: int):
    with torch.inference_mode():
        return [m.decode(x, decoder, max_blocks=blocks, allow_end=False, keep_logits=True) for x in xs]


@pytest.mark.parametrize("decoder,blocks", [("block_ar", 7), ("token_ar", 2)])
def test_onnx_passes_decode_the_eager_plans(decoder: str, blocks: int):
    m = planner("tiny", "dual_arm")
    xs = [m.prepare([observation(m, 0, "put the banana on the shelf")]), m.prepare([observation(m, 1, "go")])]
    eager = decode_all(m, xs, decoder, blocks)
    m.compile_passes("onnx")
    assert m.compile_status.startswith("not exported yet")
    got = decode_all(m, xs, decoder, blocks)
    # one export per pass length (Token-AR feeds 1 token, or 2 where a structural token joins the next pass)
    assert sorted(m.compiled_passes) == ([m.L] if decoder == "block_ar" else [1, 2])
    assert all(e.fn is not None for e in m.compiled_passes.values()), m.compile_status
    for g, e in zip(got, eager, strict=True):
        assert torch.equal(g.raw_ids, e.raw_ids) and g.passes == e.passes
        for a, b in zip(g.logits, e.logits, strict=True):
            assert torch.allclose(a, b, atol=LOGIT_ATOL), (a - b).abs().max()
        for pa, pb in zip(g.prefix.kv, e.prefix.kv, strict=True):  # the cache the passes wrote, read by the expert
            assert torch.equal(pa[0], pb[0]) and torch.equal(pa[1], pb[1])
    # two scenes, two answers (a random tiny Token-AR planner may decode one plan for both): the comparison can fail
    assert not torch.allclose(got[0].logits[-1], got[1].logits[-1], atol=1e-3)


def test_another_batch_and_changed_weights_decode_eager():
    m = planner("tiny", "dual_arm")
    x1 = m.prepare([observation(m, 0, "put the banana on the shelf")])
    x2 = m.prepare([observation(m, 1, "go"), observation(m, 2, "stack the blocks")])
    m.compile_passes("onnx")
    decode_all(m, [x1], "block_ar", 3)
    export = m.compiled_passes[m.L]
    calls = []
    fn = export.fn
    export.fn = lambda *a: calls.append(1) or fn(*a)
    decode_all(m, [x1], "block_ar", 3)
    assert len(calls) == 3  # every block's pass
    calls.clear()
    [batch] = decode_all(m, [x2], "block_ar", 3)  # a batch of 2: not the exported shape
    assert not calls
    m.__dict__["compiled_passes"], kept = None, m.compiled_passes
    [ref] = decode_all(m, [x2], "block_ar", 3)
    assert torch.equal(batch.raw_ids, ref.raw_ids)
    with torch.no_grad():
        m.backbone.layers[0].mlp.down_proj.weight.mul_(3.0)
    [changed_ref] = decode_all(m, [x1], "block_ar", 3)
    m.__dict__["compiled_passes"] = kept
    [changed] = decode_all(m, [x1], "block_ar", 3)
    assert not calls  # the graph holds the old weights: eager
    assert torch.equal(changed.raw_ids, changed_ref.raw_ids)
    for a, b in zip(changed.logits, changed_ref.logits, strict=True):
        assert torch.allclose(a, b, atol=1e-6)


def test_a_failed_export_decodes_eager_and_says_why(monkeypatch):
    m = planner("tiny", "dual_arm")
    x = m.prepare([observation(m, 0, "put the banana on the shelf")])
    [ref] = decode_all(m, [x], "block_ar", 3)
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    m.compile_passes("onnx")
    [got] = decode_all(m, [x], "block_ar", 3)
    assert torch.equal(got.raw_ids, ref.raw_ids)
    assert m.compile_status.startswith("eager: the ONNX export failed (RuntimeError: onnxruntime is not installed")


def test_an_unknown_planner_compile_mode_is_refused():
    m = planner("tiny", "dual_arm")
    with pytest.raises(ValueError, match=r"planner compile mode must be one of \('eager', 'onnx'\), got 'loop'"):
        m.compile_passes("loop")
    assert m.compile_status == "eager (not asked to compile)"
