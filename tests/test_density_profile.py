"""benchmarks/density_profile.py: where an RCQL model's C sits in its dataset's π_β' density."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np

from rcql_sb3 import RCQL
from rcql_sb3.experiment.folder import task_name


def saved_model(path, dataset: str, **kwargs) -> None:
    model = RCQL("MlpPolicy", gym.make("Hopper-v5"), dataset=dataset, batch_size=16, cluster_size=5,
                 policy_kwargs={"net_arch": [16]}, seed=0, device="cpu", **kwargs)  # fmt: skip
    path.parent.mkdir(parents=True, exist_ok=True)
    model.save(path)


def test_profile_places_c_in_the_data_density_and_skips_models_without_relaxation(
    benchmark_script, tiny_dataset_id, tmp_path
):
    density_profile = benchmark_script("density_profile")
    records = tmp_path / "records"
    records.mkdir()
    for algo, relaxation in (("rcql", True), ("cql", False)):
        run_path = tmp_path / algo
        saved_model(run_path / f"{task_name(tiny_dataset_id)}.zip", tiny_dataset_id, relax_log_c=-50.0)
        record = {"algo": algo, "task": tiny_dataset_id, "seed": 0, "run_path": str(run_path),
                  "resolved_hyperparams": {"relaxation": relaxation}}  # fmt: skip
        (records / f"{algo}.json").write_text(json.dumps(record))
    # A checkpoint folder, as taken out of the git history: its meta names the run.
    checkpoint = tmp_path / "checkpoints" / "run" / "step-30"
    saved_model(checkpoint / "model.zip", tiny_dataset_id, relax_log_c=50.0)
    meta = {"algo": "rcql", "dataset": tiny_dataset_id, "seed": 1}
    (checkpoint / "meta.json").write_text(json.dumps(meta))

    out = tmp_path / "profile.json"
    argv = ["--results", str(records), "--checkpoints", str(checkpoint), "--out", str(out)]
    assert density_profile.main(argv + ["--n-samples", "100"]) == 0
    rows = {(r["seed"], r["step"]): r for r in json.loads(out.read_text())["runs"]}
    assert set(rows) == {(0, None), (1, 30)}  # the CQL model has no C and is left out
    low, high = rows[(0, None)], rows[(1, 30)]
    assert low["n_samples"] == 100 and low["action_dim"] == 3
    assert np.isclose(low["log_uniform_density"], -3 * np.log(2.0))
    # log C far below every density: k = 0 everywhere; far above: k > 0 on every action, and ≈ 1.
    assert low["log_c"] == -50.0 and low["share_data_penalised"] == 0.0 and low["k_data_mean"] == 0.0
    assert high["share_data_penalised"] == 1.0 and high["share_policy_penalised"] == 1.0
    assert high["k_data_mean"] > 0.99 and high["k_policy_mean"] > 0.99
    data = low["log_density_data"]
    assert data["q05"] <= data["q50"] <= data["q95"]

    # Entries whose models are gone are kept (a fresh checkout has no run folders).
    for algo in ("rcql", "cql"):
        (tmp_path / algo / f"{task_name(tiny_dataset_id)}.zip").unlink()
    assert density_profile.main(["--results", str(records), "--out", str(out)]) == 0
    assert {(r["seed"], r["step"]) for r in json.loads(out.read_text())["runs"]} == set(rows)
