"""The planner's prefill and decode passes through ONNX Runtime (``PlannerModel.compile_passes("onnx")``, the
planner node's ``planner_compile:=onnx``) against the eager inference path: the same greedy plans (token ids) and
logits within 1e-4, for Block-AR and Token-AR alike (the baseline gets what Block-AR gets), for the instruction the
graphs were exported with and another (other prefix and cached lengths: one export of the prefill and one per pass
length serve both); eager for another batch and for weights changed since, and with the reason where the export
fails. The prefill's export alone (``compile_prefill``: the expert's prefix) gives the eager prefix K/V."""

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
    assert m.compile_status.startswith("prefill not exported yet (the first call exports); decode passes not")
    got = decode_all(m, xs, decoder, blocks)
    # one export per pass length (Token-AR feeds 1 token, or 2 where a structural token joins the next pass)
    assert sorted(m.compiled_passes) == ([m.L] if decoder == "block_ar" else [1, 2])
    assert all(e.fn is not None for e in m.compiled_passes.values()), m.compile_status
    assert m.compiled_prefill.fn is not None, m.compile_status  # both prefixes' lengths through one export
    assert m.compile_status.startswith("ONNX Runtime for the prefill, ")
    for g, e in zip(got, eager, strict=True):
        assert torch.equal(g.raw_ids, e.raw_ids) and g.passes == e.passes
        for a, b in zip(g.logits, e.logits, strict=True):
            assert torch.allclose(a, b, atol=LOGIT_ATOL), (a - b).abs().max()
        for pa, pb in zip(g.prefix.kv, e.prefix.kv, strict=True):  # the cache the prefill wrote, read by the expert
            assert torch.allclose(pa[0], pb[0], atol=LOGIT_ATOL) and torch.allclose(pa[1], pb[1], atol=LOGIT_ATOL)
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


def prefix_kv(m, x):
    with torch.inference_mode():
        return m.prefill_fast(x).kv


def test_the_prefill_export_gives_the_eager_prefix_for_every_instruction_and_follows_the_weights():
    m = planner("small", "dual_arm")
    xs = [m.prepare([observation(m, 0, "put the banana on the shelf")]), m.prepare([observation(m, 1, "go")])]
    two = m.prepare([observation(m, 2, "go"), observation(m, 3, "stack the blocks")])
    ref = [prefix_kv(m, x) for x in [*xs, two]]
    m.compile_prefill("onnx")
    assert m.compiled_passes is None  # the expert's prefix: the decode passes stay as they are
    got = [prefix_kv(m, x) for x in xs]
    export = m.compiled_prefill
    assert export.fn is not None, export.status
    calls = []
    fn = export.fn
    export.fn = lambda *a: calls.append(1) or fn(*a)
    got += [prefix_kv(m, two)]  # a batch of 2: not the exported shape, eager
    assert not calls
    for g, r in zip(got, ref, strict=True):
        assert [kv[0].shape for kv in g] == [kv[0].shape for kv in r]  # the two instructions' lengths
        for (gk, gv), (rk, rv) in zip(g, r, strict=True):
            assert torch.allclose(gk, rk, atol=LOGIT_ATOL) and torch.allclose(gv, rv, atol=LOGIT_ATOL)
    assert not torch.allclose(got[0][0][0][..., -1, :], got[1][0][0][..., -1, :], atol=1e-3)  # two scenes differ
    m.compile_prefill("onnx")  # a second ask (a co-located expert) keeps the export made
    assert m.compiled_prefill is export
    with torch.no_grad():
        m.vision.vision_model.encoder.layers[0].mlp.fc1.weight.mul_(3.0)
    changed = prefix_kv(m, xs[0])
    assert not calls  # the graph holds the old vision tower: eager
    m.compile_prefill("eager")
    changed_ref = prefix_kv(m, xs[0])
    for (gk, _), (rk, _) in zip(changed, changed_ref, strict=True):
        assert torch.equal(gk, rk)
    assert not torch.allclose(changed[0][0], got[0][0][0], atol=1e-3)


def test_a_failed_export_decodes_eager_and_says_why(monkeypatch):
    m = planner("tiny", "dual_arm")
    x = m.prepare([observation(m, 0, "put the banana on the shelf")])
    [ref] = decode_all(m, [x], "block_ar", 3)
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    m.compile_passes("onnx")
    [got] = decode_all(m, [x], "block_ar", 3)
    assert torch.equal(got.raw_ids, ref.raw_ids)
    assert m.compile_status.startswith("prefill eager: the ONNX export failed (RuntimeError: onnxruntime is not "
                                       "installed")


def test_an_unknown_planner_compile_mode_is_refused():
    m = planner("tiny", "dual_arm")
    with pytest.raises(ValueError, match=r"planner compile mode must be one of \('eager', 'onnx'\), got 'loop'"):
        m.compile_passes("loop")
    assert m.compile_status == "eager (not asked to compile)"


def test_a_planner_with_the_same_weights_reads_the_other_ones_exports(monkeypatch, tmp_path):
    monkeypatch.setenv("WAYVLA_ONNX_CACHE", str(tmp_path))
    plans = []
    for i in range(2):  # the second: a restarted planner node, same checkpoint
        m = planner("tiny", "dual_arm")
        x = m.prepare([observation(m, 0, "put the banana on the shelf")])
        m.compile_passes("onnx")
        with torch.inference_mode():
            plans.append(m.decode(x, "block_ar", max_blocks=3, allow_end=False))
        assert m.compile_status.count("read from the cache" if i else "exported in") == 2, m.compile_status
        monkeypatch.setattr(torch.onnx, "export", lambda *a, **k: pytest.fail("exported again"))
    assert plans[0].raw_ids.tolist() == plans[1].raw_ids.tolist()
    assert sorted(f.name.split("-")[0] for f in tmp_path.glob("*.onnx")) == ["PassGraph", "PrefillGraph"]
