"""benchmarks/bench_denormal.py end to end on a tiny checkpoint folder (timings themselves are not tested)."""

from __future__ import annotations

import json

import pytest
import torch as th


@pytest.mark.parametrize("algo", ["cql", "rcql"])
def test_it_times_both_modes_and_a_flushed_step_of_a_fresh_model_is_the_plain_one(
    algo, benchmark_script, tiny_rcql, tiny_dataset_id, tmp_path
):
    if not th.set_flush_denormal(True):
        pytest.skip("this CPU cannot flush subnormals")
    th.set_flush_denormal(False)
    bench = benchmark_script("bench_denormal")
    switches = {} if algo == "rcql" else dict(relaxation=False, optimality_weighting=False)
    model = tiny_rcql(**switches)
    model.learn(3)
    folder = tmp_path / f"{algo}__tiny__s0" / "step-3"
    folder.mkdir(parents=True)
    model.save(folder / "model.zip")
    (folder / "meta.json").write_text(json.dumps({"algo": algo, "dataset": tiny_dataset_id, "step": 3}))
    out = tmp_path / "denormal.json"
    assert bench.main(["--checkpoints", str(folder), "--steps", "1", "--rounds", "2", "--out", str(out)]) == 0
    (row,) = json.loads(out.read_text())["rows"]
    assert (
        row["variant"] == "eager"
        and len(row["plain_steps_per_cpu_s"]) == len(row["flush_steps_per_cpu_s"]) == 2
    )
    assert row["backward_values"] > 0 and row["softmax_values"] > 0
    # a fresh model makes no subnormals, so the two steps from one state are the same step: this also
    # checks that the comparison restores the state, the batch and the random draws
    assert row["backward_subnormal"] == 0 and row["step_difference"] == 0.0
