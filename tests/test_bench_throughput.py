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
