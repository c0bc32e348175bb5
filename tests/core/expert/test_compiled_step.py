"""The expert's compiled Euler steps (``ActionExpert.compile_denoise``, the executor node's ``expert_compile``: one
step, or the whole loop) against the eager steps: the same actions within float32 rounding, for the instruction it
was compiled with and for another (another prefix length: one compilation serves both), eager for shapes it was not
compiled for (never a recompile on a live segment), and eager with the reason where torch.compile cannot run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from wayvla_core.models import expert as expert_module
from wayvla_core.policy import Executor, random_init
from wayvla_core.types import Observation, Waypoint

ACTION_ATOL = 1e-5  # rad / m: float32 rounding of a different summation order


pytestmark = pytest.mark.usefixtures("one_thread")  # tests/core/conftest.py


def scene(ex: Executor, text: str, seed: int = 0) -> tuple[Observation, Waypoint, np.ndarray]:
    rng = np.random.default_rng(seed)
    p, cfg = ex.profile, ex.model.cfg
    state = np.concatenate([rng.uniform(-0.5, 0.5, p.n_config), np.full(p.n_gripper, 0.085)])
    obs = Observation({c: rng.integers(0, 256, (40, 48, 3), dtype=np.uint8) for c in cfg.cameras}, state, text)
    wp = Waypoint(state[: p.n_config] + 0.1, np.array([True] + [False] * (p.n_gripper - 1)), 6)
    return obs, wp, rng.standard_normal((cfg.action_horizon, p.action_dim))


class CountingStep:
    """Counts the compiled step's calls (it replaces ``Compiled.fn``)."""

    def __init__(self, fn):
        self.fn, self.calls = fn, 0

    def __call__(self, *args):
        self.calls += 1
        return self.fn(*args)


@pytest.mark.parametrize("mode,steps", [("step", 10), ("loop", 3)])  # the loop compiles its steps unrolled
def test_compiled_denoising_gives_the_eager_actions_for_any_instruction(mode: str, steps: int):
    torch.manual_seed(0)
    ex = Executor(random_init("tiny", "dual_arm", conditioning="ngm"), steps=steps, seed=0)
    short, long_ = scene(ex, "warm up"), scene(ex, "put the pepper on the shelf, then the banana in the bowl", 1)
    eager = [ex.actions(o, None, o.state, w, noise=n) for o, w, n in (short, long_)]
    ex.compile(mode)
    assert ex.compile_status.startswith("not compiled yet")
    o, w, n = short
    first = ex.actions(o, None, o.state, w, noise=n)  # compiles, checks against eager, answers eager's result
    assert ex.compile_status.startswith("compiled"), ex.compile_status
    # every Euler step of both calls ran compiled (another prefix length too): one call a step, or one a loop
    assert kept_function_matches_eager(ex, (short, long_), eager, first) == 2 * (steps if mode == "step" else 1)


def kept_function_matches_eager(ex: Executor, scenes: tuple, eager: list, first: np.ndarray) -> int:
    """Runs ``scenes`` through the expert's kept compiled / exported step (its calls counted) and checks their
    actions, and the first call's, against ``eager``'s; -> how many calls the kept function took."""
    counted = CountingStep(ex.model.expert.compiled.fn)
    ex.model.expert.compiled.fn = counted
    got = [ex.actions(o, None, o.state, w, noise=n) for o, w, n in scenes]
    np.testing.assert_allclose(first, eager[0], atol=ACTION_ATOL, rtol=0)
    for g, e in zip(got, eager, strict=True):
        np.testing.assert_allclose(g, e, atol=ACTION_ATOL, rtol=0)
    assert not np.allclose(got[0], got[1], atol=1e-3)  # two scenes, two answers: the comparison can fail
    return counted.calls


@pytest.mark.parametrize("mode", ["step", "onnx"])  # torch.compile, and ONNX Runtime (test_onnx_step.py)
def test_shapes_it_was_not_compiled_for_run_the_eager_step(mode: str):
    torch.manual_seed(1)
    ex = Executor(random_init("tiny", "dual_arm", conditioning="suffix"), steps=4, seed=0)
    o, w, n = scene(ex, "warm up")
    ex.compile(mode)
    ex.actions(o, None, o.state, w, noise=n)  # compiled for one chunk and 4 steps
    compiled = ex.model.expert.compiled
    counted = compiled.fn = CountingStep(compiled.fn)
    ex.samples = 3  # three flow samples: a batch of 3
    ex.generator.manual_seed(5)
    got = ex.actions(o, None, o.state, w)
    assert counted.calls == 0
    ex.model.expert.compile_denoise("eager")
    ex.generator.manual_seed(5)
    np.testing.assert_allclose(got, ex.actions(o, None, o.state, w), atol=1e-6, rtol=0)
    ex.model.expert.__dict__["compiled"] = compiled
    ex.samples, ex.steps = 1, 5  # another step size
    ex.actions(o, None, o.state, w, noise=n)
    assert counted.calls == 0
    ex.steps = 4
    ex.actions(o, None, o.state, w, noise=n)
    assert counted.calls == 4  # the shapes it was compiled for: compiled again


def test_a_step_that_cannot_compile_leaves_the_eager_step_and_says_why(monkeypatch):
    torch.manual_seed(2)
    ex = Executor(random_init("tiny", "dual_arm", conditioning="ngm"), steps=3, seed=0)
    o, w, n = scene(ex, "warm up")
    expected = ex.actions(o, None, o.state, w, noise=n)

    def no_compiler(*_args, **_kw):
        raise RuntimeError("no C++ compiler found (set CXX)")

    monkeypatch.setattr(expert_module.torch, "compile", no_compiler)
    ex.compile()
    got = ex.actions(o, None, o.state, w, noise=n)
    assert ex.compile_status.startswith("eager: torch.compile failed (RuntimeError: no C++ compiler found")
    np.testing.assert_allclose(got, expected, atol=1e-6, rtol=0)
    np.testing.assert_allclose(ex.actions(o, None, o.state, w, noise=n), expected, atol=1e-6, rtol=0)


def test_a_compiled_step_that_disagrees_is_not_used(monkeypatch):
    torch.manual_seed(3)
    ex = Executor(random_init("tiny", "dual_arm", conditioning="ngm"), steps=3, seed=0)
    o, w, n = scene(ex, "warm up")
    expected = ex.actions(o, None, o.state, w, noise=n)
    monkeypatch.setattr(expert_module.torch, "compile", lambda fn, **_kw: lambda *a: fn(*a) + 1e-2)
    ex.compile()
    got = ex.actions(o, None, o.state, w, noise=n)
    assert ex.compile_status.startswith("eager: the compiled function differs from the eager one by 1.00e-02 "
                                        "(> 1.0e-04)")
    assert ex.model.expert.compiled.fn is None
    np.testing.assert_allclose(got, expected, atol=1e-6, rtol=0)


def test_an_unknown_compile_mode_is_refused():
    ex = Executor(random_init("tiny", "dual_arm"), steps=2, seed=0)
    with pytest.raises(ValueError, match=r"compile mode must be one of \('eager', 'step', 'loop', 'onnx'\), "
                                         r"got 'fast'"):
        ex.compile("fast")
    assert ex.compile_status == "eager (not asked to compile)"
