"""Command-line tools: config resolution, -params, one-line errors, train -> evaluate -> plot."""

from __future__ import annotations

import importlib
import inspect
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from rcql_sb3 import BC, RCQL
from rcql_sb3.cli import evaluate, plot, train
from rcql_sb3.cli.common import CLIError
from rcql_sb3.cli.train import NON_ALGO_KEYS, parse_params, resolve_hyperparams

REPO = Path(__file__).resolve().parents[1]
# Small networks and phases: the end-to-end runs take seconds, not minutes.
TINY = [
    "policy_kwargs:dict(net_arch=[16, 16])",
    "batch_size:16",
    "n_action_samples:2",
    "behavior_pretrain_steps:5",
    "behavior_refit_freq:10",
]


def test_parse_params_reads_python_literals_like_rl_zoo():
    params = parse_params(
        ["cql_alpha:10", "learning_rate:1e-4", "relaxation:False", "relax_log_c:None", "ent_coef:auto",
         "policy_kwargs:dict(net_arch=[64, 64])", "net:[32, 32]"]
    )  # fmt: skip
    assert params == {
        "cql_alpha": 10,
        "learning_rate": 1e-4,
        "relaxation": False,
        "relax_log_c": None,
        "ent_coef": "auto",
        "policy_kwargs": "dict(net_arch=[64, 64])",
        "net": [32, 32],
    }
    assert train.eval_policy_kwargs(params["policy_kwargs"]) == {"net_arch": [64, 64]}
    assert train.eval_policy_kwargs("dict(activation_fn=nn.Tanh)")["activation_fn"].__name__ == "Tanh"
    with pytest.raises(CLIError):
        parse_params(["cql_alpha"])
    with pytest.raises(CLIError):
        train.eval_policy_kwargs("[1, 2]")


def test_resolve_hyperparams_dataset_then_env_then_default(tmp_path):
    conf = tmp_path / "algo.yml"
    conf.write_text(
        yaml.safe_dump(
            {
                "default": {"n_timesteps": 10, "cql_alpha": 1.0},
                "Hopper-v5": {"n_timesteps": 20, "cql_alpha": 2.0},
                "some/hopper/data-v0": {"n_timesteps": 30, "cql_alpha": 3.0},
            }
        )
    )
    key, params = resolve_hyperparams("rcql", "some/hopper/data-v0", "Hopper-v5", conf)
    assert key == "some/hopper/data-v0" and params["cql_alpha"] == 3.0
    key, params = resolve_hyperparams("rcql", "other/hopper/data-v0", "Hopper-v5", conf, {"cql_alpha": 9.0})
    assert key == "Hopper-v5" and params == {"n_timesteps": 20, "cql_alpha": 9.0}
    key, _ = resolve_hyperparams("rcql", "other/cheetah/data-v0", "HalfCheetah-v5", conf)
    assert key == "default"
    conf.write_text(yaml.safe_dump({"Hopper-v5": {"n_timesteps": 20}}))
    with pytest.raises(CLIError, match="no hyperparameters"):
        resolve_hyperparams("rcql", "other/cheetah/data-v0", "HalfCheetah-v5", conf)
    with pytest.raises(CLIError, match="not found"):
        resolve_hyperparams("rcql", "x", None, tmp_path / "missing.yml")


@pytest.mark.parametrize("algo", ["rcql", "cql", "bc"])
def test_zoo_configs_are_valid_for_their_algorithm(algo):
    """Shipped config entries name only constructor arguments; CQL is RCQL minus both additions."""
    config = yaml.safe_load((REPO / "zoo_configs" / f"{algo}.yml").read_text())
    assert "default" in config
    algo_class = BC if algo == "bc" else RCQL
    accepted = set(inspect.signature(algo_class.__init__).parameters)
    for task, entry in config.items():
        assert {"n_timesteps", "policy", "policy_kwargs"} <= set(entry), task
        unknown = set(entry) - accepted - set(NON_ALGO_KEYS)
        assert not unknown, f"{algo}.yml {task}: {unknown}"
        train.eval_policy_kwargs(entry["policy_kwargs"])
        if algo == "cql":
            assert entry["relaxation"] is False and entry["optimality_weighting"] is False


