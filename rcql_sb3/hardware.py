"""What this machine's CPU can do, where it decides a setting (bf16 autocast needs bf16 units)."""

from __future__ import annotations

from pathlib import Path


def cpu_model() -> str | None:
    """:return: the CPU's model name from ``/proc/cpuinfo`` (None where there is none)."""
    try:
        return next(
            line.split(":", 1)[1].strip()
            for line in Path("/proc/cpuinfo").read_text().splitlines()
            if line.startswith("model name")
        )
    except (OSError, StopIteration):
        return None


def cpu_flags() -> list[str] | None:
    """
    :return: the CPU's AVX-512 and AMX flags (which say whether bf16 has hardware support): empty for
        a CPU without any (AVX2 only), None where ``/proc/cpuinfo`` cannot be read (not Linux)
    """
    try:
        flags = next(
            line for line in Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("flags")
        )
    except (OSError, StopIteration):
        return None
    return sorted(f for f in flags.split() if f.startswith(("avx512", "amx")))


def cpu_lacks_bf16() -> bool:
    """
    :return: True where the CPU is known to have neither AVX-512-bf16 nor AMX, so that bf16 matrix
        products are emulated (a step 2.4x slower than fp32 with AVX-512, ~15x with AVX2 only,
        FINDINGS §5 and §7); False where it has them or the flags cannot be read (not Linux)
    """
    flags = cpu_flags()
    return flags is not None and not ({"avx512_bf16", "amx_bf16"} & set(flags))


def cpu_lacks_avx512() -> bool:
    """
    :return: True where the CPU is known to have no AVX-512 at all (AVX2 only): there bf16 matrix
        products take a scalar path, ~40x slower than fp32 (FINDINGS §7); False otherwise or unknown
    """
    flags = cpu_flags()
    return flags is not None and not any(f.startswith("avx512") for f in flags)
