"""Byte-level instruction tokenizer for the ``tiny`` and ``small`` configs.

No hub tokenizer can be downloaded here, so our own configs spell instructions as UTF-8 bytes:

    0 <pad>   1 <bos>   2 <eos>   3 <sep>   4 .. 259 the bytes 0x00 .. 0xff

and the backbone vocabulary is ``TEXT_VOCAB + 338`` (the waypoint ids sit at the tail, see ``tokenizer.py``).
The ``pi05`` layout uses PaliGemma's 257,152-id SentencePiece vocabulary instead; that model file
(``paligemma_tokenizer.model``) is a local file the user supplies, loaded with the ``sentencepiece`` package,
and is not needed by anything our own configs run (``SentencePieceTokenizer`` wraps it).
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


class SentencePieceTokenizer:
    """PaliGemma's SentencePiece vocabulary (257,152 ids) for the ``pi05`` config, from a local model file.

    Formats the instruction as openpi does for PaliGemma prompts: <bos> + the cleaned text + "\n", right-padded
    with id 0 (<pad>). Needs the ``sentencepiece`` package, which our own configs do not use.
    """

    def __init__(self, model_file: str | Path, max_len: int):
        try:
            import sentencepiece
        except ModuleNotFoundError:
            raise RuntimeError("the pi05 instruction tokenizer needs the 'sentencepiece' package "
                               "(pip install sentencepiece); tiny/small use ByteTokenizer instead") from None
        if not Path(model_file).is_file():
            raise FileNotFoundError(f"no SentencePiece model at {model_file} (PaliGemma's paligemma_tokenizer.model, "
                                    "a local file; nothing is downloaded)")
        self.sp = sentencepiece.SentencePieceProcessor(model_file=str(model_file))
        self.max_len = max_len

    def encode(self, text: str) -> tuple[np.ndarray, np.ndarray]:
        clean = text.strip().replace("_", " ").replace("\n", " ")
        ids = self.sp.encode(clean, add_bos=True) + self.sp.encode("\n")
        ids = ids[: self.max_len]
        out = np.zeros(self.max_len, dtype=np.int64)
        out[: len(ids)] = ids
        pad = np.ones(self.max_len, dtype=bool)
        pad[: len(ids)] = False
        return out, pad
