"""benchmarks/run_quality.py: a rerun resumes an unfinished run from its checkpoint, then drops it."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest
import yaml
from stopping import Kill

from rcql_sb3.experiment import run_training
from rcql_sb3.experiment.algos import constructor_defaults
from rcql_sb3.experiment.records import machine_info


@pytest.fixture()
def run_quality(benchmark_script):
    return benchmark_script("run_quality")


def test_rerunning_the_runner_resumes_a_stopped_run(run_quality, tiny_dataset_id, tmp_path, monkeypatch):
    results, logs = tmp_path / "results", tmp_path / "logs"
    name = f"bc__{run_quality.task_slug(tiny_dataset_id)}__s0"
    with pytest.raises(KeyboardInterrupt):  # the runner's first attempt, stopped after step 10's checkpoint
        run_training(
            algo="bc",
            dataset=tiny_dataset_id,
            n_timesteps=20,
            seed=0,
            log_folder=logs / "bc",
            eval_freq=10,
            verbose=0,
            callbacks=[Kill(15)],
            checkpoint_dir=results / "checkpoints" / name,
            checkpoint_freq=10,
        )
    (results / f"{name}.lock").write_text("999999999 some-other-host\n")  # left by a dead runner
    argv = [
        "run_quality.py", "--tasks", tiny_dataset_id, "--algos", "bc", "--seeds", "0", "--budget", "20",
        "--eval-freq", "10", "--checkpoint-freq", "10", "--results", str(results), "--logs", str(logs),
    ]  # fmt: skip
    monkeypatch.setattr(sys, "argv", argv)
    run_quality.main()
    record = json.loads((results / f"{name}.json").read_text())
    assert record["resumed_from"] == 10 and record["timesteps"] == [10, 20]
    assert [s["from_step"] for s in record["stretches"]] == [0, 10]  # each with its code's commit
    assert len(record["mean_episode_lengths"]) == 2  # where the episodes ended, beside the scores
    # every constructor argument, the class's defaults included, not only the config entry's
    resolved = record["resolved_hyperparams"]
    assert resolved["learning_rate"] == record["hyperparams"]["learning_rate"]  # the entry's
    assert resolved["stats_window_size"] == 100 and "stats_window_size" not in record["hyperparams"]
    assert not {"dataset", "seed", "device"} & set(resolved)  # the run's, recorded as such
    assert (record["eval_freq"], record["checkpoint_freq"]) == (10, 10)
    assert not (results / "checkpoints" / name).exists() and not (results / f"{name}.lock").exists()
    # where it ran, with the CPU model: rates differ between machines of one kind
    assert record["machine"] == {**machine_info(), "hostname": record["machine"]["hostname"]}
    assert set(record["machine"]) >= {"platform", "cpus", "cpu", "torch", "hostname"}


def test_precision_and_compile_reach_the_runs_they_name(run_quality, tmp_path, monkeypatch):
    seen = {}

    def fake_run_training(algo, hyperparams, log_folder, **kwargs):
        seen[Path(log_folder).name] = dict(hyperparams)
        raise RuntimeError("stop here")  # only the resolved hyperparameters matter

    monkeypatch.setattr("rcql_sb3.experiment.run_training", fake_run_training)
    for algo in ("rcql", "rcql-bf16", "bc"):
        with pytest.raises(RuntimeError, match="stop here"):
            run_quality.run_one(
                algo, "t", 0, 10, tmp_path, tmp_path / "logs", "cpu", precision="fp32", compile=True
            )
    assert seen["rcql"]["precision"] == "fp32" and seen["rcql"]["compile"] is True
    # the bf16 twin keeps its precision under a grid-wide --precision fp32
    assert seen["rcql-bf16"]["precision"] == "bf16" and seen["rcql-bf16"]["compile"] is True
    assert "precision" not in seen["bc"] and "compile" not in seen["bc"]


def test_records_name_the_commit_of_the_code_that_runs_not_of_the_working_directory(tmp_path, monkeypatch):
    import subprocess

    import rcql_sb3
    from rcql_sb3.experiment.records import git_commit

    checkout = Path(rcql_sb3.__file__).resolve().parents[1]
    head = subprocess.run(
        ["git", "-C", str(checkout), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    )
    if head.returncode != 0:
        pytest.skip("rcql_sb3 is not in a git checkout here (an installed package)")
    monkeypatch.chdir(tmp_path)  # a long run started elsewhere, with this package on PYTHONPATH
    commit = git_commit()
    assert commit in (head.stdout.strip(), head.stdout.strip() + "-dirty")


def test_zoo_names_the_configs_every_run_reads(run_quality, tmp_path, monkeypatch):
    """--zoo DIR (a worker of a frozen checkout reading the main one's tuned values), untuned run too."""
    import shutil

    seen = {}

    def fake_run_training(algo, hyperparams, log_folder, conf_file=None, **kwargs):
        seen[Path(log_folder).name] = (conf_file, dict(hyperparams))
        raise RuntimeError("stop here")

    zoo = tmp_path / "zoo"
    shutil.copytree(Path(__file__).resolve().parents[1] / "zoo_configs", zoo)
    text = (zoo / "rcql.yml").read_text().replace("weight_temperature: 10.0", "weight_temperature: 7.5", 1)
    assert text != (zoo / "rcql.yml").read_text()
    # the task's own entry sets a key the default entry leaves to the class
    text += "\nt:\n  relax_c_quantile: 0.3\n  weight_temperature: 50.0\n"
    (zoo / "rcql.yml").write_text(text)
    monkeypatch.setattr("rcql_sb3.experiment.run_training", fake_run_training)
    for algo in ("cql", "rcql-untuned"):
        with pytest.raises(RuntimeError, match="stop here"):
            run_quality.run_one(algo, "t", 0, 10, tmp_path, tmp_path / "logs", "cpu", zoo=zoo)
    assert seen["cql"][0] == zoo / "cql.yml" and seen["rcql-untuned"][0] == zoo / "rcql.yml"
    # the untuned run's values are the --zoo file's default entry, and the class's where it is silent
    assert seen["rcql-untuned"][1]["weight_temperature"] == 7.5
    assert seen["rcql-untuned"][1]["relax_c_quantile"] == constructor_defaults("rcql")["relax_c_quantile"]


def test_untuned_cql_takes_the_default_entry_not_the_tuned_one(run_quality, tmp_path, monkeypatch):
    seen = {}

    def fake_run_training(algo, hyperparams, **kwargs):
        seen.update(algo=algo, **hyperparams)
        raise RuntimeError("stop here")

    zoo = Path(__file__).resolve().parents[1] / "zoo_configs"
    monkeypatch.setattr("rcql_sb3.experiment.run_training", fake_run_training)
    with pytest.raises(RuntimeError, match="stop here"):
        run_quality.run_one(
            "cql-untuned", "bench/hopper/random-v0", 0, 10, tmp_path, tmp_path / "l", "cpu", zoo=zoo
        )
    default = yaml.safe_load((zoo / "cql.yml").read_text())["default"]
    assert seen["algo"] == "cql" and seen["cql_alpha"] == default["cql_alpha"] == 5.0
    assert seen["init_from_behavior"] is False  # the tuned entry's warm start is not inherited


def test_a_failed_run_makes_the_runner_exit_non_zero(run_quality, tiny_dataset_id, tmp_path, monkeypatch):
    """Its caller (benchmarks/campaign.py) counts failures: a run that fails every time is left alone."""

    def failing_run_one(*args, **kwargs):
        raise RuntimeError("diverged")

    monkeypatch.setattr(run_quality, "run_one", failing_run_one)
    results = tmp_path / "results"
    argv = ["run_quality.py", "--tasks", tiny_dataset_id, "--algos", "bc", "--seeds", "0",
            "--results", str(results)]  # fmt: skip
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit, match="1 run"):
        run_quality.main()
    name = f"bc__{run_quality.task_slug(tiny_dataset_id)}__s0"
    assert "diverged" in (results / f"{name}.failed.txt").read_text()
    assert not (results / f"{name}.lock").exists()


