"""flush_denormals: subnormals are zero inside the gradient steps only; the opt-out leaves them alone."""

from __future__ import annotations

import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from rcql_sb3.denormals import OPT_OUT_VARIABLE, flush_denormals, flushing

SUBNORMAL = 1e-39  # below float32's smallest normal number, 1.18e-38


def flushed() -> bool:
    """Whether this thread now flushes subnormals (a subnormal times one comes out as zero)."""
    return float(th.full((4,), SUBNORMAL, dtype=th.float32).mul(1.0)[0]) == 0.0


@pytest.fixture(autouse=True)
def _needs_flush_support():
    if not th.set_flush_denormal(True):
        pytest.skip("this CPU cannot flush subnormals (torch.set_flush_denormal returned False)")
    th.set_flush_denormal(False)


def test_subnormals_are_zero_inside_the_block_only():
    assert not flushed()
    with flush_denormals() as on:
        assert on and flushed()
    assert not flushed()
    with pytest.raises(RuntimeError), flush_denormals():
        raise RuntimeError("a failing step")
    assert not flushed()  # restored after an error too


def test_the_opt_out_leaves_the_setting_alone(monkeypatch):
    monkeypatch.setenv(OPT_OUT_VARIABLE, "0")
    with flush_denormals() as on:
        assert not on and not flushed()


def test_a_flush_the_user_turned_on_stays_on():
    th.set_flush_denormal(True)
    try:
        assert flushing() and flushed()
        with flush_denormals() as on:
            assert on and flushed()
        assert flushing() and flushed()  # not turned off behind the user's back
    finally:
        th.set_flush_denormal(False)
    assert not flushing()


def test_gradient_steps_flush_and_callbacks_do_not(tiny_rcql, monkeypatch):
    model = tiny_rcql()
    in_steps, in_callbacks = [], []
    step = model._train_step

    def watched_step(data):
        in_steps.append(flushed())
        return step(data)

    class Watch(BaseCallback):
        def _on_step(self) -> bool:
            in_callbacks.append(flushed())
            return True

    monkeypatch.setattr(model, "_train_step", watched_step)
    model.learn(3, callback=Watch())
    assert in_steps == [True] * 3 and in_callbacks == [False] * 3
    assert not flushed()
