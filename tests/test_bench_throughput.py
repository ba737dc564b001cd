"""benchmarks/bench_throughput.py runs end to end (its --device cuda run must work in one command)."""

from __future__ import annotations

import json
import sys


def test_throughput_benchmark_writes_its_table(benchmark_script, tmp_path, monkeypatch):
    bench = benchmark_script("bench_throughput")
    out = tmp_path / "throughput.json"
    argv = [
        "bench_throughput.py", "--tasks", "hopper", "--variants", "cql-fp32", "--rounds", "1", "--steps", "1",
        "--out", str(out), "--note", "test",
    ]  # fmt: skip
    monkeypatch.setattr(sys, "argv", argv)
    bench.main()
    result = json.loads(out.read_text())
    assert result["note"] == "test" and result["machine"]["device"] == "cpu"
    assert {(r["task"], r["name"]) for r in result["results"]} >= {
        ("hopper", "plain-fp32"),
        ("hopper", "cql-fp32"),
    }
    assert all(r["steps_per_s"] > 0 for r in result["results"])


def test_cuda_without_a_gpu_is_one_clear_error(benchmark_script, tmp_path, monkeypatch, capsys):
    import pytest
    import torch as th

    if th.cuda.is_available():
        pytest.skip("a CUDA device is here: the --device cuda run is the real one")
    bench = benchmark_script("bench_throughput")
    monkeypatch.setattr(
        sys, "argv", ["bench_throughput.py", "--device", "cuda", "--out", str(tmp_path / "t.json")]
    )
    with pytest.raises(SystemExit) as exit_info:
        bench.main()
    assert exit_info.value.code == 2 and "sees no CUDA device" in capsys.readouterr().err
    assert not (tmp_path / "t.json").exists()
