"""The stop signal of checkpointed trainings, in a module that imports neither torch nor SB3.

:data:`STOP_SIGNAL` (``SIGUSR1``; batch schedulers send it ahead of a stop, e.g. SLURM's
``--signal=USR1@60``) sent to a process inside :func:`stop_signal_checkpoints` makes the checkpointed
training that :class:`StopRequests` holds write a checkpoint at its next gradient step and stop
(:class:`rcql_sb3.checkpoint.TrainingCheckpointCallback` does both); with no such training it interrupts
at once, as Ctrl-C does. The command-line tools enter the block before a run checks its flags and
dataset, so it must not cost them the seconds of importing torch.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any, ClassVar, Protocol

# "checkpoint now and stop" (POSIX; None where the platform has no SIGUSR1)
STOP_SIGNAL: int | None = getattr(signal, "SIGUSR1", None)


class Stoppable(Protocol):
    """A training that stops at its next gradient step once ``stop_requested`` is set."""

    stop_requested: bool


class StopRequests:
    """Where the stop signal goes: the state is the process's, so it lives on the class."""

    # The training that takes the stop signal: from the first gradient step (a stop during the behavior
    # pre-training interrupts it at once instead of waiting minutes for step 1) to the last.
    training: ClassVar[Stoppable | None] = None
    # Set once a stop's checkpoint is written: a second signal then leaves the stop to finish (saving
    # the model, marking the run) instead of interrupting it.
    stopping: ClassVar[bool] = False

    @classmethod
    def end_training(cls) -> None:
        """
        No training takes the stop signal any more (learn() ended, normally or by an exception: SB3
        calls ``on_training_end`` only when it ends normally, so callers of ``learn`` clear it too).
        """
        cls.training = None


def _stop_at_next_step(signum: int, frame: object) -> None:
    if StopRequests.stopping:  # the checkpoint is written: let the stop finish
        return
    training = StopRequests.training
    if training is None:  # nothing checkpointed going on: as Ctrl-C
        raise KeyboardInterrupt(f"signal {signum}")
    training.stop_requested = True  # a step stopped half-way could not be resumed exactly


@contextlib.contextmanager
def stop_signal_checkpoints() -> Iterator[None]:
    """
    Inside the block, :data:`STOP_SIGNAL` stops a checkpointed training at its next gradient step, with
    a checkpoint of that step (:class:`rcql_sb3.checkpoint.CheckpointStop`), and interrupts anything
    else at once (``KeyboardInterrupt``). Without the block the signal's default ends the process. Only
    the main thread takes signals: elsewhere, or without SIGUSR1, it does nothing.
    """
    if STOP_SIGNAL is None or threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(STOP_SIGNAL, _stop_at_next_step)
    try:
        yield
    finally:
        signal.signal(STOP_SIGNAL, previous)
        StopRequests.end_training()
        StopRequests.stopping = False


def run_stoppable(main: Callable[[], Any]) -> Any:
    """
    Call a runner's ``main`` inside :func:`stop_signal_checkpoints`; a stop (the signal, Ctrl-C) ends the
    process with ``stopped: <why>`` on stderr and exit code 1 instead of a traceback.

    :return: what ``main`` returns
    """
    with stop_signal_checkpoints():
        try:
            return main()
        except KeyboardInterrupt as e:
            raise SystemExit(f"stopped: {e}") from None