def test_bad_arguments_are_refused_before_the_first_run(
    run_quality, tiny_dataset_id, tmp_path, monkeypatch, capsys
):
    """A typo in the last of several --tasks, or records of another budget, must not wait hours to show."""
    import os

    ran = []
    monkeypatch.setattr(run_quality, "run_one", lambda *a, **k: ran.append(a))
    monkeypatch.setenv("MINARI_DATASETS_PATH", os.environ["MINARI_DATASETS_PATH"])  # --minari-path sets it
    results = tmp_path / "results"
    base = ["run_quality.py", "--algos", "bc", "--seeds", "0", "--results", str(results)]
    near_miss = tiny_dataset_id.replace("tiny", "tiyn")
    for extra, says in [
        (["--tasks", tiny_dataset_id, near_miss], f"Did you mean '{tiny_dataset_id}'"),
        (["--tasks", tiny_dataset_id, "--minari-path", str(tmp_path / "nowhere")], "is not a folder"),
        (["--tasks", tiny_dataset_id, "--algos", "rcq"], "invalid choice: 'rcq'"),
    ]:
        monkeypatch.setattr(sys, "argv", base + extra)
        with pytest.raises(SystemExit) as stop:
            run_quality.main()
        assert stop.value.code == 2 and says in capsys.readouterr().err
    results.mkdir()
    name = f"bc__{run_quality.task_slug(tiny_dataset_id)}__s0"
    (results / f"{name}.json").write_text(json.dumps({"budget": 10_000}))
    monkeypatch.setattr(sys, "argv", [*base, "--tasks", tiny_dataset_id, "--budget", "20"])
    with pytest.raises(SystemExit):
        run_quality.main()
    assert "records of 10,000 steps, not --budget 20" in capsys.readouterr().err
    monkeypatch.setattr(sys, "argv", [*base, "--tasks", tiny_dataset_id, "--budget", "10000"])
    run_quality.main()  # the same budget: the finished cell is skipped, and says so
    assert f"skipping {name}: done (10,000 steps)" in capsys.readouterr().out
    assert ran == [] and sorted(p.name for p in results.iterdir()) == [f"{name}.json"]
