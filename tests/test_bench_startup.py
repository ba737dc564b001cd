"""benchmarks/bench_startup.py end to end on one tool (timings themselves are not tested)."""

from __future__ import annotations

import json


def test_it_times_help_beside_the_torch_import_and_names_what_each_imported(benchmark_script, tmp_path):
    bench = benchmark_script("bench_startup")
    out = tmp_path / "startup.json"
    assert bench.main(["--rounds", "1", "--tools", "plot", "--out", str(out)]) == 0
    results = json.loads(out.read_text())["results"]
    assert set(results) == {bench.REFERENCE, "plot"}
    assert {"torch", "stable_baselines3"} <= set(results[bench.REFERENCE]["imported"])
    assert not {"torch", "stable_baselines3"} & set(results["plot"]["imported"])
    assert all(r["cpu_s"] > 0 and len(r["cpu_s_all"]) == 1 for r in results.values())
