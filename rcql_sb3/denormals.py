"""
Flush-to-zero for the gradient steps.

The CQL penalty is a log-sum-exp over the Q values of M sampled actions per state. Where the critic
ranks a state's samples far apart, softmax weights land below float32's smallest normal number
(1.2e-38), and subnormal values (0.2-0.7% of the gradients flowing out of the layers' matrix products,
in four 100k-run checkpoints) reach the backward matrix products, where every vector instruction that
meets one takes a slow microcode path. With them flushed to zero a step ran x1.12-x1.54 as fast in
CPU time at one thread (x1.47 eager and x1.54 compiled for CQL on hopper-random at 50k steps, where a
state's sampled Q values spread over ~950; ``benchmarks/bench_denormal.py``, results/denormal.json).
Flushing changes only values below 1.2e-38, which are below the rounding of every sum they enter: in
all four checkpoints one step from the same state gave bitwise the same parameters either way.

It is scoped to the gradient steps: the env, evaluation callbacks and the user's code between steps
run with the floating-point settings they had, a flush the user turned on themselves
(``torch.set_flush_denormal(True)``) included: torch cannot report the setting, so it is read off
the arithmetic (a subnormal times two comes out as zero only while flushing).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import torch as th

#: Set to ``0`` to leave the flush-to-zero setting alone.
OPT_OUT_VARIABLE = "RCQL_SB3_FLUSH_DENORMAL"

# A subnormal double. torch's flush sets the thread's MXCSR (flush-to-zero, denormals-are-zero), which
# Python's own float arithmetic obeys too: no tensor is made or read back inside a training step.
_SUBNORMAL = 1e-310


def flushing() -> bool:
    """Whether this thread flushes subnormal floats to zero now (``torch.set_flush_denormal``)."""
    return _SUBNORMAL * 2.0 == 0.0


@contextlib.contextmanager
def flush_denormals() -> Iterator[bool]:
    """
    Flush subnormal floats to zero on this thread (``torch.set_flush_denormal``) inside the block.

    Does nothing where ``RCQL_SB3_FLUSH_DENORMAL=0`` or where the CPU cannot (torch says so: x86 with
    SSE3 can). Only the calling thread's setting changes: a step at one thread (the benchmark's runs) is
    covered whole; at several, torch's other intra-op threads keep theirs.

    A flush already on (the user's ``torch.set_flush_denormal(True)``) stays on after the block.

    :return: (as the ``with`` target) whether flushing is on inside the block.
    """
    if os.environ.get(OPT_OUT_VARIABLE, "1") == "0":
        yield flushing()
        return
    if flushing():  # the user's own setting: theirs to keep after the block
        yield True
        return
    on = th.set_flush_denormal(True)
    try:
        yield on
    finally:
        if on:
            th.set_flush_denormal(False)
