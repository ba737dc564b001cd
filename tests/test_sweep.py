"""Sweeps: grid files, runs as Ray tasks (finished, failed, killed, retried), Optuna studies.

The Ray tests share one local instance (``num_cpus=2``, the CI machine's cores) started once for the
module: starting Ray costs seconds. Every training run is tiny (20-30 gradient steps, 16-unit nets,
one short evaluation episode); most of the time goes to Tune starting a worker process per run.
"""

from __future__ import annotations

import importlib
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from stopping import Kill

from rcql_sb3.cli import sweep
from rcql_sb3.experiment import run_training
from rcql_sb3.experiment.grid import read_grid, run_name
from rcql_sb3.experiment.records import git_commit
from rcql_sb3.experiment.runner import RayRun, run_on_ray
from rcql_sb3.experiment.search import parse_search_space, retry_callback_class, sample_params

# Small networks and phases, as in test_cli.py: a run takes a few seconds.
SWEEPS = Path(__file__).resolve().parents[1] / "sweeps"
TINY = {
    "policy_kwargs": "dict(net_arch=[16, 16])",
    "batch_size": 16,
    "n_action_samples": 2,
    "behavior_pretrain_steps": 5,
    "behavior_refit_freq": 10,
}


def write_grid(path: Path, **content) -> Path:
    path.write_text(yaml.safe_dump(content, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def local_ray():
    """One local Ray instance for the module (the sweep joins it instead of starting its own)."""
    ray = pytest.importorskip("ray")
    ray.init(
        num_cpus=2,
        include_dashboard=False,
        log_to_driver=False,
        object_store_memory=100 * 1024**2,  # the records are tiny: keep /dev/shm free for others
    )
    yield ray
    ray.shutdown()


def test_grid_file_is_the_cartesian_product(tmp_path, capsys):
    grid_file = write_grid(
        tmp_path / "g.yml",
        datasets=["a/hopper/x-v0", "a/walker/y-v0"],
        algos={
            "cql": {"grid": {"cql_alpha": [1.0, 5.0]}},
            "rcql-relax-only": {
                "algo": "rcql",
                "hyperparams": {"optimality_weighting": False},
                "datasets": ["a/hopper/x-v0"],
            },
        },
        seeds=[0, 1],
        n_timesteps=100,
        n_evaluations=4,
        hyperparams={"batch_size": 16},
    )
    grid = read_grid(grid_file)
    runs = grid.runs(tmp_path / "logs")
    # (2 datasets x 2 cql_alpha + 1 dataset x 1) x 2 seeds
    assert len(runs) == 10 and len({r.name for r in runs}) == 10
    first = runs[0]
    assert (
        first.name
        == "cql__a-hopper-x-v0__cql_alpha=1.0__s0"
        == run_name("cql", "a/hopper/x-v0", 0, {"cql_alpha": 1.0})
    )
    assert first.kwargs["hyperparams"] == {"batch_size": 16, "cql_alpha": 1.0}
    assert first.kwargs["eval_freq"] == 25 and first.kwargs["algo"] == "cql"
    assert Path(first.kwargs["log_folder"]) == (tmp_path / "logs" / first.name).resolve()
    relax = [r for r in runs if r.kwargs["label"] == "rcql-relax-only"]
    assert [r.kwargs["dataset"] for r in relax] == ["a/hopper/x-v0"] * 2
    assert (
        relax[0].kwargs["algo"] == "rcql" and relax[0].kwargs["hyperparams"]["optimality_weighting"] is False
    )

    # a value's sign is part of its run's name: -2.0 and 2.0 are two runs, not one result twice
    names = {run_name("rcql", "a/hopper/x-v0", 0, {"relax_log_c": v}) for v in (-2.0, 0.0, 2.0)}
    assert len(names) == 3 and "rcql__a-hopper-x-v0__relax_log_c=-2.0__s0" in names

    grid.cli_params = {"batch_size": 32}  # -params: over the file's hyperparams, under the grid point
    assert grid.runs(tmp_path / "logs")[0].kwargs["hyperparams"] == {"batch_size": 32, "cql_alpha": 1.0}

    # --dry-run lists them (and needs neither Ray nor the datasets)
    assert sweep.main([str(grid_file), "--dry-run", "--results", str(tmp_path / "res"), "--seeds", "3"]) == 0
    out = capsys.readouterr().out
    assert "5 run(s) of 100 steps" in out and "cql__a-walker-y-v0__cql_alpha=5.0__s3" in out

    assert sweep.main([str(grid_file), "--dry-run", "-params", "cql_alpha:2"]) == 2
    assert "-params cql_alpha: swept by the grid of cql" in capsys.readouterr().err
    write_grid(tmp_path / "bad.yml", datasets=["a/b-v0"], algos=["rcql"], seed=[0])
    assert sweep.main([str(tmp_path / "bad.yml"), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unknown key(s) seed" in err
    write_grid(tmp_path / "bad.yml", datasets=["a/b-v0"], algos=["sac"], n_timesteps=5)
    assert sweep.main([str(tmp_path / "bad.yml"), "--dry-run"]) == 2
    assert "unknown algorithm 'sac'" in capsys.readouterr().err
    # --algo filters the file's labels: one the file lacks is refused, not added
    assert sweep.main([str(grid_file), "--dry-run", "--algo", "bc"]) == 2
    assert "has no algorithm label 'bc': its labels are cql, rcql-relax-only" in capsys.readouterr().err
    assert sweep.main([str(grid_file), "--dry-run", "--algo", "rcql-relax-only"]) == 0
    assert "2 run(s)" in capsys.readouterr().out
    write_grid(
        tmp_path / "bad.yml", datasets=["a/b-v0"], algos=["bc"], n_timesteps=5, eval_freq=1, n_evaluations=2
    )
    assert sweep.main([str(tmp_path / "bad.yml"), "--dry-run"]) == 2
    assert "give eval_freq or n_evaluations, not both" in capsys.readouterr().err
    (tmp_path / "syntax.yml").write_text("datasets: [a\nseeds: 0\n")
    assert sweep.main([str(tmp_path / "syntax.yml"), "--dry-run"]) == 2
    assert "syntax.yml: while parsing a flow sequence at line 1, column 11" in capsys.readouterr().err
    # a negative step count is refused, not read as rl-zoo's -n -1 (the config's n_timesteps)
    assert sweep.main([str(grid_file), "--dry-run", "-n", "-5"]) == 2
    assert "n_timesteps must be > 0, got -5" in capsys.readouterr().err
    # a value of the wrong type is named with its key
    for key, value, shown in [
        ("cpus_per_run", "one", "'one'"),
        ("n_timesteps", "lots", "'lots'"),
        ("seeds", ["abc"], "'abc'"),
    ]:
        write_grid(
            tmp_path / "bad.yml", **{"datasets": ["a/b-v0"], "algos": ["bc"], "n_timesteps": 5, key: value}
        )
        assert sweep.main([str(tmp_path / "bad.yml"), "--dry-run"]) == 2
        assert f"bad.yml: {key} must be a number, got {shown}" in capsys.readouterr().err


@pytest.mark.parametrize("name", ["example", "table1", "optimize-hopper", "tune-rcql", "tune-cql"])
def test_shipped_grid_files_are_valid(name, tmp_path, capsys):
    path = SWEEPS / f"{name}.yml"
    runs = read_grid(path).runs(tmp_path)
    assert runs and len({r.name for r in runs}) == len(runs)
    argv = [str(path), "--dry-run", "--results", str(tmp_path / "res")]
    optimize = ["--optimize"] if name.startswith(("optimize", "tune")) else []
    if name.startswith("tune"):
        optimize += ["--dataset", "bench/hopper/medium-v0"]
    assert sweep.main(argv + optimize) == 0
    if name == "table1":  # the thesis protocol: 8 datasets x 3 algorithms x 3 seeds + ablations
        assert len(runs) == 84 and {r.kwargs["n_timesteps"] for r in runs} == {1_000_000}
    if name.startswith("optimize"):
        assert "sampled: relax_log_c ('categorical', [None, 0.0, 2.0])" in capsys.readouterr().out
    if name == "tune-rcql":  # only the thesis's additions, nothing the zoo config fixes
        sampled = [line.split()[1] for line in capsys.readouterr().out.splitlines() if "sampled:" in line]
        assert sampled == [
            "relax_alpha", "relax_log_c", "relax_c_quantile", "weight_temperature", "init_from_behavior"
        ]  # fmt: skip


def test_a_grid_that_every_worker_would_reject_is_refused_before_ray_starts(tmp_path, capsys):
    pytest.importorskip("ray")
    bad = write_grid(
        tmp_path / "bad.yml",
        datasets=["a/b-v0"],
        algos={"rcql": {"grid": {"weight_temperature": [0.0, 1.0]}}},
        n_timesteps=5,
    )
    assert sweep.main([str(bad), "--dry-run"]) == 2  # the dry run too: it lists what would run
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "run rcql__a-b-v0__weight_temperature=0.0__s0: " in err
    assert "weight_temperature" in err
    missing = write_grid(
        tmp_path / "missing.yml", datasets=["nobody/nothing/here-v0"], algos=["rcql"], n_timesteps=5
    )
    assert sweep.main([str(missing), "--results", str(tmp_path / "res")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "dataset nobody/nothing/here-v0 is not in the local Minari root" in err
    assert not (tmp_path / "res").exists()
    # a search too: refused before the study is made (in --storage) or Ray starts and writes its folders,
    # for a dataset that is not here and for what every trial would reject (a fixed value, a flag)
    storage = tmp_path / "study.db"
    logs = ["-f", str(tmp_path / "logs"), "--storage", f"sqlite:///{storage}"]
    for dataset, extra, message in (
        ("nobody/nothing/here-v0", [], "dataset nobody/nothing/here-v0 is not in the local Minari root"),
        ("rcql/hopper/medium-v0", ["-params", "cql_alpha:-1"], "cql_alpha must be a number >= 0"),
        ("rcql/hopper/medium-v0", ["-params", "cql_alhpa:1"], "did you mean 'cql_alpha'?"),
        ("rcql/hopper/medium-v0", ["--device", "cdua"], "--device cdua: not a torch device"),
    ):
        search = ["-optimize", "--algo", "rcql", "--dataset", dataset, "-n", "5", "--n-trials", "2", *extra]
        assert sweep.main([*search, *logs]) == 2, extra
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, (extra, err)
        assert not (tmp_path / "logs").exists() and not storage.exists()
    # the dry run of a search: a note for a dataset that is not here (a cluster may have it), as for a grid
    search = ["-optimize", "--algo", "rcql", "--dataset", "nobody/nothing/here-v0", "-n", "5", "--dry-run"]
    assert sweep.main([*search, *logs]) == 0
    assert "note: dataset nobody/nothing/here-v0 is not in the local Minari root" in capsys.readouterr().out


def test_module_shim():
    assert importlib.import_module("rcql_sb3.sweep").main is sweep.main


def test_without_ray_or_optuna_the_error_names_the_extra(tmp_path, capsys, monkeypatch):
    grid_file = write_grid(tmp_path / "g.yml", datasets=["a/b-v0"], algos=["rcql"], n_timesteps=5)
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError, as when not installed
    monkeypatch.setitem(sys.modules, "optuna", None)
    assert sweep.main([str(grid_file), "--results", str(tmp_path / "res")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and 'pip install "rcql-sb3[ray]"' in err
    assert not (tmp_path / "res").exists()
    assert sweep.main([str(grid_file), "--optimize", "-n", "5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and 'pip install "rcql-sb3[optuna]"' in err


def test_grid_of_four_runs_on_local_ray(local_ray, tiny_dataset_id, tmp_path, capsys, monkeypatch):
    grid_file = write_grid(
        tmp_path / "grid.yml",
        datasets=[tiny_dataset_id],
        algos=["rcql", "cql"],
        seeds=[0, 1],
        n_timesteps=20,
        eval_freq=10,
        eval_episodes=1,
        hyperparams=TINY,
    )
    results, logs = tmp_path / "results", tmp_path / "logs"
    argv = [str(grid_file), "--results", str(results), "-f", str(logs)]
    from rcql_sb3.experiment import runner

    said, fit = [], runner.fit
    monkeypatch.setattr(runner, "_log", lambda message, verbose: said.append(message))
    monkeypatch.setattr(runner, "fit", lambda tuner: (fit(tuner), said.append("fit returned"))[0])
    assert sweep.main(argv) == 0
    out = capsys.readouterr().out
    assert "4 finished, 0 skipped (already done), 0 failed, of 4 run(s)" in out
    # each run's line comes as it ends, while the grid still runs, once (not again after it)
    done = [i for i, message in enumerate(said) if message.startswith("done ")]
    assert len(done) == 4 and max(done) < said.index("fit returned")
    monkeypatch.undo()
    task = tiny_dataset_id.replace("/", "-")
    names = sorted(f"{a}__{task}__s{s}" for a in ("rcql", "cql") for s in (0, 1))
    assert sorted(p.stem for p in results.glob("*.json")) == names
    record = json.loads((results / f"rcql__{task}__s1.json").read_text())
    assert record["algo"] == "rcql" and record["task"] == tiny_dataset_id and record["seed"] == 1
    assert record["budget"] == 20 and record["timesteps"] == [10, 20]
    assert record["final_score"] == record["normalized_scores"][-1]
    assert record["hyperparams"]["batch_size"] == 16 and record["machine"]["cpus"] >= 1
    assert record["commit"] == git_commit()  # the code that ran, as every benchmark record names it
    assert Path(record["model_path"]).is_file()
    cql = json.loads((results / f"cql__{task}__s0.json").read_text())
    assert cql["hyperparams"]["relaxation"] is False

    assert sweep.main(argv) == 0  # everything finished: nothing is run again
    assert "0 finished, 4 skipped (already done), 0 failed" in capsys.readouterr().out


def test_a_failing_run_is_reported_the_others_finish_and_a_rerun_retries_it(
    local_ray, tiny_dataset_id, tmp_path, capsys
):
    grid = {
        "datasets": [tiny_dataset_id],
        # passes the driver's check (the table knows policy_kwargs), fails in the worker (the policy does not)
        "algos": {
            "cql": {},
            "broken": {"algo": "cql", "hyperparams": {"policy_kwargs": "dict(no_such_argument=1)"}},
        },
        "seeds": [0],
        "n_timesteps": 20,
        "eval_freq": 10,
        "eval_episodes": 1,
        "hyperparams": TINY,
    }
    grid_file = write_grid(tmp_path / "grid.yml", **grid)
    results = tmp_path / "results"
    argv = [str(grid_file), "--results", str(results), "-f", str(tmp_path / "logs")]
    assert sweep.main(argv) == 1
    out = capsys.readouterr().out
    task = tiny_dataset_id.replace("/", "-")
    assert "1 finished, 0 skipped (already done), 1 failed" in out
    failed = [line for line in out.splitlines() if f"failed: broken__{task}__s0: " in line]
    assert len(failed) == 1 and "no_such_argument" in failed[0]
    assert (results / f"cql__{task}__s0.json").is_file()
    assert "no_such_argument" in (results / f"broken__{task}__s0.failed.txt").read_text()

    grid["algos"]["broken"]["hyperparams"] = {}  # fixed: the rerun runs only the failed cell
    write_grid(grid_file, **grid)
    assert sweep.main(argv) == 0
    assert "1 finished, 1 skipped (already done), 0 failed" in capsys.readouterr().out
    assert (results / f"broken__{task}__s0.json").is_file()
    assert not (results / f"broken__{task}__s0.failed.txt").exists()


def test_a_killed_worker_is_reported_and_the_others_finish(local_ray, tmp_path):
    def job(die: bool) -> dict:
        import os

        if die:
            os._exit(1)  # the worker process dies, as under the OOM killer or a lost node
        return {"ok": True}

    runs = [RayRun("killed", {"die": True}), RayRun("fine", {"die": False})]
    report = run_on_ray(job, runs, tmp_path / "res", max_retries=0, extra={"commit": "abc"}, verbose=0)
    assert report.finished == ["fine"] and list(report.failed) == ["killed"]
    assert "died" in report.failed["killed"].lower() or "crash" in report.failed["killed"].lower()
    record = json.loads((tmp_path / "res" / "fine.json").read_text())
    assert record["ok"] is True and record["commit"] == "abc" and record["name"] == "fine"
    assert (tmp_path / "res" / "killed.failed.txt").is_file()
    # the driver alone writes the record when the workers share no disk with it
    report = run_on_ray(
        job, [RayRun("again", {"die": False})], tmp_path / "res2", worker_writes=False, verbose=0
    )
    assert report.finished == ["again"] and (tmp_path / "res2" / "again.json").is_file()


def test_a_grid_run_stopped_after_a_checkpoint_resumes_from_it(local_ray, tiny_dataset_id, tmp_path, capsys):
    grid_file = write_grid(
        tmp_path / "grid.yml",
        datasets=[tiny_dataset_id],
        algos=["cql"],
        n_timesteps=20,
        eval_freq=5,
        eval_episodes=1,
        hyperparams=TINY,
    )
    results = tmp_path / "results"
    name = f"cql__{tiny_dataset_id.replace('/', '-')}__s0"
    run = read_grid(grid_file).runs(tmp_path / "logs", results / "checkpoints")[0]
    assert run.kwargs["checkpoint_dir"] == str((results / "checkpoints" / name).resolve())
    # the sweep's run was stopped at step 15, after its checkpoint at step 10
    stopped = {k: v for k, v in run.kwargs.items() if k not in ("label", "checkpoint_freq")}
    with pytest.raises(KeyboardInterrupt):
        run_training(**stopped, checkpoint_freq=10, callbacks=[Kill(15)], verbose=0)
    argv = [
        str(grid_file),
        "--results",
        str(results),
        "-f",
        str(tmp_path / "logs"),
        "--checkpoint-freq",
        "10",
    ]
    assert sweep.main(argv) == 0  # the same sweep again
    record = json.loads((results / f"{name}.json").read_text())
    assert record["resumed_from"] == 10 and record["timesteps"] == [5, 10, 15, 20]
    assert not (results / "checkpoints" / name).exists()  # dropped once the record is written
    assert "1 finished" in capsys.readouterr().out


def test_a_stopped_sweep_continues_its_tune_experiment(local_ray, tmp_path, capsys):
    def _die_once(flag: str) -> dict:  # defined here: Ray ships it by value (tests are no package)
        """A job whose worker dies the first time it runs (a lost node), then succeeds."""
        import os

        if not os.path.exists(flag):
            open(flag, "w").close()
            os._exit(1)
        return {"ok": True}

    runs = [RayRun("lost", {"flag": str(tmp_path / "lost.flag")}), RayRun("fine", {"flag": str(tmp_path)})]
    report = run_on_ray(_die_once, runs, tmp_path / "res", max_retries=0)
    assert report.finished == ["fine"] and list(report.failed) == ["lost"]
    assert (tmp_path / "res" / ".tune" / "sweep").is_dir()
    capsys.readouterr()
    # the same sweep again: the errored trial is what is left, so the Tune experiment is restored
    report = run_on_ray(_die_once, runs, tmp_path / "res", max_retries=0)
    assert "continuing the stopped sweep" in capsys.readouterr().out
    assert report.skipped == ["fine"] and report.finished == ["lost"] and not report.failed
    assert json.loads((tmp_path / "res" / "lost.json").read_text())["ok"] is True


def _optimize_argv(dataset: str, tmp_path: Path, n_trials: int, *extra: str) -> list[str]:
    params = [f"{k}:{v}" for k, v in TINY.items()]
    return [
        "--optimize", "--algo", "rcql", "--dataset", dataset, "-n", "20", "--eval-freq", "10",
        "--eval-episodes", "1", "--n-trials", str(n_trials),
        "--storage", f"sqlite:///{tmp_path / 'study.db'}", "--study-name", "tiny",
        "--n-startup-trials", "1", "-f", str(tmp_path / "optimize"),
        "-params", *params, *extra,
    ]  # fmt: skip


def test_optuna_study_in_sqlite_prints_a_zoo_config_block(tiny_dataset_id, tmp_path, capsys):
    optuna = pytest.importorskip("optuna")
    assert sweep.main(_optimize_argv(tiny_dataset_id, tmp_path, 2)) == 0
    out = capsys.readouterr().out
    block = out[out.index("# zoo_configs/rcql.yml entry") :]
    entry = yaml.safe_load(block)[tiny_dataset_id]
    study = optuna.load_study(study_name="tiny", storage=f"sqlite:///{tmp_path / 'study.db'}")
    assert len(study.trials) == 2
    best = study.best_trial
    # the trial's budget (20) is left out: the entry keeps the run length of the entry it replaces
    # (here `default`'s 1e6), so that rcql-train -conf takes the block as it is
    assert entry["cql_alpha"] == best.params["cql_alpha"] and entry["n_timesteps"] == 1e6
    assert entry["batch_size"] == 16 and entry["relaxation"] is True  # fixed and config values kept
    assert "batch_size" not in best.params  # -params are not sampled
    assert sorted(best.intermediate_values) == [10, 20]  # one report per evaluation (for the pruner)
    assert (tmp_path / "optimize" / "tiny_best.yml").read_text() == block


def test_optuna_trials_in_ray_workers_join_one_study(local_ray, tiny_dataset_id, tmp_path, capsys):
    optuna = pytest.importorskip("optuna")
    assert sweep.main(_optimize_argv(tiny_dataset_id, tmp_path, 1)) == 0
    assert sweep.main(_optimize_argv(tiny_dataset_id, tmp_path, 2, "--n-jobs", "2")) == 0
    assert "# zoo_configs/rcql.yml entry" in capsys.readouterr().out
    study = optuna.load_study(study_name="tiny", storage=f"sqlite:///{tmp_path / 'study.db'}")
    assert len(study.trials) == 3  # 1 from this process, then 1 from each of the two workers
    states = {t.state for t in study.trials}
    assert states <= {optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED}


def _multi_seed_argv(dataset: str, tmp_path: Path, *extra: str) -> list[str]:
    params = [f"{k}:{v}" for k, v in TINY.items()]
    return [
        str(SWEEPS / "tune-cql.yml"),  # the benchmark's CQL study, on the tiny dataset
        "--optimize", "--dataset", dataset, "-n", "20", "--eval-freq", "5",
        "--eval-episodes", "1", "--seeds", "0", "1", "--score", "last3", "--pruner", "none",
        "--storage", f"sqlite:///{tmp_path / 'study.db'}", "--study-name", "multi",
        "--results", str(tmp_path / "records"), "-f", str(tmp_path / "optimize"),
        "-params", *params, *extra,
    ]  # fmt: skip


def test_multi_seed_study_tops_up_to_max_trials_with_the_defaults_first(tiny_dataset_id, tmp_path, capsys):
    """--seeds 0 1: a trial is one run per seed, its value the mean of their last-3 scores, each run a
    benchmark record; --enqueue-defaults makes trial 0 the untuned values; --max-trials tops up. The
    exported entry keeps the config entry's finetune: block (a trial trains offline only)."""
    optuna = pytest.importorskip("optuna")
    argv = _multi_seed_argv(tiny_dataset_id, tmp_path, "--max-trials", "2")  # alone: no --n-trials cap
    assert sweep.main([*argv, "--enqueue-defaults"]) == 0
    assert sweep.main([*argv, "--enqueue-defaults"]) == 0  # already full: runs nothing more
    study = optuna.load_study(study_name="multi", storage=f"sqlite:///{tmp_path / 'study.db'}")
    assert len(study.trials) == 2
    first, second = study.trials
    assert first.params == {"cql_alpha": 5.0, "init_from_behavior": False}  # zoo config, constructor
    for trial in study.trials:
        records = [
            json.loads((tmp_path / "records" / f"trial_{trial.number:03d}_s{s}.json").read_text())
            for s in (0, 1)
        ]
        assert [r["seed"] for r in records] == [0, 1]
        assert all(r["budget"] == 20 and len(r["normalized_scores"]) == 4 for r in records)
        assert trial.user_attrs["seed_scores"] == {str(r["seed"]): r["last3_score"] for r in records}
        assert trial.value == pytest.approx(np.mean([r["last3_score"] for r in records]))
    assert second.params != first.params
    out = capsys.readouterr().out
    entry = yaml.safe_load(out[out.rindex("# zoo_configs/cql.yml entry") :])[tiny_dataset_id]
    assert entry["finetune"]["offline_fraction"] == 0.5 and "n_timesteps" not in entry["finetune"]


def test_a_user_mistake_stops_a_multi_seed_study_at_its_first_trial(
    tiny_dataset_id, tmp_path, capsys, monkeypatch
):
    optuna = pytest.importorskip("optuna")
    argv = _multi_seed_argv(tiny_dataset_id, tmp_path, "--n-trials", "5")
    argv.insert(argv.index("-params") + 1, "cql_alpah:3")
    # a fixed value is refused before the study is made
    assert sweep.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "study multi: unknown hyperparameter 'cql_alpah'" in err, err
    assert not (tmp_path / "study.db").exists()
    # a mistake only a trial meets (one the checks before the study cannot see): the first trial stops it
    monkeypatch.setattr(sweep, "check_study", lambda settings: None)
    assert sweep.main(argv) == 2
    err = capsys.readouterr().err
    assert "unknown hyperparameter 'cql_alpah'" in err.strip().splitlines()[-1]
    study = optuna.load_study(study_name="multi", storage=f"sqlite:///{tmp_path / 'study.db'}")
    assert len(study.trials) == 1  # not one failed trial per --n-trials


def test_a_single_seed_study_says_which_seed_it_trains_with(tmp_path, capsys):
    from rcql_sb3.experiment.study import describe_study, study_settings

    grid_file = write_grid(
        tmp_path / "g.yml", datasets=["a/hopper/x-v0"], algos=["rcql"], seeds=[3], n_timesteps=100
    )
    with pytest.warns(UserWarning, match=r"trains every trial with --seed \(0\), not the grid's seed 3"):
        settings = study_settings(read_grid(grid_file), seed=0)
    describe_study(settings)
    assert "seed of every trial: 0 (--seed)" in capsys.readouterr().out


def test_a_multi_seed_trial_stopped_by_ctrl_c_is_retried_with_its_finished_seeds_kept(
    tiny_dataset_id, tmp_path, monkeypatch
):
    optuna = pytest.importorskip("optuna")
    from rcql_sb3.experiment import study as study_module

    argv = _multi_seed_argv(tiny_dataset_id, tmp_path, "--n-trials", "1")
    real, calls = study_module.run_grid_cell, []

    def interrupted_at_seed_1(**kwargs):
        calls.append(kwargs["seed"])
        if kwargs["seed"] == 1 and calls.count(1) == 1:
            raise KeyboardInterrupt
        return real(**kwargs)

    monkeypatch.setattr(study_module, "run_grid_cell", interrupted_at_seed_1)
    assert sweep.main(argv) == 130  # Ctrl-C during seed 1 of trial 0
    assert sweep.main(argv) == 0  # the same command again
    study = optuna.load_study(study_name="multi", storage=f"sqlite:///{tmp_path / 'study.db'}")
    first, retry = study.trials
    assert first.state == optuna.trial.TrialState.FAIL and retry.state == optuna.trial.TrialState.COMPLETE
    assert retry.params == first.params  # the same trial again, not a new sample
    assert calls == [0, 1, 1]  # seed 0 is not run again
    assert not (tmp_path / "records" / "trial_001_s0.json").exists()


def test_a_killed_multi_seed_trial_is_retried_with_its_finished_seeds_kept(tiny_dataset_id, tmp_path):
    optuna = pytest.importorskip("optuna")
    argv = _multi_seed_argv(tiny_dataset_id, tmp_path, "--n-trials", "1")
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    # a trial whose process died after seed 0: failed, with seed 0's score kept in its attributes
    study = optuna.create_study(study_name="multi", storage=storage, direction="maximize")
    dist = {
        "cql_alpha": optuna.distributions.FloatDistribution(0.5, 20.0, log=True),
        "init_from_behavior": optuna.distributions.CategoricalDistribution([False, True]),
    }
    study.add_trial(
        optuna.trial.create_trial(
            state=optuna.trial.TrialState.FAIL,
            params={"cql_alpha": 2.0, "init_from_behavior": False},
            distributions=dist,
            user_attrs={"seed_scores": {"0": 123.0}},
        )
    )
    retry_callback_class()()(study, study.trials[0])  # what the heartbeat check does
    # ... and had checkpointed seed 1 at step 10 before it died
    checkpoints = tmp_path / "records" / "checkpoints" / "trial_000_s1"
    with pytest.raises(KeyboardInterrupt):
        run_training(
            algo="cql",
            dataset=tiny_dataset_id,
            n_timesteps=20,
            seed=1,
            log_folder=tmp_path / "killed",
            hyperparams={**TINY, "cql_alpha": 2.0, "init_from_behavior": False, "precision": "fp32"},
            eval_freq=5,
            eval_episodes=1,
            verbose=0,
            callbacks=[Kill(15)],
            checkpoint_dir=checkpoints,
            checkpoint_freq=10,
        )
    assert sweep.main(argv) == 0
    retried = study.trials[1]
    assert retried.state == optuna.trial.TrialState.COMPLETE and retried.params["cql_alpha"] == 2.0
    assert not (tmp_path / "records" / "trial_001_s0.json").exists()  # seed 0 not run again
    seed1 = json.loads((tmp_path / "records" / "trial_001_s1.json").read_text())
    assert seed1["resumed_from"] == 10 and seed1["timesteps"] == [5, 10, 15, 20]  # seed 1 went on
    assert not checkpoints.exists()  # dropped once the record is written
    assert retried.value == pytest.approx((123.0 + seed1["last3_score"]) / 2)


def test_conditional_search_space_entry_is_sampled_only_when_its_condition_holds():
    optuna = pytest.importorskip("optuna")
    space = parse_search_space(
        {
            "relax_log_c": [None, "auto"],
            "relax_c_quantile": {"type": "float", "low": 0.1, "high": 0.9, "when": {"relax_log_c": "auto"}},
            "weight_clip": None,
        }
    )
    assert space["weight_clip"] is None
    del space["weight_clip"]
    study = optuna.create_study(sampler=optuna.samplers.RandomSampler(seed=0))
    seen = set()
    for _ in range(12):
        params = sample_params(study.ask(), space, {})
        seen.add(params["relax_log_c"])
        assert ("relax_c_quantile" in params) == (params["relax_log_c"] == "auto")
    assert seen == {None, "auto"}
    fixed = sample_params(study.ask(), space, {"relax_log_c": "auto"})
    assert set(fixed) == {"relax_c_quantile"}


def test_run_tuning_runs_the_study_rcql_sweep_runs(tmp_path, monkeypatch, benchmark_script):
    """benchmarks/run_tuning.py calls the experiment layer, not the CLI: the same study settings."""
    from rcql_sb3.experiment import study as study_module

    seen = []
    monkeypatch.setattr(
        study_module, "optimize_grid", lambda settings, *a, **k: seen.append((settings, a, k))
    )
    monkeypatch.setattr(sweep, "optimize_grid", lambda settings, *a, **k: seen.append((settings, a, k)))
    # the benchmark's dataset need not be here: nothing is trained, and the settings are what is compared
    monkeypatch.setattr(sweep, "check_local_datasets", lambda *a, **k: None)
    run_tuning = benchmark_script("run_tuning")
    results, logs = tmp_path / "results", tmp_path / "logs"
    argv = ["run_tuning.py", "--results", str(results), "--logs", str(logs), "--max-trials-here", "1"]
    monkeypatch.setattr(sys, "argv", argv)
    assert run_tuning.main() == 0
    name, dataset = "rcql-hopper-medium", "bench/hopper/medium-v0"  # the first study to fill
    storage = f"sqlite:///{results.resolve() / 'studies.db'}"
    cli = [
        str(SWEEPS / "tune-rcql.yml"), "--optimize", "--dataset", dataset, "--storage", storage,
        "--study-name", name, "--n-trials", "1", "--max-trials", "8", "--enqueue-defaults",
        "--pruner", "none", "--score", "last3", "--results", str(results.resolve() / name),
        "-f", str(logs.resolve() / name),
    ]  # fmt: skip
    assert sweep.main(cli) == 0
    (benchmark, b_args, b_kwargs), (command, c_args, c_kwargs) = seen
    assert benchmark == command and benchmark.seeds == [0, 1] and benchmark.score == "last3"
    assert b_args == c_args == (1,)
    assert b_kwargs["max_trials"] == c_kwargs["max_trials"] == 8
    assert b_kwargs["enqueue_defaults"] is c_kwargs["enqueue_defaults"] is True
    assert c_kwargs.get("n_jobs", 1) == 1 and c_kwargs.get("ray_address") is None


def test_a_retry_takes_a_seed_whose_record_was_written_but_whose_score_was_not_stored(
    tiny_dataset_id, tmp_path
):
    """Stopped between writing seed 0's record and storing its score: the retry reads the record."""
    optuna = pytest.importorskip("optuna")
    argv = _multi_seed_argv(tiny_dataset_id, tmp_path, "--n-trials", "1")
    storage = f"sqlite:///{tmp_path / 'study.db'}"
    study = optuna.create_study(study_name="multi", storage=storage, direction="maximize")
    params = {"cql_alpha": 2.0, "init_from_behavior": False}
    study.add_trial(
        optuna.trial.create_trial(
            state=optuna.trial.TrialState.FAIL,
            params=params,
            distributions={
                "cql_alpha": optuna.distributions.FloatDistribution(0.5, 20.0, log=True),
                "init_from_behavior": optuna.distributions.CategoricalDistribution([False, True]),
            },
        )
    )
    retry_callback_class()()(study, study.trials[0])
    records = tmp_path / "records"
    records.mkdir()
    (records / "trial_000_s0.json").write_text(json.dumps({"params": params, "last3_score": 77.0}))
    # a record of other parameters under the same name is not taken for this trial's seed 1
    (records / "trial_000_s1.json").write_text(
        json.dumps({"params": {**params, "cql_alpha": 3.0}, "last3_score": 1000.0})
    )
    assert sweep.main(argv) == 0
    retried = study.trials[1]
    assert not (records / "trial_001_s0.json").exists()  # seed 0 not run again
    seed1 = json.loads((records / "trial_001_s1.json").read_text())
    assert retried.user_attrs["seed_scores"] == {"0": 77.0, "1": seed1["last3_score"]}
    assert retried.value == pytest.approx((77.0 + seed1["last3_score"]) / 2)


def test_a_trial_whose_worker_died_before_its_first_heartbeat_is_failed_and_retried(tmp_path):
    """Optuna's stale check skips running trials without a heartbeat; the worker token finds them."""
    optuna = pytest.importorskip("optuna")
    import platform

    from rcql_sb3.experiment.process import boot_id, process_token
    from rcql_sb3.experiment.search import WORKER_ATTR, counted_trials, fail_dead_trials

    storage = optuna.storages.RDBStorage(
        f"sqlite:///{tmp_path / 'study.db'}",
        heartbeat_interval=60,
        grace_period=180,
        heartbeat_stale_trial_callback=retry_callback_class()(max_retry=3),
    )
    study = optuna.create_study(study_name="s", storage=storage, direction="maximize")
    dist = optuna.distributions.FloatDistribution(0.5, 20.0, log=True)
    dead, alive, silent = (study.ask({"cql_alpha": dist}) for _ in range(3))
    dead.set_user_attr(WORKER_ATTR, f"999999999 {platform.node()} {boot_id()}")
    alive.set_user_attr(WORKER_ATTR, process_token())
    assert counted_trials(study, owned=True) == 2  # the dead one failed, a retry of it waits
    states = {t.number: t.state for t in study.get_trials()}
    assert states[dead.number] == optuna.trial.TrialState.FAIL
    assert states[alive.number] == states[silent.number] == optuna.trial.TrialState.RUNNING
    retry = study.get_trials(states=(optuna.trial.TrialState.WAITING,))
    assert [t.params for t in retry] == [{"cql_alpha": dead.params["cql_alpha"]}]
    # one that never named its process: failed once it is older than the grace period
    assert fail_dead_trials(study, grace_s=0) == [silent.number]
    assert study.get_trials()[alive.number].state == optuna.trial.TrialState.RUNNING


def test_a_dead_trial_of_a_study_loaded_without_heartbeats_is_retried(tmp_path):
    """run_tuning.pick_study loads studies from a plain URL: a dead trial found there still gets its retry."""
    optuna = pytest.importorskip("optuna")
    import platform

    from rcql_sb3.experiment.process import boot_id
    from rcql_sb3.experiment.search import WORKER_ATTR, counted_trials

    url = f"sqlite:///{tmp_path / 'study.db'}"
    study = optuna.create_study(study_name="s", storage=url, direction="maximize")
    dist = optuna.distributions.FloatDistribution(0.5, 20.0, log=True)
    dead = study.ask({"cql_alpha": dist})
    dead.set_user_attr(WORKER_ATTR, f"999999999 {platform.node()} {boot_id()}")
    plain = optuna.load_study(study_name="s", storage=url)
    assert counted_trials(plain, owned=True) == 0
    (retry,) = plain.get_trials(states=(optuna.trial.TrialState.WAITING,))
    assert retry.params == dead.params
    assert retry.system_attrs["failed_trial"] == dead.number


def _study_settings(tmp_path: Path, storage: str, **kwargs):
    from rcql_sb3.experiment.search import SEARCH_SPACES
    from rcql_sb3.experiment.study import StudySettings

    options = dict(
        algo="rcql",
        dataset="a/hopper/x-v0",
        n_timesteps=100,
        eval_freq=50,
        eval_episodes=1,
        fixed={},
        space=dict(SEARCH_SPACES["rcql"]),
        log_folder=str(tmp_path),
        study_name="s",
        storage=storage,
        n_startup_trials=2,
        pruner="none",
    )
    return StudySettings(**{**options, **kwargs})


def _ask_and_tell(study, space, n):
    """n trials, each told a value that depends on its parameters (so that TPE has something to model)."""
    proposed = []
    for _ in range(n):
        trial = study.ask()
        params = sample_params(trial, space, {})
        study.tell(trial, float(params["cql_alpha"]) - float(params["learning_rate"]) * 1e3)
        proposed.append(params)
    return proposed


@pytest.mark.parametrize("sampler", ["tpe", "random"])
def test_processes_joining_a_study_at_once_propose_apart_and_one_after_another_as_one(tmp_path, sampler):
    """The sampler is seeded per trial number, which the storage never gives twice: two processes that
    join at the same moment (the same trials seen) no longer propose the same parameters, and a study
    run in two calls proposes what it proposes in one."""
    pytest.importorskip("optuna")
    together = _study_settings(tmp_path, f"sqlite:///{tmp_path / 'together.db'}", sampler=sampler)
    _ask_and_tell(together.make_study(), together.space, 3)
    first, second = together.make_study(), together.make_study()  # both see the same 3 trials
    a, b = first.ask(), second.ask()
    assert sample_params(a, together.space, {}) != sample_params(b, together.space, {})

    one = _study_settings(tmp_path, f"sqlite:///{tmp_path / 'one.db'}", sampler=sampler)
    two = _study_settings(tmp_path, f"sqlite:///{tmp_path / 'two.db'}", sampler=sampler)
    in_one_call = _ask_and_tell(one.make_study(), one.space, 6)
    in_two_calls = _ask_and_tell(two.make_study(), two.space, 3) + _ask_and_tell(
        two.make_study(), two.space, 3
    )
    assert in_two_calls == in_one_call
    assert len({p["cql_alpha"] for p in in_one_call}) == 6
    other_seed = _study_settings(tmp_path, f"sqlite:///{tmp_path / 'seed.db'}", sampler=sampler, seed=1)
    assert _ask_and_tell(other_seed.make_study(), other_seed.space, 1) != in_one_call[:1]


def test_a_trial_a_stopped_tune_driver_left_running_is_retried_not_counted_for_ever(tmp_path):
    """The Tune searcher asks in the driver, without heartbeats: it names the driver, so that the next
    search fails (and retries with the same parameters) what a stopped driver never told, unless it
    restores the stopped search, which continues those trials itself."""
    optuna = pytest.importorskip("optuna")
    pytest.importorskip("ray.tune.search.optuna")
    import subprocess

    from rcql_sb3.experiment.search import WORKER_ATTR
    from rcql_sb3.experiment.tune_search import trials_to_run

    url = f"sqlite:///{tmp_path / 'study.db'}"
    driver = f"""
import optuna
from rcql_sb3.experiment.search import SEARCH_SPACES, DefineByRun
from rcql_sb3.experiment.tune_search import _search_class
optuna.create_study(study_name="s", storage={url!r}, direction="maximize")
storage = optuna.storages.get_storage({url!r})
sampler = optuna.samplers.RandomSampler(seed=0)
search = _search_class()(DefineByRun(SEARCH_SPACES["cql"], {{}}), metric="score", mode="max",
    sampler=sampler, study_name="s", storage=storage)
assert search.suggest("tune-trial-1") is not None
"""
    subprocess.run([sys.executable, "-c", driver], check=True, timeout=300)  # then the driver is gone
    study = optuna.load_study(study_name="s", storage=url)
    (orphan,) = study.trials
    assert orphan.state == optuna.trial.TrialState.RUNNING and WORKER_ATTR in orphan.user_attrs
    assert trials_to_run(study, n_trials=5, max_trials=1, restoring=True) == 0  # the restore runs it
    assert study.trials[0].state == optuna.trial.TrialState.RUNNING
    assert trials_to_run(study, n_trials=5, max_trials=1, restoring=False) == 1
    failed, retry = study.trials
    assert failed.state == optuna.trial.TrialState.FAIL
    assert retry.state == optuna.trial.TrialState.WAITING and retry.params == orphan.params


@pytest.mark.parametrize(
    "entry, message",
    [
        (
            {"relax_aplha": {"low": 0.1, "high": 1.0}},
            "'relax_aplha' is not a hyperparameter of rcql (did you mean 'relax_alpha'?)",
        ),
        ({"cql_alpha": {"low": 5.0, "high": 1.0}}, "cql_alpha: low 5.0 is above high 1.0"),
        ({"cql_alpha": {"low": 0.0, "high": 1.0, "log": True}}, "cql_alpha: a log range needs low > 0"),
        ({"cql_alpha": {"low": -1.0, "high": 1.0}}, "cql_alpha=-1.0 is invalid"),
        ({"cql_alpha": {"low": 0.1, "high": 1.0, "step": 0.1}}, "unknown key 'step' (for a grid of values"),
        (
            {"cql_alpha": {"type": "categorical", "low": 0.1, "high": 1.0}},
            "'categorical' is not a range type",
        ),
        ({"batch_size": {"type": "int", "low": 16, "high": 64.5}}, "an int range needs whole bounds"),
        ({"batch_size": {"low": 16, "high": 64}}, "batch_size is an integer: use type: int"),
        ({"weight_clip": []}, "the list of choices is empty"),
        ({"relax_log_c": [None, "atuo"]}, "relax_log_c='atuo' is invalid"),
        (
            {"relax_c_quantile": {"low": 0.1, "high": 0.9, "when": {"relax_log_c": "Auto"}}},
            "relax_log_c never takes 'Auto'",
        ),
        (
            {"relax_c_quantile": {"low": 0.1, "high": 0.9, "when": {"n_action_samples": 4}}},
            "'n_action_samples' is neither sampled nor fixed",
        ),
    ],
)
def test_a_bad_search_space_entry_is_refused_before_any_trial(tmp_path, capsys, entry, message):
    """Before: each of these failed every trial one by one with a message that did not name the
    entry (low > high, log from 0), or was silently ignored, truncated or never sampled."""
    grid_file = write_grid(
        tmp_path / "g.yml", datasets=["a/hopper/x-v0"], algos=["rcql"], n_timesteps=100, search_space=entry
    )
    assert sweep.main([str(grid_file), "--optimize", "--dry-run"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert message in err and f"search_space.{next(iter(entry))}" in err


def test_a_search_space_condition_must_follow_what_it_names(tmp_path, capsys):
    from rcql_sb3.experiment.search import check_search_space

    quantile = ("float", 0.1, 0.9, False, {"relax_log_c": "auto"})
    log_c = ("categorical", [None, "auto"])
    with pytest.raises(Exception, match="'relax_log_c' comes after it"):
        check_search_space("rcql", {"relax_c_quantile": quantile, "relax_log_c": log_c}, {})
    assert check_search_space("rcql", {"relax_c_quantile": quantile}, {"relax_log_c": 0.0}) == {
        "relax_c_quantile": quantile
    }
    # a default entry that the user's entries make impossible is left out, not refused
    narrowed = {"relax_log_c": ("categorical", [None, 0.0]), "relax_c_quantile": quantile}
    assert check_search_space("rcql", narrowed, {}, given={"relax_log_c"}) == {
        "relax_log_c": narrowed["relax_log_c"]
    }
    with pytest.raises(Exception, match="relax_log_c never takes 'auto'"):
        check_search_space("rcql", narrowed, {}, given={"relax_log_c", "relax_c_quantile"})
    # PyYAML reads 1e-4 (no dot) as a string: a bound that reads as a number is taken as one
    assert check_search_space("rcql", {"learning_rate": ("float", "1e-4", "1e-3", True)}, {}) == {
        "learning_rate": ("float", 1e-4, 1e-3, True)
    }


def test_a_multi_seed_study_is_not_pruned_and_says_so_when_a_pruner_is_asked_for(tmp_path, capsys):
    """Its objective reports no intermediate scores: a median pruner would silently do nothing."""
    from rcql_sb3.experiment.study import describe_study, study_settings

    grid = read_grid(
        write_grid(
            tmp_path / "g.yml", datasets=["a/hopper/x-v0"], algos=["rcql"], seeds=[0, 1], n_timesteps=100
        )
    )
    assert study_settings(grid).pruner == "none"
    with pytest.warns(UserWarning, match="--pruner median has no effect in a multi-seed study"):
        assert study_settings(grid, pruner="median").pruner == "median"
    single = read_grid(
        write_grid(tmp_path / "s.yml", datasets=["a/hopper/x-v0"], algos=["rcql"], seeds=[0], n_timesteps=100)
    )
    describe_study(study_settings(single))
    assert "pruner: median" in capsys.readouterr().out


def test_a_process_that_loses_the_race_to_create_a_study_database_tries_again(tmp_path, monkeypatch):
    """Optuna issue 1092: processes opening a new database at once race to create its tables, and the
    loser fails with "table alembic_version already exists"; it now opens the winner's tables."""
    optuna = pytest.importorskip("optuna")
    from sqlalchemy.exc import OperationalError

    from rcql_sb3.experiment import study as study_module

    real, calls = optuna.storages.RDBStorage, []

    class Racing(real):  # a subclass: create_study checks isinstance(storage, RDBStorage)
        def __init__(self, url, **kwargs):
            calls.append(url)
            if len(calls) == 1:
                real(url, **kwargs)  # the winner creates the tables meanwhile
                cause = Exception("table alembic_version already exists")
                raise OperationalError("CREATE TABLE alembic_version", {}, cause)
            super().__init__(url, **kwargs)

    monkeypatch.setattr(optuna.storages, "RDBStorage", Racing)
    monkeypatch.setattr(study_module.time, "sleep", lambda s: None)
    settings = _study_settings(tmp_path, f"sqlite:///{tmp_path / 'new.db'}")
    assert settings.make_study().study_name == "s" and len(calls) == 2
    monkeypatch.setattr(study_module, "STORAGE_ATTEMPTS", 1)
    calls.clear()
    with pytest.raises(OperationalError):  # past its attempts the error is Optuna's own
        _study_settings(tmp_path, f"sqlite:///{tmp_path / 'other.db'}").make_storage()


def test_the_dry_run_refuses_what_every_worker_would_refuse(tiny_dataset_id, tmp_path, capsys):
    """The config entry a grid names, its run flags and its run names are checked before Ray starts."""
    conf = tmp_path / "conf.yml"
    conf.write_text(yaml.safe_dump({"default": {"n_timesteps": 5, "batch_size": 16, "learnin_rate": 0.001}}))
    common = dict(datasets=[tiny_dataset_id], algos=["bc"], n_timesteps=5)
    cases = [
        (
            dict(conf_file=str(conf)),
            "unknown hyperparameter 'learnin_rate' for bc: did you mean 'learning_rate'",
        ),
        (dict(conf_file=str(tmp_path / "none.yml")), "none.yml"),
        (dict(device="cdua"), "--device cdua: not a torch device"),
        (dict(eval_episodes=0), "--eval-episodes must be >= 1"),
        (dict(seeds=[0, 0]), "run names must be unique, repeated: bc__"),
    ]
    for extra, message in cases:
        grid = write_grid(tmp_path / "g.yml", **{**common, **extra})
        assert sweep.main([str(grid), "--dry-run", "--results", str(tmp_path / "res")]) == 2, extra
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, (extra, err)
    # a dataset that is not here: a note in the dry run (a cluster may have it), refused by the real run
    grid = write_grid(tmp_path / "g.yml", datasets=["nobody/nothing/here-v0"], algos=["bc"], n_timesteps=5)
    assert sweep.main([str(grid), "--dry-run", "--results", str(tmp_path / "res")]) == 0
    assert "note: dataset nobody/nothing/here-v0 is not in the local Minari root" in capsys.readouterr().out


def test_the_tune_tensorboard_log_holds_the_records_numbers_without_warning(local_ray, tmp_path, caplog):
    def job() -> dict:
        return {"final_score": 12.5, "normalized_scores": [1.0, 12.5], "stretches": [{"from": 0, "to": 10}]}

    with caplog.at_level("WARNING"):
        report = run_on_ray(job, [RayRun("curve", {})], tmp_path / "res", max_retries=0, verbose=0)
    assert report.finished == ["curve"]
    assert not [r for r in caplog.records if "invalid value" in r.getMessage()]
    events = list((tmp_path / "res" / ".tune").rglob("events.out.tfevents.*"))
    assert events and b"ray/tune/record/final_score" in b"".join(p.read_bytes() for p in events)
