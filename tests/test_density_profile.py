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
    assert low["k_uniform_mean"] == 0.0 and high["k_uniform_mean"] > 0.99
    assert 0.0 < low["policy_gap_per_joint"] < 2.0
    # k under the defaults' C = ρ: the same π_β' (both models start from seed 0) whatever the model's own C
    assert low["k_mean_at_default_c"] == high["k_mean_at_default_c"]
    for row in (low, high):
        assert set(row["k_mean_at_default_c"]) == {"data", "policy", "uniform"}
        assert all(0.0 <= k <= 1.0 for k in row["k_mean_at_default_c"].values())

    # Entries whose models are gone are kept (a fresh checkout has no run folders).
    for algo in ("rcql", "cql"):
        (tmp_path / algo / f"{task_name(tiny_dataset_id)}.zip").unlink()
    assert density_profile.main(["--results", str(records), "--out", str(out)]) == 0
    assert {(r["seed"], r["step"]) for r in json.loads(out.read_text())["runs"]} == set(rows)


def test_bounds_count_the_action_values_on_the_box_and_are_kept(benchmark_script, minari_root, tmp_path):
    """``--bounds``: clipped actions (exactly on ±1) are counted per value, per transition and per joint."""
    from rcql_sb3.data import write_minari_dataset

    density_profile = benchmark_script("density_profile")
    rng = np.random.default_rng(0)
    n = 40  # Pendulum: one joint, bounds ±2, so the counts are on the scaled box
    actions = rng.uniform(-1.9, 1.9, size=(n, 1)).astype(np.float32)
    actions[:10], actions[10:14] = 2.0, -2.0  # on a bound
    actions[14:16] = 1.9999  # within 1e-4 of +1 once scaled (5e-5 from it), not on it
    episode = {"observations": rng.normal(size=(n + 1, 3)).astype(np.float32), "actions": actions,
               "rewards": np.zeros(n), "terminations": np.zeros(n, bool),
               "truncations": np.r_[np.zeros(n - 1, bool), True]}  # fmt: skip
    task = "test/pendulum/clipped-v0"
    write_minari_dataset(task, [episode], "Pendulum-v1", ref_min_score=-1000.0, ref_max_score=0.0,
                         data_path=minari_root, overwrite=True)  # fmt: skip
    out = tmp_path / "profile.json"
    argv = ["--results", str(tmp_path / "none"), "--out", str(out)]
    assert density_profile.main([*argv, "--bounds", task]) == 0
    (bounds,) = json.loads(out.read_text())["action_bounds"]
    assert bounds["task"] == task and bounds["n_transitions"] == n and bounds["action_dim"] == 1
    assert bounds["share_values_on_bound"] == 14 / n
    assert bounds["share_values_within_0.0001"] == 16 / n
    assert bounds["share_transitions_with_value_on_bound"] == 14 / n
    assert bounds["share_on_bound_per_joint"] == [14 / n]
    # a later run without --bounds keeps them
    assert density_profile.main(argv) == 0
    assert json.loads(out.read_text())["action_bounds"] == [bounds]
