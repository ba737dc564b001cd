"""
glibc malloc settings for the training loop.

A CQL step allocates and frees the same few large activations every step ((n_critics, B·M, 256)
float32: 16 MB at batch 256 with M = 31 actions per state). With glibc's default settings those
blocks are handed back to the kernel when freed (``mmap``'d or trimmed from the top of the heap)
and mapped afresh at the next step, so every step pays 12–21k page faults, each zeroing a fresh
4 KiB page. Raising the mmap threshold and the trim threshold keeps freed blocks in the heap for the
next step: one thread, Hopper and HalfCheetah dims, CQL and RCQL, eager and compiled, the step ran
×1.10–×1.42 as fast in CPU time (median ×1.2) for at most 27 MiB more peak memory
(``benchmarks/bench_allocator.py``, results/allocator.json). It changes when memory goes back to the
operating system, never what is computed.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

# mallopt parameter numbers from glibc's <malloc.h>.
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3

#: The largest mmap threshold glibc accepts on 64-bit (half its maximal heap size).
MMAP_THRESHOLD = 32 * 1024 * 1024
#: Free memory at the top of the heap kept before trimming.
TRIM_THRESHOLD = 1024 * 1024 * 1024

#: Set to ``0`` to leave malloc's settings alone.
OPT_OUT_VARIABLE = "RCQL_SB3_RETAIN_FREED_MEMORY"

_applied: bool | None = None


def _user_tuned_malloc() -> bool:
    """Whether the user already set malloc's thresholds through the environment (theirs win)."""
    tunables = os.environ.get("GLIBC_TUNABLES", "")
    return (
        "MALLOC_MMAP_THRESHOLD_" in os.environ
        or "MALLOC_TRIM_THRESHOLD_" in os.environ
        or "glibc.malloc.mmap_threshold" in tunables
        or "glibc.malloc.trim_threshold" in tunables
    )


def retain_freed_memory() -> bool:
    """
    Keep freed blocks up to 32 MiB in glibc's heap instead of returning them to the kernel.

    Called once per process by ``learn()`` and ``finetune()``; later calls return the first answer.
    Does nothing when the C library is not glibc (macOS, Windows, musl), when
    ``RCQL_SB3_RETAIN_FREED_MEMORY=0``, or when ``MALLOC_MMAP_THRESHOLD_``, ``MALLOC_TRIM_THRESHOLD_``
    or ``GLIBC_TUNABLES`` already set the thresholds. The process's resident memory then stays near
    its peak after large frees (up to 1 GiB kept at the top of the heap).

    :return: whether the settings are in effect.
    """
    global _applied
    if _applied is not None:
        return _applied
    _applied = False
    if os.environ.get(OPT_OUT_VARIABLE, "1") == "0" or _user_tuned_malloc():
        return _applied
    name = ctypes.util.find_library("c")
    if name is None:
        return _applied
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # noqa: B018 -- glibc only: musl has mallopt as a no-op stub
    except (OSError, AttributeError):
        return _applied
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    # The trim threshold first: setting either one turns off glibc's dynamic adjustment of both.
    _applied = bool(mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD)) and bool(
        mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD)
    )
    return _applied
