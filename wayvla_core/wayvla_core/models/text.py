"""Byte-level instruction tokenizer for the ``tiny`` and ``small`` configs.

No hub tokenizer can be downloaded here, so our own configs spell instructions as UTF-8 bytes:

    0 <pad>   1 <bos>   2 <eos>   3 <sep>   4 .. 259 the bytes 0x00 .. 0xff

and the backbone vocabulary is ``TEXT_VOCAB + 338`` (the waypoint ids sit at the tail, see ``tokenizer.py``).
The ``pi05`` layout uses PaliGemma's 257,152-id SentencePiece vocabulary instead; that model file
(``paligemma_tokenizer.model``) is a local file the user supplies (``find_paligemma_tokenizer`` says where it is
looked for), loaded with the ``sentencepiece`` package, and is not needed by anything our own configs run
(``SentencePieceTokenizer`` wraps it).
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import numpy as np

PAD, BOS, EOS, SEP = 0, 1, 2, 3
N_SPECIAL = 4
TEXT_VOCAB = N_SPECIAL + 256


class TextTokenizer(Protocol):
    max_len: int

    def encode(self, text: str) -> tuple[np.ndarray, np.ndarray]:
        """-> (ids (max_len,) int64, pad (max_len,) bool, True = padding)."""
        ...


class ByteTokenizer:
    """Instruction text -> fixed-length ids and a padding mask (pad True = padding)."""

    vocab_size = TEXT_VOCAB

    def __init__(self, max_len: int):
        if max_len < 3:
            raise ValueError(f"max_len must leave room for <bos>, one byte and <eos>; got {max_len}")
        self.max_len = max_len

    def encode(self, text: str) -> tuple[np.ndarray, np.ndarray]:
        """-> (ids (max_len,) int64, pad (max_len,) bool). Text longer than max_len - 2 bytes is truncated."""
        if not isinstance(text, str):
            raise TypeError(f"instruction must be a str, got {type(text).__name__}")
        b = text.strip().lower().encode("utf-8")[: self.max_len - 2]
        ids = [BOS, *(N_SPECIAL + x for x in b), EOS]
        out = np.full(self.max_len, PAD, dtype=np.int64)
        out[: len(ids)] = ids
        return out, out == PAD

    def decode(self, ids: np.ndarray) -> str:
        b = bytes(int(i) - N_SPECIAL for i in np.asarray(ids).reshape(-1) if N_SPECIAL <= int(i) < TEXT_VOCAB)
        return b.decode("utf-8", errors="replace")


PALIGEMMA_VOCAB = 257152  # 256,000 text pieces, 1,024 <locNNNN>, 128 <segNNN>
TOKENIZER_FILE = "paligemma_tokenizer.model"
TOKENIZER_ENV = "WAYVLA_PALIGEMMA_TOKENIZER"


def tokenizer_candidates(checkpoint_dir: str | Path | None = None) -> list[Path]:
    """Where ``find_paligemma_tokenizer`` looks, in order: ``$WAYVLA_PALIGEMMA_TOKENIZER``; the checkpoint directory's
    ``paligemma_tokenizer.model`` or ``tokenizer.model``; openpi's download cache
    (``$OPENPI_DATA_HOME`` or ``~/.cache/openpi``, ``big_vision/paligemma_tokenizer.model``); the Hugging Face cache of
    ``google/paligemma-3b-pt-224`` (LeRobot's tokenizer, ``tokenizer.model``). Nothing is downloaded."""
    import glob
    import os

    out: list[Path] = []
    if os.environ.get(TOKENIZER_ENV):
        out.append(Path(os.environ[TOKENIZER_ENV]).expanduser())
    if checkpoint_dir is not None:
        d = Path(checkpoint_dir)
        out += [d / TOKENIZER_FILE, d / "tokenizer.model", d / "assets" / TOKENIZER_FILE]
    openpi = Path(os.environ.get("OPENPI_DATA_HOME", "~/.cache/openpi")).expanduser()
    out.append(openpi / "big_vision" / TOKENIZER_FILE)
    hf = Path(os.environ.get("HF_HOME", "~/.cache/huggingface")).expanduser()
    out += [Path(p) for p in sorted(glob.glob(str(hf / "hub" / "models--google--paligemma-3b-pt-224" / "snapshots" /
                                                  "*" / "tokenizer.model")))]
    return out


def find_paligemma_tokenizer(checkpoint_dir: str | Path | None = None) -> Path:
    """The local PaliGemma SentencePiece model (``tokenizer_candidates``), or a FileNotFoundError naming every place
    looked at and how to supply it."""
    cands = tokenizer_candidates(checkpoint_dir)
    for c in cands:
        if c.is_file():
            return c
    raise FileNotFoundError(
        "no PaliGemma SentencePiece model (paligemma_tokenizer.model) found; looked at: "
        + ", ".join(str(c) for c in cands)
        + f". Copy it into the checkpoint directory as {TOKENIZER_FILE}, or set {TOKENIZER_ENV}=/path/to/it "
        "(openpi downloads it from gs://big_vision/paligemma_tokenizer.model; it is the tokenizer.model of "
        "google/paligemma-3b-pt-224 on the Hugging Face hub)")


class SentencePieceTokenizer:
    """PaliGemma's SentencePiece vocabulary (257,152 ids) for the ``pi05`` layout, from a local model file.

    Formats the instruction as openpi does for PaliGemma prompts (pi0's format; the state is not text here, it
    is the prefix's waypoint block): <bos> + the cleaned text + "\n", right-padded with id 0 (<pad>).

    Ids from ``reserved_from`` on (default 257,152 - 338 = 256,814) are the waypoint tokens (``tokenizer.py``): in
    PaliGemma's vocabulary they are ``<loc0814>`` .. ``<loc1023>`` and ``<seg000>`` .. ``<seg127>``, which plain text
    never produces; an instruction that spells one of them literally is refused rather than read as a waypoint.
    Needs the ``sentencepiece`` package.
    """

    def __init__(self, model_file: str | Path, max_len: int, reserved_from: int | None = None):
        try:
            import sentencepiece
        except ModuleNotFoundError:
            raise RuntimeError("the pi05 instruction tokenizer needs the 'sentencepiece' package "
                               "(pip install sentencepiece); tiny/small use ByteTokenizer instead") from None
        if not Path(model_file).is_file():
            raise FileNotFoundError(f"no SentencePiece model at {model_file} (PaliGemma's paligemma_tokenizer.model, "
                                    "a local file; nothing is downloaded)")
        if max_len < 3:
            raise ValueError(f"max_len must leave room for <bos>, one piece and the newline; got {max_len}")
        try:
            self.sp = sentencepiece.SentencePieceProcessor(model_file=str(model_file))
        except (RuntimeError, OSError) as e:
            raise ValueError(f"{model_file} is not a SentencePiece model ({e})") from None
        self.model_file = str(Path(model_file).resolve())  # recorded in a checkpoint's config.json
        self.max_len = max_len
        from wayvla_core.tokenizer import N_RESERVED

        self.reserved_from = PALIGEMMA_VOCAB - N_RESERVED if reserved_from is None else int(reserved_from)
        self.vocab_size = self.sp.get_piece_size()
        if self.vocab_size > PALIGEMMA_VOCAB:
            raise ValueError(f"{model_file} has {self.vocab_size} pieces; PaliGemma's vocabulary (and the pi05 "
                             f"embedding) has {PALIGEMMA_VOCAB}: not PaliGemma's tokenizer")
        if self.sp.pad_id() not in (-1, 0) or self.sp.bos_id() != 2:
            raise ValueError(f"{model_file}: pad id {self.sp.pad_id()}, bos id {self.sp.bos_id()}; PaliGemma's are "
                             "0 and 2: not PaliGemma's tokenizer")

    def encode(self, text: str) -> tuple[np.ndarray, np.ndarray]:
        """-> (ids (max_len,) int64, pad (max_len,) bool, True = padding). Longer instructions are truncated."""
        if not isinstance(text, str):
            raise TypeError(f"instruction must be a str, got {type(text).__name__}")
        clean = text.strip().replace("_", " ").replace("\n", " ")
        ids = self.sp.encode(clean, add_bos=True) + self.sp.encode("\n")
        bad = sorted({i for i in ids if i >= self.reserved_from})
        if bad:
            raise ValueError(f"instruction {text!r} contains pieces {[self.sp.id_to_piece(i) for i in bad]} (ids "
                             f"{bad}), which this model uses as waypoint tokens (ids >= {self.reserved_from})")
        ids = ids[: self.max_len]
        out = np.zeros(self.max_len, dtype=np.int64)
        out[: len(ids)] = ids
        pad = np.ones(self.max_len, dtype=bool)
        pad[: len(ids)] = False
        return out, pad

    def decode(self, ids: np.ndarray) -> str:
        return self.sp.decode([int(i) for i in np.asarray(ids).reshape(-1) if int(i) > 0 and int(i) != 2]).strip()
