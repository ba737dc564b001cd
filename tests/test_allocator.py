"""retain_freed_memory: freed activations stay mapped (no page faults at the next step), opt-outs."""

from __future__ import annotations

import ctypes.util
import json
import os
import platform
import subprocess
import sys

import pytest

import rcql_sb3.finetune
import rcql_sb3.offline

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

# In a fresh process (the settings are per process and applied once): page faults per round of
# allocating, touching and freeing four 16 MB tensors — the shape of one critic activation — before
# and after retain_freed_memory().
PROBE = """
import json, resource, sys
import torch as th
from rcql_sb3.allocator import retain_freed_memory

def faults_per_round(rounds=5):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(rounds):
        blocks = [th.ones(2, 7936, 256) for _ in range(4)]
        del blocks
    return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / rounds

faults_per_round(1)
default = faults_per_round()
applied = retain_freed_memory()
faults_per_round(4)  # glibc settles within three rounds
again = retain_freed_memory()
print(json.dumps(dict(default=default, applied=applied, again=again, retained=faults_per_round())))
"""


def probe(**env: str) -> dict:
    clean = {k: v for k, v in os.environ.items() if k not in ("MALLOC_MMAP_THRESHOLD_", "GLIBC_TUNABLES")}
    done = subprocess.run(
        [sys.executable, "-c", PROBE], env={**clean, **env}, capture_output=True, text=True, check=True
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not GLIBC, reason="glibc's malloc only")
def test_retained_memory_is_not_faulted_in_again():
    result = probe()
    assert result["applied"] and result["again"]
    # 4 × 16 MB = 16k pages of 4 KiB: glibc's defaults return most of them to the kernel at every free.
    assert result["default"] > 2000, result
    assert result["retained"] < 100, result


@pytest.mark.skipif(not GLIBC, reason="glibc's malloc only")
@pytest.mark.parametrize(
    "env",
    [
        {"RCQL_SB3_RETAIN_FREED_MEMORY": "0"},
        {"MALLOC_MMAP_THRESHOLD_": str(1 << 20)},
        {"GLIBC_TUNABLES": "glibc.malloc.trim_threshold=1048576"},
    ],
)
def test_opt_out_and_user_settings_leave_malloc_alone(env):
    result = probe(**env)
    assert not result["applied"] and not result["again"]


def test_not_glibc_is_a_no_op(monkeypatch):
    import rcql_sb3.allocator as allocator

    monkeypatch.setattr(allocator, "_applied", None)
    monkeypatch.setattr(ctypes.util, "find_library", lambda name: None)
    assert allocator.retain_freed_memory() is False


@pytest.mark.parametrize("module", [rcql_sb3.offline, rcql_sb3.finetune])
def test_learn_and_finetune_retain_freed_memory(module, monkeypatch, tiny_rcql):
    calls = []
    monkeypatch.setattr(module, "retain_freed_memory", lambda: calls.append(1) or True)
    model = tiny_rcql()
    if module is rcql_sb3.offline:
        model.learn(2)
    else:
        model.finetune(3, learning_starts=1)
    assert calls == [1]
