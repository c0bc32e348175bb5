"""Fixtures of the pi0.5 checkpoint tests: reduced-width openpi / LeRobot directories (tests/support/pi05_fixtures.py)
and a tiny SentencePiece model standing in for PaliGemma's, trained on the fly."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from tests.support import pi05_fixtures as fx

torch.set_num_threads(1)


@pytest.fixture(scope="session")
def sp_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return fx.train_sentencepiece(tmp_path_factory.mktemp("tokenizer") / "paligemma_tokenizer.model")


@pytest.fixture(scope="session")
def openpi_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return fx.write_openpi_dir(tmp_path_factory.mktemp("pi05") / "pi05_openpi", seed=1)


@pytest.fixture(scope="session")
def lerobot_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return fx.write_lerobot_dir(tmp_path_factory.mktemp("pi05") / "pi05_lerobot", seed=2)


@pytest.fixture(autouse=True)
def tokenizer_env(monkeypatch: pytest.MonkeyPatch, sp_model: Path) -> Path:
    """PaliGemma's tokenizer is found through $WAYVLA_PALIGEMMA_TOKENIZER (no real one on a CI machine)."""
    monkeypatch.setenv("WAYVLA_PALIGEMMA_TOKENIZER", str(sp_model))
    return sp_model
