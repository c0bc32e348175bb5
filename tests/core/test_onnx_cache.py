"""ONNX exports kept on disk (``models.compiled``: ``$WAYVLA_ONNX_CACHE``): a second process with the same weights
reads the first one's export instead of exporting (a node's restart takes a fraction of a second, not seconds),
checked against eager like an export; other weights, other shapes or another graph get their own file; an
unreadable file is exported anew and replaced; ``off`` keeps nothing; a new export keeps the folder under
``$WAYVLA_ONNX_CACHE_MB``, removing the least recently used."""

from __future__ import annotations

import os

import pytest
import torch
from torch import nn

from wayvla_core.models.compiled import Exported, cache_dir

pytestmark = pytest.mark.usefixtures("one_thread")  # tests/core/conftest.py


class Affine(nn.Module):
    """A tensors-only graph with a parameter and a plain constant, like the model's graphs."""

    def __init__(self, seed: int, scale: float = 2.0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.lin, self.scale = nn.Linear(8, 4), scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.lin(x)) * self.scale


def first_call(module: nn.Module, x: torch.Tensor) -> tuple[Exported, torch.Tensor]:
    """A fresh Exported (what a new process has) after picking ``module`` for ``x``, and the call's result."""
    e = Exported(describe=lambda key: "the affine map")
    with torch.inference_mode():  # as the models call it
        out = e.pick("key", lambda: module)(x)
    return e, out


def run(module: nn.Module, x: torch.Tensor) -> tuple[torch.Tensor, str]:
    """``first_call`` where ONNX Runtime must run: (its first result, its status)."""
    e, out = first_call(module, x)
    assert e.fn is not None, e.status
    return out, e.status


@pytest.fixture()
def no_export(monkeypatch):
    def refuse(*a, **k):
        raise AssertionError("exported although the cache holds this graph")

    return lambda: monkeypatch.setattr(torch.onnx, "export", refuse)


def test_the_same_weights_read_the_export_back_and_others_export_their_own(monkeypatch, tmp_path, no_export):
    monkeypatch.setenv("WAYVLA_ONNX_CACHE", str(tmp_path / "onnx"))
    assert cache_dir() == tmp_path / "onnx"
    x = torch.randn(3, 8)
    ref, status = run(Affine(0), x)
    assert status.startswith("ONNX Runtime for the affine map, exported in"), status
    [first] = (tmp_path / "onnx").glob("*.onnx")
    assert first.name.startswith("Affine-")
    no_export()
    got, status = run(Affine(0), x)  # same weights, a new module object (another process)
    assert status.startswith("ONNX Runtime for the affine map, read from the cache in"), status
    assert torch.equal(got, ref)
    monkeypatch.undo()
    monkeypatch.setenv("WAYVLA_ONNX_CACHE", str(tmp_path / "onnx"))
    for other, inputs in ((Affine(1), x), (Affine(0, scale=3.0), x), (Affine(0), torch.randn(5, 8))):
        got, status = run(other, inputs)  # other weights, another constant, another shape: exported, not read
        assert "exported in" in status, status
        with torch.no_grad():
            assert torch.allclose(got, other(inputs), atol=1e-6)
    assert len(list((tmp_path / "onnx").glob("*.onnx"))) == 4
    assert not list((tmp_path / "onnx").glob("*.tmp"))  # written through a temporary file, renamed


def test_an_unreadable_export_is_exported_anew_and_off_keeps_nothing(monkeypatch, tmp_path):
    monkeypatch.setenv("WAYVLA_ONNX_CACHE", str(tmp_path))
    x = torch.randn(2, 8)
    run(Affine(4), x)
    [f] = tmp_path.glob("*.onnx")
    size = f.stat().st_size
    f.write_bytes(b"half an export")  # a full disk or a killed writer elsewhere
    got, status = run(Affine(4), x)
    assert "exported in" in status, status
    with torch.no_grad():
        assert torch.allclose(got, Affine(4)(x), atol=1e-6)
    assert f.stat().st_size == size  # replaced by the new export
    for off in ("off", ""):
        monkeypatch.setenv("WAYVLA_ONNX_CACHE", off)
        assert cache_dir() is None
        assert "exported in" in run(Affine(5), x)[1]
    assert len(list(tmp_path.glob("*.onnx"))) == 1


def test_a_new_export_evicts_the_least_recently_used_beyond_the_limit(monkeypatch, tmp_path):
    monkeypatch.setenv("WAYVLA_ONNX_CACHE", str(tmp_path))
    x = torch.randn(2, 8)
    run(Affine(6), x)
    [used] = tmp_path.glob("*.onnx")
    size = used.stat().st_size
    old = [tmp_path / f"Old-{i}.onnx" for i in range(3)]  # other checkpoints' graphs, from days before
    for i, f in enumerate(old):
        f.write_bytes(b"x" * size)
        os.utime(f, (1e9 + i, 1e9 + i))
    os.utime(used, (1e9 - 1, 1e9 - 1))  # exported first of all ...
    assert "read from the cache" in run(Affine(6), x)[1]  # ... and read just now: the last to go
    # room for three graphs: the new export stays, with the one read just now and the newest of the old
    monkeypatch.setenv("WAYVLA_ONNX_CACHE_MB", str(3.5 * size / 2**20))
    assert "exported in" in run(Affine(7), x)[1]
    left = set(tmp_path.glob("*.onnx"))
    assert used in left and old[2] in left and len(left) == 3, sorted(f.name for f in left)
    monkeypatch.setenv("WAYVLA_ONNX_CACHE_MB", "a lot")  # a bad limit: said, eager, nothing removed
    status = first_call(Affine(8), x)[0].status
    assert "WAYVLA_ONNX_CACHE_MB must be a number of megabytes, got 'a lot'" in status, status
    assert set(tmp_path.glob("*.onnx")) == left
