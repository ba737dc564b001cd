"""benchmarks/bench_finetune.py: its table reads the switch against the offline model; a stop resumes."""

from __future__ import annotations

import json
import sys

import pytest


@pytest.fixture()
def bench(benchmark_script):
    return benchmark_script("bench_finetune")


def record(algo: str, seed: int, scores: list[float]) -> dict:
    return {"algo": algo, "seed": seed, "env_steps": [0, 2000, 4000, 6000], "normalized_scores": scores}


def test_the_switch_is_read_against_the_offline_model_and_sac_has_none(bench, tmp_path):
    runs = [
        record("cql", 0, [50.0, 20.0, 40.0, 60.0]),  # -30 at the first evaluation, the lowest too
        record("cql", 1, [40.0, 30.0, 10.0, 50.0]),  # -10 first, -30 lowest
        record("sac", 0, [1.0, 5.0, 9.0, 7.0]),
    ]
    summary = bench.summarise(runs[1])
    assert (summary["first_change"], summary["dip"], summary["dip_env_step"]) == (-10.0, -30.0, 4000)
    assert summary["online_mean"] == pytest.approx(30.0) and summary["final_score"] == 50.0
    assert bench.summarise(runs[2])["dip"] is None  # no offline model, no switch
    for run in runs:
        (tmp_path / f"{run['algo']}__s{run['seed']}.json").write_text(json.dumps(run))
    rows = {line.split(" | ")[0].lstrip("| "): line for line in bench.finetune_table(tmp_path)[2:]}
    assert rows["cql"].endswith("| -20.0 ± 10.0 | -30.0 ± 0.0 | 35.0 ± 5.0 | 55.0 ± 5.0 |")
    assert rows["sac"].endswith("| sac | 1 | 1.0 | 5.0 | 9.0 | 7.0 | – | – | 7.0 | 7.0 |")  # one seed: no ±
    other = {**record("rcql", 0, [1.0, 2.0]), "env_steps": [0, 5000]}
    (tmp_path / "rcql__s0.json").write_text(json.dumps(other))
    assert bench.finetune_table(tmp_path)[-1] == "Not in this table (evaluated at other env steps): rcql__s0."


def test_a_stopped_offline_phase_resumes_and_its_checkpoint_goes_with_the_record(
    bench, benchmark_script, tiny_dataset_id, tmp_path, monkeypatch
):
    results = tmp_path / "results"
    folder = results / "checkpoints" / "cql__s0"
    argv = [
        "bench_finetune.py", "--dataset", tiny_dataset_id, "--algos", "cql", "--seeds", "0",
        "--offline-steps", "6", "--online-steps", "4", "--eval-freq", "2", "--eval-episodes", "1",
        "--results", str(results), "--logs", str(tmp_path / "logs"),
        "-params", "policy_kwargs:dict(net_arch=[16, 16])", "batch_size:16", "n_action_samples:2",
    ]  # fmt: skip
    seen = []
    real = bench.run_offline_online

    def stopped_once(algo, args, seed):
        if not seen:  # the first attempt: stopped (here: an error) after a checkpoint at step 4
            from stopping import Kill

            import rcql_sb3.experiment as experiment

            train = experiment.run_training
            monkeypatch.setattr(experiment, "run_training", lambda **kw: train(**kw, callbacks=[Kill(5)]))
            seen.append(1)
            try:
                return real(algo, args, seed)
            finally:
                monkeypatch.setattr(experiment, "run_training", train)
        return real(algo, args, seed)

    monkeypatch.setattr(bench, "run_offline_online", stopped_once)
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(KeyboardInterrupt):
        bench.main()
    assert (folder / "step-4" / "meta.json").is_file()
    bench.main()
    done = json.loads((results / "cql__s0.json").read_text())
    assert done["resumed_from"] == 4 and done["env_steps"] == [0, 2, 4]
    assert done["resolved_hyperparams"]["batch_size"] == 16 and done["online_steps_per_second"] > 0
    assert 0 <= done["offline_pretrain_time_s"] < done["offline_train_time_s"]
    assert not folder.exists()
    # each evaluation's model is kept, offline and online, for evaluating the curve again
    (run,) = (tmp_path / "logs" / "cql__s0" / "cql").iterdir()
    assert {p.name for p in (run / "finetune").glob("rl_model_*.zip")} == {
        "rl_model_2_steps.zip",
        "rl_model_4_steps.zip",
    }
    assert (run / "rl_model_6_steps.zip").is_file()
    assert done["run_path"] == str(run)
    # --reevaluate: the switch's model, each evaluation's and the final one, evaluated again
    benchmark_script("reevaluate")  # its sibling, imported as the script imports it
    monkeypatch.setattr(sys, "argv", [*argv, "--reevaluate", "2"])
    bench.main()
    again = json.loads((results / "cql__s0.json").read_text())["reevaluation"]
    assert again["episodes"] == 2 and again["env_steps"] == [0, 2, 4] and len(again["sems"]) == 3
    del done["run_path"]  # a record written before run_path was kept: its folder is found under --logs
    assert bench.find_run_folder(tmp_path / "logs", done) == run
    (row,) = bench.reevaluation_table(results)[2:]
    assert row.startswith("| cql seed 0 | 2 | ") and row.count("±") == 4
