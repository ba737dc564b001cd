"""RCQL(compile=True): the compiled gradient step against the eager one, save/load, fallback on failure.

Compiling takes tens of seconds, so the networks are tiny and each precision compiles once per session
(module-scoped fixtures); the fallback tests replace ``torch.compile`` and compile nothing.
"""

from __future__ import annotations

import logging
import warnings
import zipfile

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import torch._inductor.config as inductor_config

from rcql_sb3 import RCQL

TINY = dict(
    batch_size=16,
    n_action_samples=2,
    behavior_pretrain_steps=5,
    behavior_refit_freq=1000,
    cluster_size=10,
    policy_kwargs=dict(net_arch=[16, 16]),
    seed=0,
    device="cpu",
)
N_STEPS = 20


def tiny_data(n: int = 300, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n + 1, 11)).astype(np.float32)
    timeouts = np.zeros(n, dtype=bool)
    timeouts[-1] = True
    return {
        "observations": obs[:-1],
        "next_observations": obs[1:],
        "actions": rng.uniform(-0.9, 0.9, (n, 3)).astype(np.float32),
        "rewards": rng.standard_normal(n).astype(np.float32),
        "terminals": np.zeros(n, dtype=bool),
        "timeouts": timeouts,
    }


@pytest.fixture(scope="module")
def env():
    return gym.make("Hopper-v5")


def run(env, compile: bool, precision: str) -> tuple[RCQL, dict[str, th.Tensor], list[dict[str, float]]]:
    """A model after pre-training and N_STEPS gradient steps: (model, initial parameters, per-step stats)."""
    model = RCQL("MlpPolicy", env, dataset=tiny_data(), compile=compile, precision=precision, **TINY)
    model.learn(0)  # pre-training only (eager), so that both runs start the gradient steps alike
    initial = {k: v.clone() for k, v in model.policy.state_dict().items()}
    th.manual_seed(1)
    stats = []
    for _ in range(N_STEPS):
        step = model._train_step(model.replay_buffer.sample(model.batch_size))
        stats.append({k: float(v) for k, v in step.items()})
    return model, initial, stats


@pytest.fixture(scope="module", params=["fp32", "bf16"])
def twins(request, env):
    """An eager and a compiled run of the same seed, with inductor drawing random numbers as eager does."""
    with inductor_config.patch(fallback_random=True):
        eager = run(env, False, request.param)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            compiled = run(env, True, request.param)
    assert not [w for w in caught if "torch.compile failed" in str(w.message)]
    return request.param, eager, compiled


def test_compiled_step_equals_eager_step(twins):
    precision, (eager, initial, eager_stats), (compiled, _, compiled_stats) = twins
    assert compiled._compiled_step is not None and not compiled._compile_failed
    compiled.write_pending_train()  # logged with the next row of losses
    assert compiled.logger.name_to_value["train/compile_time_s"] > 0
    # Losses and statistics of every step; float tolerance (inductor fuses and reorders the arithmetic;
    # bf16 rounds where the eager kernels and the fused ones differ).
    rtol, atol = (1e-4, 1e-4) if precision == "fp32" else (2e-2, 2e-2)
    assert compiled_stats[0].keys() == eager_stats[0].keys()
    for step, (c, e) in enumerate(zip(compiled_stats, eager_stats, strict=True)):
        for key in e:
            assert c[key] == pytest.approx(e[key], rel=rtol, abs=atol), (step, key)
    # Parameters after N_STEPS: the compiled run's distance from the eager one, relative to how far
    # training moved them (a skipped update would give 1).
    tol = 1e-2 if precision == "fp32" else 5e-2
    eager_state, compiled_state = eager.policy.state_dict(), compiled.policy.state_dict()
    for key, value in eager_state.items():
        moved = float((value - initial[key]).norm())
        if moved > 0:
            assert float((compiled_state[key] - value).norm()) <= tol * moved, key
    assert float(compiled.log_ent_coef.detach()) == pytest.approx(
        float(eager.log_ent_coef.detach()), rel=1e-3
    )


