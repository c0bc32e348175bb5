"""The shared mask convention and the Gemma decoder pieces (norms, attention with KV cache)."""

from __future__ import annotations

import pytest
import torch

from wayvla_core.models import masks
from wayvla_core.models.configs import get_config
from wayvla_core.models.gemma import AdaRMSNorm, Block, Gemma, GemmaConfig, RMSNorm

CFG = GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=4, num_kv_heads=2, head_dim=8, vocab_size=50)


def test_make_attn_mask_four_layouts():
    B = 1
    pre = masks.prefix_ar(B, 3)
    tok = masks.token_ar(B, 3)
    blk = masks.block_ar(B, 2, 2)
    ar = torch.cat([pre, tok], 1)
    m = masks.make_attn_mask(ar, torch.zeros_like(ar))[0]
    assert m[:3, :3].all()  # prefix bidirectional
    assert not m[:3, 3:].any()  # prefix never sees the plan
    assert torch.equal(m[3:, 3:], torch.tril(torch.ones(3, 3, dtype=torch.bool)))  # Token-AR causal
    assert m[3:, :3].all()
    ar = torch.cat([pre, blk], 1)
    m = masks.make_attn_mask(ar, torch.zeros_like(ar))[0]
    expect = torch.tensor([[1, 1, 0, 0], [1, 1, 0, 0], [1, 1, 1, 1], [1, 1, 1, 1]], dtype=torch.bool)
    assert torch.equal(m[3:, 3:], expect)  # bidirectional inside a block, causal across blocks
    suf = masks.suffix_ar(B, 2)
    ar = torch.cat([pre, suf], 1)
    m = masks.make_attn_mask(ar, torch.zeros_like(ar))[0]
    assert m[3:].all() and not m[:3, 3:].any()
    pad = torch.tensor([[False, True, False, False, False]])
    m = masks.make_attn_mask(torch.cat([pre, suf], 1), pad)[0]
    assert not m[:, 1].any() and m[:, 0].all()  # nobody attends to padding


def test_mask_shape_errors():
    with pytest.raises(ValueError, match="must both be"):
        masks.make_attn_mask(torch.zeros(1, 3, dtype=torch.bool), torch.zeros(1, 4, dtype=torch.bool))


def test_adarms_at_init_is_rmsnorm_with_unit_gate():
    x = torch.randn(2, 5, 32)
    ada, plain = AdaRMSNorm(32, cond_dim=7), RMSNorm(32)
    y, gate = ada(x, torch.randn(2, 7))
    assert torch.allclose(y, plain(x), atol=1e-6)
    assert torch.all(gate == 1.0) and gate.shape == (2, 1, 32)
    # a conditioned block at init equals the same block without conditioning
    torch.manual_seed(0)
    b0 = Block(CFG)
    torch.manual_seed(0)
    b1 = Block(CFG, cond_dim=7)
    b1.self_attn.load_state_dict(b0.self_attn.state_dict())
    b1.mlp.load_state_dict(b0.mlp.state_dict())
    pos = torch.arange(5)[None].expand(2, 5)
    mask = torch.ones(2, 5, 5, dtype=torch.bool)
    assert torch.allclose(b0(x, pos, mask)[0], b1(x, pos, mask, cond=torch.randn(2, 7))[0], atol=1e-6)
    with pytest.raises(ValueError, match="needs `cond`"):
        b1(x, pos, mask)


def test_kv_cache_equals_full_forward():
    torch.manual_seed(0)
    g = Gemma(CFG).eval()
    B, T0, T1 = 2, 6, 4
    ids = torch.randint(0, CFG.vocab_size, (B, T0 + T1))
    ar = torch.cat([masks.prefix_ar(B, T0), masks.token_ar(B, T1)], 1)
    pad = torch.zeros_like(ar)
    pad[1, 4:T0] = True  # second example has a padded prefix
    full_mask = masks.make_attn_mask(ar, pad)
    pos = torch.cumsum(~pad, 1) - 1
    h_full, kv_full = g(g.embed(ids), pos, full_mask)
    h0, kv = g(g.embed(ids[:, :T0]), pos[:, :T0], full_mask[:, :T0, :T0])
    outs = [h0]
    for t in range(T0, T0 + T1):  # one token per pass over the cache
        h, kv = g(g.embed(ids[:, t : t + 1]), pos[:, t : t + 1], full_mask[:, t : t + 1, : t + 1], kv)
        outs.append(h)
    assert torch.allclose(torch.cat(outs, 1), h_full, atol=1e-5)
    assert torch.allclose(kv[0][0], kv_full[0][0], atol=1e-5)
    assert kv[0][0].shape == (B, CFG.num_kv_heads, T0 + T1, CFG.head_dim)
    assert g.logits(h_full).shape == (B, T0 + T1, CFG.vocab_size)


def test_bad_mask_shape_names_expected_shape():
    g = Gemma(CFG)
    with pytest.raises(ValueError, match=r"\(1, 3, 3\)"):
        g(torch.randn(1, 3, 32), torch.arange(3)[None], torch.ones(1, 3, 4, dtype=torch.bool))


def test_configs_expert_shares_backbone_head_layout():
    for name in ("tiny", "small", "pi05"):
        c = get_config(name)
        assert (c.expert.num_kv_heads, c.expert.head_dim, c.expert.depth) == (
            c.backbone.num_kv_heads, c.backbone.head_dim, c.backbone.depth)
    with pytest.raises(ValueError, match="unknown model config"):
        get_config("huge")


def test_byte_tokenizer_round_trip_and_padding():
    from wayvla_core.models.text import ByteTokenizer, SentencePieceTokenizer

    t = ByteTokenizer(12)
    ids, pad = t.encode("Pick the cup")
    assert ids.shape == pad.shape == (12,) and pad.sum() == 0 and t.decode(ids) == "pick the c"  # truncated
    ids, pad = t.encode("go")
    assert pad.tolist() == [False] * 4 + [True] * 8 and t.decode(ids) == "go"
    with pytest.raises((RuntimeError, FileNotFoundError), match="sentencepiece|SentencePiece"):
        SentencePieceTokenizer("/nonexistent/paligemma_tokenizer.model", 48)
