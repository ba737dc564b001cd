"""benchmarks/reevaluate.py: many-episode re-evaluation of the 100k runs' final models."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from rcql_sb3 import RCQL

TASK = "bench/hopper/medium-v0"


def finished_run(root, algo: str, seed: int, dataset: str) -> dict:
    """A record as run_quality.py writes it, and the run folder's final model (untrained, tiny)."""
    run_path = root / algo / f"run_s{seed}"
    run_path.mkdir(parents=True)
    model = RCQL("MlpPolicy", gym.make("Hopper-v5"), dataset=dataset, batch_size=16,
                 policy_kwargs={"net_arch": [16]}, seed=seed, device="cpu")  # fmt: skip
    model.save(run_path / "bench-hopper-medium-v0.zip")  # <run_path>/<task>.zip
    record = {
        "algo": algo,
        "task": TASK,
        "seed": seed,
        "timesteps": [5000, 10000],
        "final_score": 2.0,
        "last3_score": 1.5,
        "run_path": str(run_path),
    }
    (root / "records" / f"{algo}__hopper-medium-v0__s{seed}.json").write_text(json.dumps(record))
    return record


def test_reevaluation_scores_each_final_and_pairs_rcql_with_cql(
    benchmark_script, tiny_dataset_id, tmp_path, monkeypatch
):
    reevaluate = benchmark_script("reevaluate")
    (tmp_path / "records").mkdir()
    for algo in ("cql", "rcql"):
        finished_run(tmp_path, algo, 0, tiny_dataset_id)
    out = tmp_path / "reevaluation.json"
    argv = ["--results", str(tmp_path / "records"), "--episodes", "3", "--out", str(out)]
    assert reevaluate.main(argv) == 0
    result = json.loads(out.read_text())
    runs = {r["algo"]: r for r in result["runs"]}
    assert set(runs) == {"cql", "rcql"}
    for run in runs.values():
        assert len(run["normalized_scores"]) == 3 and run["step"] == 10000
        assert np.isclose(run["mean"], np.mean(run["normalized_scores"]))
        assert 0.0 <= run["time_limit_share"] <= 1.0
    (difference,) = result["differences"]
    assert np.isclose(difference["rcql_minus_cql"], runs["rcql"]["mean"] - runs["cql"]["mean"])
    assert difference["in_training_last3"] == 0.0

    # Seeded starts: the same model gives the same episodes again (models removed: entries are kept).
    first = runs["cql"]["normalized_scores"]
    out.write_text(json.dumps({"runs": [], "differences": []}))
    assert reevaluate.main(argv) == 0
    assert json.loads(out.read_text())["runs"][0]["normalized_scores"] == first
    # a rerun of the cell (same last step, other evaluations) is re-evaluated, not taken from the file
    rerun = tmp_path / "records" / "cql__hopper-medium-v0__s0.json"
    rerun.write_text(json.dumps(dict(json.loads(rerun.read_text()), final_score=3.0)))
    assert reevaluate.main(argv) == 0
    assert {r["algo"]: r for r in json.loads(out.read_text())["runs"]}["cql"]["in_training_final"] == 3.0
    for algo in ("cql", "rcql"):
        (tmp_path / algo / "run_s0" / "bench-hopper-medium-v0.zip").unlink()
    assert reevaluate.main(argv) == 0
    assert {r["algo"] for r in json.loads(out.read_text())["runs"]} == {"cql", "rcql"}

    # a mistyped --results, or another folder's records against this --out, stop before writing anything
    before = out.read_text()
    (tmp_path / "other" / "records").mkdir(parents=True)
    for results in (tmp_path / "nope", tmp_path / "other" / "records"):
        with pytest.raises(SystemExit) as stop:
            reevaluate.main(["--results", str(results), "--episodes", "3", "--out", str(out)])
        assert stop.value.code == 2
    finished_run(tmp_path / "other", "cql", 2, tiny_dataset_id)
    with pytest.raises(SystemExit) as stop:
        reevaluate.main(
            ["--results", str(tmp_path / "other" / "records"), "--episodes", "3", "--out", str(out)]
        )
    assert stop.value.code == 2 and out.read_text() == before

    # RESULTS.md's table of them (make_results imports the sibling script, as when run from benchmarks/)
    pytest.importorskip("matplotlib")
    monkeypatch.syspath_prepend(str(Path(reevaluate.__file__).parent))
    lines = benchmark_script("make_results").reevaluation_section(out)
    assert lines[1] == "### Final policies re-evaluated (100k)"
    rows = [line for line in "\n".join(lines).splitlines() if line.startswith(f"| {TASK} |")]
    assert len(rows) == 3  # cql, rcql, and their difference for seed 0
    assert benchmark_script("make_results").reevaluation_section(tmp_path / "none.json") == []
    heldout = benchmark_script("make_results").reevaluation_section(out, "Held-out seed's final policies")
    assert heldout[1] == "### Held-out seed's final policies" and heldout[2:] == lines[2:]


def test_a_checkpoint_is_reevaluated_beside_its_steps_own_evaluation(
    benchmark_script, tiny_dataset_id, tmp_path, monkeypatch
):
    from rcql_sb3.experiment import run_training

    reevaluate = benchmark_script("reevaluate")
    run_training(algo="cql", dataset=tiny_dataset_id, n_timesteps=20, seed=0, log_folder=tmp_path / "logs",
                 hyperparams={"policy_kwargs": "dict(net_arch=[16])", "batch_size": 16}, eval_freq=10,
                 eval_episodes=2, device="cpu", verbose=0, checkpoint_dir=tmp_path / "ckpt" / "cql__tiny__s0",
                 checkpoint_freq=10)  # fmt: skip
    (tmp_path / "records").mkdir()
    out = tmp_path / "reevaluation.json"
    folder = tmp_path / "ckpt" / "cql__tiny__s0" / "step-20"
    argv = ["--results", str(tmp_path / "records"), "--out", str(out), "--checkpoints", str(folder)]
    assert reevaluate.main([*argv, "--checkpoint-episodes", "3"]) == 0
    (row,) = json.loads(out.read_text())["checkpoints"]
    assert (row["algo"], row["seed"], row["step"], row["episodes"]) == ("cql", 0, 20, 3)
    with np.load(next((tmp_path / "logs").glob("cql/*/evaluations.npz"))) as evaluations:
        assert np.isclose(row["in_training"], evaluations["normalized_scores"][-1].mean())
    with pytest.raises(SystemExit):  # nothing to re-evaluate at all: an error, the file untouched
        reevaluate.main(argv[:4])
    finished_run(tmp_path, "cql", 0, tiny_dataset_id)
    assert reevaluate.main([*argv[:4], "--episodes", "2"]) == 0  # a later call without it keeps it
    assert len(json.loads(out.read_text())["checkpoints"]) == 1
    assert [r["algo"] for r in json.loads(out.read_text())["runs"]] == ["cql"]
    pytest.importorskip("matplotlib")
    monkeypatch.syspath_prepend(str(Path(reevaluate.__file__).parent))
    text = "\n".join(benchmark_script("make_results").reevaluation_section(out))
    assert "| rcqltest/hopper/tiny-v0 | cql | 0 | 20 | 3 |" in text