def test_compiled_model_saves_loads_and_predicts(twins, env, tmp_path, monkeypatch):
    _, (eager, _, _), (compiled, _, _) = twins
    obs = np.stack([env.observation_space.sample() for _ in range(4)])
    actions, _ = compiled.predict(obs, deterministic=True)
    compiled.save(tmp_path / "compiled.zip")
    eager.save(tmp_path / "eager.zip")
    with zipfile.ZipFile(tmp_path / "compiled.zip") as a, zipfile.ZipFile(tmp_path / "eager.zip") as b:
        assert sorted(a.namelist()) == sorted(b.namelist())  # nothing compiled is saved

    def no_compile(*args, **kwargs):
        raise AssertionError("loading and predicting must not compile")

    monkeypatch.setattr(th, "compile", no_compile)
    loaded = RCQL.load(tmp_path / "compiled.zip", env=env, device="cpu")
    assert loaded.compile and loaded._compiled_step is None
    np.testing.assert_allclose(loaded.predict(obs, deterministic=True)[0], actions, atol=1e-6)
    for key, value in compiled.policy.state_dict().items():
        assert th.equal(value, loaded.policy.state_dict()[key]), key


def _failing_compile(fn, **kwargs):
    raise RuntimeError("no C++ compiler found")


def _compile_failing_in_the_optimizer_step(fn, **kwargs):
    """The backward compiles; the optimizers' function steps every network, then fails (a late error)."""
    if fn.__name__ != "_optimize":
        return fn

    def wrapped(*args, **kw):
        fn(*args, **kw)
        raise RuntimeError("C++ compile error in the optimizer's graph")

    return wrapped


@pytest.mark.parametrize("fake_compile", [_failing_compile, _compile_failing_in_the_optimizer_step])
def test_compile_failure_falls_back_to_eager_with_one_warning(env, monkeypatch, fake_compile):
    eager = RCQL("MlpPolicy", env, dataset=tiny_data(), **TINY)
    eager.learn(10)
    monkeypatch.setattr(th, "compile", fake_compile)
    model = RCQL("MlpPolicy", env, dataset=tiny_data(), compile=True, **TINY)
    with pytest.warns(RuntimeWarning, match="torch.compile failed") as caught:
        model.learn(10)
    assert len([w for w in caught if "torch.compile failed" in str(w.message)]) == 1
    assert model._compile_failed
    # the eager run, bit for bit: the failed step was started again from the state before it
    for key, value in eager.policy.state_dict().items():
        assert th.equal(value, model.policy.state_dict()[key]), key


def test_compile_takes_a_bool_or_a_torch_compile_mode(env):
    with pytest.raises(ValueError, match="compile must be True, False, 'default', .* or 'max-autotune-no"):
        RCQL("MlpPolicy", env, dataset=tiny_data(), compile="fastest", **TINY)
    model = RCQL("MlpPolicy", env, dataset=tiny_data(), compile="max-autotune-no-cudagraphs", **TINY)
    assert model.compile == "max-autotune-no-cudagraphs"


def test_compiling_silences_only_dynamos_profiler_span_warning(env, monkeypatch):
    from rcql_sb3.compiled import _PROFILER_WARNING_LOGGER

    logger = logging.getLogger(_PROFILER_WARNING_LOGGER)
    monkeypatch.setattr(logger, "filters", list(logger.filters))  # the filter stays this test's
    seen: list[str] = []

    class Collect(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            seen.append(record.getMessage())

    handler = Collect(level=logging.WARNING)
    logger.addHandler(handler)
    try:
        model = RCQL("MlpPolicy", env, dataset=tiny_data(), compile=True, **TINY)
        model._compile_gradient_step()  # torch.compile is lazy: this only wraps the two halves
        model._compile_gradient_step()  # installs its filter once
        logger.warning("Profiler record function %s will be ignored", th.autograd.profiler.record_function)
        logger.warning("Graph break from %s", "somewhere")
    finally:
        logger.removeHandler(handler)
    assert seen == ["Graph break from somewhere"]
    assert sum(type(f).__name__ == "_DropProfilerRecordWarning" for f in logger.filters) == 1
