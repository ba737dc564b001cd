"""The compiled gradient step of RCQL (``compile=True``): ``torch.compile`` with an eager fallback.

A mixin of :class:`rcql_sb3.rcql.RCQL`, which provides the step's two halves: ``_backward`` (every loss
and one backward pass) and ``_optimize`` (the optimizers' steps and the target update), and
``_optimizers``. Compiling them fuses the step's element-wise work (benchmarks/FINDINGS.md section 5);
a failure to compile falls back to the same eager step with one warning.
"""

from __future__ import annotations

import copy
import logging
import time
import types
import warnings
from typing import Any

import torch as th

from rcql_sb3.stacklevel import user_stacklevel


class CompiledStepMixin:
    """``_compiled_gradient_step``: RCQL's ``_backward`` and ``_optimize`` under ``torch.compile``."""

    _compiled_step: Any = None
    _compile_failed: bool = False

    def _compiled_gradient_step(self, data: Any, update_target: bool) -> dict[str, th.Tensor]:
        """
        :meth:`_backward` and :meth:`_optimize` under ``torch.compile``; on failure, the eager step (with
        one warning).
        """
        first_call = self._compiled_step is None
        snapshot = None
        try:
            if first_call:
                snapshot = self._training_state()
                self._compiled_step = self._compile_gradient_step()
                start = time.perf_counter()
            backward, optimize = self._compiled_step
            # Dynamo traces the backward pass into the losses' graph only with trace_autograd_ops (else a
            # graph break). The frames of Optimizer.step are shared by every optimizer of the process and
            # compiled once per optimizer (four per model): past recompile_limit Dynamo would run them
            # eagerly, so the limit is raised for these calls.
            limit = max(th._dynamo.config.recompile_limit, 64)
            with th._dynamo.config.patch(trace_autograd_ops=True, recompile_limit=limit):
                stats = backward(data)
                optimize(update_target)
        except Exception as error:  # any failure of tracing, lowering or the C++/Triton build
            self._compile_failed = True
            self._compiled_step = None
            if snapshot is not None:
                # the compiled call may have run part of the step before failing: start it again
                self._restore_training_state(snapshot)
                redo = "repeats the failed step"
            else:
                redo = "continues from the state the failed step left"
            message = str(error).strip().splitlines()[0] if str(error).strip() else ""
            warnings.warn(
                f"{type(self).__name__}(compile=True): torch.compile failed "
                f"({type(error).__name__}: {message[:300]}); training {redo} in eager mode (same losses and "
                "updates, without the speed-up).",
                RuntimeWarning,
                stacklevel=user_stacklevel(),
            )
            for optimizer in self._optimizers().values():
                optimizer.zero_grad()
            stats = self._backward(data)
            self._optimize(update_target)
            return stats
        if first_call:
            seconds = time.perf_counter() - start
            self.record_train("compile_time_s", seconds)
            if self.verbose >= 1:
                name = type(self).__name__
                print(f"{name}: compiled the gradient step in {seconds:.1f} s (first step included)")
        return stats

    def _compile_gradient_step(self) -> tuple[Any, Any]:
        """
        The compiled (backward, optimize) pair. Two functions, called one after the other: the optimizers'
        ``step`` breaks Dynamo's graph on purpose, and resuming after it inside the losses' frame fails.
        """
        _quiet_optimizer_profiler_warning()
        mode = self.compile if isinstance(self.compile, str) else None
        if mode is None and self.device.type == "cuda":
            mode = "reduce-overhead"
        if self.device.type == "cuda" and mode in ("reduce-overhead", "max-autotune"):
            # Adam's step counters on the device: CUDA graphs capture no CPU tensors. Set here, after any
            # load_state_dict (which restores the saved groups' flags).
            for optimizer in self._optimizers().values():
                for group in optimizer.param_groups:
                    group["capturable"] = True
        options = {} if mode is None else {"mode": mode}
        return (
            th.compile(_own_code(self._backward), **options),
            th.compile(_own_code(self._optimize), **options),
        )

    def _training_state(self) -> dict[str, Any]:
        """Copies of everything one gradient step changes (networks, optimizers, RNG)."""
        return {
            "policy": copy.deepcopy(self.policy.state_dict()),
            "optimizers": {k: copy.deepcopy(o.state_dict()) for k, o in self._optimizers().items()},
            "log_ent_coef": self.log_ent_coef.detach().clone()
            if self.ent_coef_optimizer is not None
            else None,
            "rng": th.random.get_rng_state(),
            "cuda_rng": th.cuda.get_rng_state_all() if self.device.type == "cuda" else None,
        }

    def _restore_training_state(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        for name, optimizer in self._optimizers().items():
            optimizer.load_state_dict(state["optimizers"][name])
            for group in optimizer.param_groups:
                for param in group["params"]:
                    param.grad = None
        if state["log_ent_coef"] is not None:
            with th.no_grad():
                self.log_ent_coef.copy_(state["log_ent_coef"])
        th.random.set_rng_state(state["rng"])
        if state["cuda_rng"] is not None:
            th.cuda.set_rng_state_all(state["cuda_rng"])


class _DropProfilerRecordWarning(logging.Filter):
    """Drops Dynamo's "Profiler record function ... will be ignored" (see the function below)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Profiler record function")


_PROFILER_WARNING_LOGGER = "torch._dynamo.variables.ctx_manager"


def _quiet_optimizer_profiler_warning() -> None:
    """
    Every ``Optimizer.step`` opens a ``torch.autograd.profiler.record_function`` span, which Dynamo drops
    from the compiled graph with a warning in every run's log. The span only labels profiler traces, so
    dropping it changes nothing in training and the warning reads like a problem where there is none.
    Only that message of that logger is filtered; Dynamo's other warnings still show.
    """
    logger = logging.getLogger(_PROFILER_WARNING_LOGGER)
    if not any(isinstance(f, _DropProfilerRecordWarning) for f in logger.filters):
        logger.addFilter(_DropProfilerRecordWarning())


def _own_code(method: types.MethodType) -> types.MethodType:
    """
    ``method`` with a copy of its code object. Dynamo keeps one cache of compiled graphs per code object:
    with the class's own, every model of the process (a sweep, a benchmark) would add its graphs to one
    list, guard-checked at every call and capped by ``torch._dynamo.config.recompile_limit``.
    """
    func = method.__func__
    copied = types.FunctionType(
        func.__code__.replace(), func.__globals__, func.__name__, func.__defaults__, func.__closure__
    )
    return types.MethodType(copied, method.__self__)