def run_main(module, argv, capsys):
    code = module.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_bad_input_gives_one_line_errors(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    with pytest.raises(SystemExit) as exc:
        train.main(["--no-such-flag"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "unrecognized arguments: --no-such-flag" in err

    with pytest.raises(SystemExit) as exc:
        train.main(["--algo", "sac"])
    assert exc.value.code == 2 and "invalid choice" in capsys.readouterr().err

    code, _, err = run_main(train, ["--dataset", "nobody/nothing/missing-v0", "-f", str(tmp_path)], capsys)
    assert code == 2 and err.count("\n") == 1
    assert "minari download nobody/nothing/missing-v0" in err and "MINARI_DATASETS_PATH" in err

    code, _, err = run_main(evaluate, ["--model", str(tmp_path / "none.zip")], capsys)
    assert code == 2 and err.count("\n") == 1 and "no model at" in err
    code, _, err = run_main(evaluate, ["--algo", "rcql", "--dataset", "a/b-v0", "-f", str(tmp_path)], capsys)
    assert code == 2 and "train one" in err
    code, _, err = run_main(plot, [str(tmp_path)], capsys)
    assert code == 2 and "no evaluations.npz" in err


def test_unknown_task_and_bad_hyperparameter(tiny_dataset_id, tmp_path, capsys):
    conf = tmp_path / "only-other.yml"
    conf.write_text(yaml.safe_dump({"other/task-v0": {"n_timesteps": 5, "policy": "MlpPolicy"}}))
    code, _, err = run_main(
        train, ["--dataset", tiny_dataset_id, "-conf", str(conf), "-f", str(tmp_path)], capsys
    )
    assert code == 2 and err.count("\n") == 1 and "no hyperparameters" in err
    code, _, err = run_main(
        train,
        ["--dataset", tiny_dataset_id, "-f", str(tmp_path), "-n", "2", "-params", "no_such_argument:1"],
        capsys,
    )
    assert code == 2 and "no_such_argument" in err


def test_train_evaluate_plot_end_to_end(tiny_dataset_id, tmp_path, capsys):
    logs = tmp_path / "logs"
    argv = ["--algo", "rcql", "--dataset", tiny_dataset_id, "-f", str(logs), "-n", "30", "--seed", "1"]
    argv += ["--eval-freq", "10", "--eval-episodes", "2", "--save-freq", "15", "--log-interval", "10"]
    code, out, err = run_main(train, [*argv, "-params", *TINY], capsys)
    assert code == 0, err
    task = tiny_dataset_id.replace("/", "-")
    run = logs / "rcql" / f"{task}_1"
    for name in [f"{task}.zip", "best_model.zip", "evaluations.npz", "progress.csv", "rl_model_15_steps.zip"]:
        assert (run / name).is_file(), name
    config = yaml.safe_load((run / task / "config.yml").read_text())
    assert config["n_timesteps"] == 30 and config["batch_size"] == 16 and config["dataset"] == tiny_dataset_id
    assert yaml.safe_load((run / task / "args.yml").read_text())["seed"] == 1
    with np.load(run / "evaluations.npz") as data:
        np.testing.assert_array_equal(data["timesteps"], [10, 20, 30])
        assert data["results"].shape == (3, 2) and "normalized_scores" in data

    # a second run goes to _2; -i continues the first model for 10 more steps
    resume = ["--algo", "rcql", "--dataset", tiny_dataset_id, "-f", str(logs), "-n", "10", "--eval-freq", "5"]
    code, _, err = run_main(train, [*resume, "-i", str(run / f"{task}.zip"), "-params", *TINY], capsys)
    assert code == 0, err
    with np.load(logs / "rcql" / f"{task}_2" / "evaluations.npz") as data:
        np.testing.assert_array_equal(data["timesteps"], [35, 40])

    code, out, err = run_main(
        evaluate,
        ["--algo", "rcql", "--dataset", tiny_dataset_id, "-f", str(logs), "--exp-id", "1", "-n", "2"],
        capsys,
    )
    assert code == 0, err
    assert "normalized score" in out and "behavior episodes" in out

    # --video where rendering fails (osmesa is not installed on CI machines): a clear note, no crash
    proc = subprocess.run(
        [sys.executable, "-m", "rcql_sb3.evaluate", "--model", str(run / f"{task}.zip"), "-n", "1", "--video",
         "--no-behavior", "--video-folder", str(tmp_path / "videos")],
        capture_output=True, text=True, timeout=300, env={**os.environ, "MUJOCO_GL": "osmesa"},
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "--video: " in proc.stdout or "videos:" in proc.stdout, proc.stdout

    code, out, err = run_main(plot, [str(logs), "-o", str(tmp_path / "curves.png")], capsys)
    assert code == 0, err
    png = (tmp_path / "curves.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"rcql {task}: 2 run(s)" in out


def test_run_training_in_process_returns_results(tiny_dataset_id, tmp_path):
    result = train.run_training(
        "cql",
        tiny_dataset_id,
        n_timesteps=6,
        seed=0,
        log_folder=tmp_path,
        hyperparams=parse_params(TINY),
        eval_freq=3,
        eval_episodes=1,
        verbose=0,
    )
    assert Path(result["model_path"]).is_file()
    assert result["hyperparams"]["relaxation"] is False and result["n_timesteps"] == 6
    assert result["last_normalized_score"] is not None and result["steps_per_second"] > 0
    model = RCQL.load(result["model_path"])
    assert model.relaxation is False and model.optimality_weighting is False


def test_module_shims_run():
    proc = subprocess.run(
        [sys.executable, "-m", "rcql_sb3.train", "--help"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0 and "usage: rcql-train" in proc.stdout, proc.stderr
    # the other shims are the same three lines around their tool's main
    for name in ("evaluate", "plot", "collect"):
        shim = importlib.import_module(f"rcql_sb3.{name}")
        assert shim.main is importlib.import_module(f"rcql_sb3.cli.{name}").main
