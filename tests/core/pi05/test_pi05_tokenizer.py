"""Instructions through PaliGemma's SentencePiece model (a tiny one trained on the fly, with PaliGemma's special
ids), where that model file is looked for, and where the 338 waypoint ids sit in the 257,152-id vocabulary."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.support import pi05_fixtures as fx
from wayvla_core.models.text import (
    PALIGEMMA_VOCAB,
    SentencePieceTokenizer,
    find_paligemma_tokenizer,
    tokenizer_candidates,
)
from wayvla_core.profiles import get_profile
from wayvla_core.tokenizer import N_RESERVED, NormStats, WaypointTokenizer, reserved_ids
from wayvla_core.types import Waypoint


def test_instructions_are_formatted_as_openpi_formats_paligemma_prompts(sp_model: Path):
    import sentencepiece

    sp = sentencepiece.SentencePieceProcessor(model_file=str(sp_model))
    tok = SentencePieceTokenizer(sp_model, 24)
    ids, pad = tok.encode("  put_the pepper\nin the box ")
    want = sp.encode("put the pepper in the box", add_bos=True) + sp.encode("\n")  # openpi: strip, _ and \n -> " "
    assert ids[: len(want)].tolist() == want and ids[0] == 2  # <bos> = 2, PaliGemma's
    assert not pad[: len(want)].any() and pad[len(want):].all() and (ids[len(want):] == 0).all()  # <pad> = 0
    assert tok.decode(ids) == "put the pepper in the box"
    short = SentencePieceTokenizer(sp_model, 5)
    ids, pad = short.encode("put the pepper in the box")
    assert ids.tolist() == want[:5] and not pad.any()  # truncated to max_len
    assert tok.model_file == str(sp_model.resolve())  # what a checkpoint's config.json records


def test_waypoint_ids_take_the_tail_of_the_paligemma_vocabulary(sp_model: Path):
    """base = 257,152 - 338 = 256,814: <loc0814>..<loc1023> and <seg000>..<seg127> in PaliGemma's vocabulary."""
    p = get_profile("dual_arm")
    wt = WaypointTokenizer(p, NormStats(-np.ones(16), np.ones(16)), vocab_size=PALIGEMMA_VOCAB)
    assert reserved_ids(PALIGEMMA_VOCAB) == range(256814, 257152) and N_RESERVED == 338
    assert (wt.base, wt.value_ids[0], wt.value_ids[-1]) == (256814, 256814, 257113)
    assert 256814 - 256000 == 814 and 257023 - 256814 == 209  # value bins 0..209 are <loc0814>..<loc1023>
    assert (wt.gripper_open_id, wt.gripper_closed_id) == (257114, 257115)
    assert (wt.duration_ids[0], wt.duration_ids[-1], wt.WP_ID, wt.DUR_ID) == (257116, 257149, 257150, 257151)
    block = wt.encode_block(Waypoint(np.zeros(14), np.array([False, True]), 10))
    assert min(block) >= wt.base and max(block) == PALIGEMMA_VOCAB - 1
    tok = SentencePieceTokenizer(sp_model, 48)
    for s in fx.SENTENCES:
        ids, pad = tok.encode(s)
        assert ids[~pad].max() < wt.base  # instructions never produce a waypoint id


def test_an_instruction_spelling_a_waypoint_token_is_refused(sp_model: Path):
    tok = SentencePieceTokenizer(sp_model, 24, reserved_from=20)  # a tiny vocabulary: ids >= 20 stand in for loc/seg
    with pytest.raises(ValueError, match=r"which this model uses as waypoint tokens \(ids >= 20\)"):
        tok.encode("put the pepper in the box")


def test_the_tokenizer_file_is_found_or_every_place_is_named(tmp_path: Path, sp_model: Path,
                                                            monkeypatch: pytest.MonkeyPatch):
    monkeypatch.delenv("WAYVLA_PALIGEMMA_TOKENIZER")
    monkeypatch.setenv("OPENPI_DATA_HOME", str(tmp_path / "openpi"))
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    with pytest.raises(FileNotFoundError, match=r"no PaliGemma SentencePiece model.*ckpt/paligemma_tokenizer.model.*"
                                                r"openpi/big_vision/paligemma_tokenizer.model.*WAYVLA_PALIGEMMA_"
                                                r"TOKENIZER"):
        find_paligemma_tokenizer(ckpt)
    hf = tmp_path / "hf" / "hub" / "models--google--paligemma-3b-pt-224" / "snapshots" / "abc" / "tokenizer.model"
    hf.parent.mkdir(parents=True)
    hf.write_bytes(sp_model.read_bytes())
    assert find_paligemma_tokenizer(ckpt) == hf  # LeRobot's tokenizer in the Hugging Face cache
    cache = tmp_path / "openpi" / "big_vision" / "paligemma_tokenizer.model"
    cache.parent.mkdir(parents=True)
    cache.write_bytes(sp_model.read_bytes())
    assert find_paligemma_tokenizer(ckpt) == cache  # openpi's download cache comes first
    (ckpt / "paligemma_tokenizer.model").write_bytes(sp_model.read_bytes())
    assert find_paligemma_tokenizer(ckpt) == ckpt / "paligemma_tokenizer.model"  # the checkpoint's own before
    monkeypatch.setenv("WAYVLA_PALIGEMMA_TOKENIZER", str(sp_model))
    assert tokenizer_candidates(ckpt)[0] == sp_model and find_paligemma_tokenizer(ckpt) == sp_model


def test_a_file_that_is_not_paligemmas_tokenizer_is_refused(tmp_path: Path):
    import io

    import sentencepiece as spm

    bad = tmp_path / "llama_like.model"
    with pytest.raises(ValueError, match="not a SentencePiece model"):
        bad.write_bytes(b"not a model")
        SentencePieceTokenizer(bad, 24)
    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(sentence_iterator=iter(fx.SENTENCES * 4), model_writer=buf, vocab_size=60,
                                   hard_vocab_limit=False, minloglevel=2)  # bos 1, eos 2: another family's ids
    bad.write_bytes(buf.getvalue())
    with pytest.raises(ValueError, match="bos id 1; PaliGemma's are 0 and 2"):
        SentencePieceTokenizer(bad, 24)
