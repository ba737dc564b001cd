"""Command-line tools: config resolution, -params, one-line errors, train -> evaluate -> plot."""

from __future__ import annotations

import importlib
import importlib.util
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
from rcql_sb3.datasets import DEFAULT_DATASET_ID
from rcql_sb3.experiment import config as run_config
from rcql_sb3.experiment import run as experiment_run
from rcql_sb3.experiment.config import NON_ALGO_KEYS, eval_policy_kwargs, parse_params, resolve_hyperparams
from rcql_sb3.params import HyperparameterError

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
    assert run_config.eval_policy_kwargs(params["policy_kwargs"]) == {"net_arch": [64, 64]}
    assert run_config.eval_policy_kwargs("dict(activation_fn=nn.Tanh)")["activation_fn"].__name__ == "Tanh"
    # rl-zoo's configs write torch as th too (an optimizer class had no way in)
    import torch as th

    kwargs = run_config.eval_policy_kwargs("dict(activation_fn=th.nn.ELU, optimizer_class=th.optim.AdamW)")
    assert kwargs == {"activation_fn": th.nn.ELU, "optimizer_class": th.optim.AdamW}
    with pytest.raises(CLIError):
        parse_params(["cql_alpha"])
    with pytest.raises(CLIError):
        run_config.eval_policy_kwargs("[1, 2]")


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
    """Shipped config entries name only constructor arguments with allowed values; CQL is RCQL minus
    both additions; the package reads the repository's zoo_configs/ (package data)."""
    assert (
        run_config.default_conf_file(algo).read_text() == (REPO / "zoo_configs" / f"{algo}.yml").read_text()
    )
    config = yaml.safe_load(run_config.default_conf_file(algo).read_text())
    assert "default" in config
    algo_class = BC if algo == "bc" else RCQL
    accepted = set(inspect.signature(algo_class.__init__).parameters)
    for task, entry in config.items():
        assert {"n_timesteps", "policy", "policy_kwargs"} <= set(entry), task
        unknown = set(entry) - accepted - set(NON_ALGO_KEYS)
        assert not unknown, f"{algo}.yml {task}: {unknown}"
        run_config.check_config(algo, entry)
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
    # rl-zoo's flags without a place here say where their job is done
    with pytest.raises(SystemExit):
        train.main(["--dataset", "x", "-optimize", "--n-trials", "5", "--n-eval-envs=2"])
    err = capsys.readouterr().err
    assert (
        err.count("\n") == 1
        and "(-optimize, --n-trials: hyperparameter search is rcql-sweep --optimize" in err
    )
    assert "--n-eval-envs: evaluations run one env, --eval-episodes sets how many episodes" in err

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
    code, _, err = run_main(evaluate, ["--algo", "rcql", "-f", str(tmp_path)], capsys)  # rcql-train's dataset
    assert code == 2 and "train one" in err and DEFAULT_DATASET_ID in err
    code, _, err = run_main(plot, [str(tmp_path)], capsys)
    assert code == 2 and "no evaluations.npz" in err and "--eval-freq > 0" in err
    (tmp_path / "records").mkdir()
    (tmp_path / "records" / "rcql__t-v0__s0.json").write_text("{}")  # a sweep's results folder
    code, _, err = run_main(plot, [str(tmp_path / "records")], capsys)
    assert code == 2 and "holds result records (*.json): rcql-plot reads run folders" in err


def test_flags_that_trip_rl_zoo_users_fail_or_say_so_before_a_run_folder(
    tiny_dataset_id, tmp_path, capsys, monkeypatch
):
    logs = tmp_path / "logs"
    # --env alone does not pick a dataset: the default one (Hopper's) does not fit HalfCheetah, which
    # is said before the shipped dataset is copied into the (here empty) Minari root
    with monkeypatch.context() as patch:
        patch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "empty_root"))
        code, _, err = run_main(train, ["--env", "HalfCheetah-v5", "-n", "2", "-f", str(logs)], capsys)
    assert_one_line_error(
        code,
        err,
        "--env HalfCheetah-v5 without --dataset: the default dataset rcql/hopper/medium-v0 is Hopper-v5's",
    )
    assert not (tmp_path / "empty_root").exists() or not any((tmp_path / "empty_root").iterdir())
    # a misspelt dataset id gets the close local ones
    misspelt = tiny_dataset_id.replace("hopper", "hoper")
    code, _, err = run_main(train, ["--dataset", misspelt, "-n", "2", "-f", str(logs)], capsys)
    assert_one_line_error(code, err, f"dataset {misspelt} not found in ", f"(did you mean {tiny_dataset_id}")
    # no id at all: said so, not sent to `minari download`
    code, _, err = run_main(train, ["--dataset", "hello world", "-n", "2", "-f", str(logs)], capsys)
    assert_one_line_error(code, err, "dataset 'hello world' is not a Minari dataset id: ids are")
    if importlib.util.find_spec("tensorboard") is None:  # -tb without it: before the folder is made
        code, _, err = run_main(
            train, ["--dataset", tiny_dataset_id, "-n", "2", "-f", str(logs), "-tb", "tb"], capsys
        )
        assert_one_line_error(code, err, "--tensorboard-log needs tensorboard")
    assert not logs.exists()

    # rl_zoo3's --log-interval -1 is the default, not "never"; a task without an entry says it uses 'default'
    seen = {}
    monkeypatch.setattr(experiment_run, "run_training", lambda **kwargs: seen.update(kwargs))
    assert (
        train.main(["--dataset", tiny_dataset_id, "--log-interval", "-1"]) == 0
        and seen["log_interval"] == 1000
    )
    monkeypatch.undo()
    conf = tmp_path / "default-only.yml"
    conf.write_text(yaml.safe_dump({"default": {"n_timesteps": 2, "batch_size": 16}}))
    argv = [
        "--algo",
        "bc",
        "--dataset",
        tiny_dataset_id,
        "-conf",
        str(conf),
        "-f",
        str(logs),
        "--eval-freq",
        "-1",
    ]
    code, out, err = run_main(train, argv, capsys)
    assert code == 0, err
    assert f"note: {conf} has no entry for {tiny_dataset_id} or Hopper-v5: its 'default' entry is used" in out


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
    args = yaml.safe_load((run / task / "args.yml").read_text())
    assert args["seed"] == 1
    # -params as the mapping they mean, as rl-zoo's args.yml holds them
    assert args["hyperparams"]["batch_size"] == 16 and args["hyperparams"]["n_action_samples"] == 2
    assert args["hyperparams"]["policy_kwargs"] == "dict(net_arch=[16, 16])"
    with np.load(run / "evaluations.npz") as data:
        np.testing.assert_array_equal(data["timesteps"], [10, 20, 30])
        assert data["results"].shape == (3, 2) and "normalized_scores" in data

    # a second run goes to _2; -i continues the first model for 10 more steps
    resume = ["--algo", "rcql", "--dataset", tiny_dataset_id, "-f", str(logs), "-n", "10", "--eval-freq", "5"]
    code, _, err = run_main(
        train, [*resume, "-i", str(run / f"{task}.zip"), "--seed", "7", "-params", *TINY], capsys
    )
    assert code == 0, err
    with np.load(logs / "rcql" / f"{task}_2" / "evaluations.npz") as data:
        np.testing.assert_array_equal(data["timesteps"], [35, 40])
    assert RCQL.load(logs / "rcql" / f"{task}_2" / f"{task}.zip").seed == 7  # the run's seed, not the zip's 1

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


def test_a_cql_run_that_turns_relaxation_on_says_so(tiny_dataset_id, tmp_path, capsys):
    argv = [
        "--algo",
        "cql",
        "--dataset",
        tiny_dataset_id,
        "-f",
        str(tmp_path),
        "-n",
        "1",
        "--eval-freq",
        "-1",
    ]
    code, out, err = run_main(train, [*argv, "-params", *TINY, "relaxation:True"], capsys)
    assert code == 0, err
    assert "set relaxation=True, which --algo cql fixes at relaxation=False" in out
    assert "optimality_weighting" not in out.split("note: the config")[1].splitlines()[0]
    assert RCQL.load(next(tmp_path.glob("cql/*/*.zip"))).relaxation is True


def test_run_folders_of_a_dataset_path_do_not_start_with_a_dash():
    assert run_config.task_name("bench/hopper/medium-v0") == "bench-hopper-medium-v0"
    assert run_config.task_name("/data/minari/mine/x-v0/") == "data-minari-mine-x-v0"
    assert run_config.task_name("./mine/x-v0") == "mine-x-v0"


def test_rl_zoo_lin_schedules_in_a_config_or_params(tiny_dataset_id, tmp_path):
    result = train.run_training(
        "rcql",
        tiny_dataset_id,
        n_timesteps=8,
        seed=0,
        log_folder=tmp_path,
        hyperparams=parse_params([*TINY, "learning_rate:lin_1e-3", "actor_learning_rate:lin_2e-4"]),
        eval_freq=-1,
        verbose=0,
    )
    # the saved config keeps rl-zoo's strings; the model got SB3's LinearSchedule (1e-3 falling to 0)
    config = yaml.safe_load(next(Path(result["run_path"]).glob("*/config.yml")).read_text())
    assert config["learning_rate"] == "lin_1e-3" and config["actor_learning_rate"] == "lin_2e-4"
    model = RCQL.load(result["model_path"])
    assert model.lr_schedule(1.0) == pytest.approx(1e-3) and model.lr_schedule(0.25) == pytest.approx(2.5e-4)
    # the last of 8 steps trains at progress 1/8 remaining
    assert model.actor.optimizer.param_groups[0]["lr"] == pytest.approx(2e-4 / 8)
    with pytest.raises(HyperparameterError, match="a schedule is 'lin_<initial value>', e.g. 'lin_3e-4'"):
        run_config.check_config("rcql", {"learning_rate": "lin_fast"})


def test_a_run_opens_its_dataset_once(tiny_dataset_id, tmp_path, monkeypatch):
    import minari

    opened = []
    init = minari.MinariDataset.__init__
    monkeypatch.setattr(
        minari.MinariDataset, "__init__", lambda self, *a, **k: (opened.append(a), init(self, *a, **k))[1]
    )
    kwargs = dict(n_timesteps=4, log_folder=tmp_path, eval_freq=2, eval_episodes=1, verbose=0)
    train.run_training("bc", tiny_dataset_id, hyperparams={"batch_size": 16}, **kwargs)
    assert len(opened) == 1  # the envs (training, evaluation) and the transitions come from that one


def test_module_shims_run():
    proc = subprocess.run(
        [sys.executable, "-m", "rcql_sb3.train", "--help"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0 and "usage: rcql-train" in proc.stdout, proc.stderr
    # the other shims are the same three lines around their tool's main
    for name in ("evaluate", "plot", "collect"):
        shim = importlib.import_module(f"rcql_sb3.{name}")
        assert shim.main is importlib.import_module(f"rcql_sb3.cli.{name}").main


def test_help_and_flag_mistakes_import_no_torch(tmp_path):
    # torch and SB3 take seconds to import (12-17 s beside two training runs): --help and the commonest
    # mistakes (a mistyped dataset id, a model or buffer path that is not there, a bad -params value)
    # must not wait on them
    logs = tmp_path / "logs"
    saved = Path(__file__).parent / "data" / "rcql_885e598.zip"
    code = (
        "import sys, contextlib, io, importlib\n"
        "heavy = ('torch', 'stable_baselines3', 'sb3_contrib')\n"
        "for tool in ('train', 'evaluate', 'plot', 'collect', 'sweep'):\n"
        "    with contextlib.redirect_stdout(io.StringIO()) as out, contextlib.suppress(SystemExit):\n"
        "        importlib.import_module(f'rcql_sb3.cli.{tool}').main(['--help'])\n"
        "    assert f'usage: rcql-{tool}' in out.getvalue(), (tool, out.getvalue())\n"
        "print(sorted(m for m in (*heavy, 'minari') if m in sys.modules))\n"
        "from rcql_sb3.cli import evaluate, train\n"
        f"assert train.main(['--dataset', 'nope/hopper/typo-v0', '-n', '2', '-f', {str(logs)!r}]) == 2\n"
        f"assert evaluate.main(['--model', {str(tmp_path / 'none.zip')!r}]) == 2\n"
        f"assert evaluate.main(['--model', {str(saved)!r}, '--env', 'Hoper-v5']) == 2\n"
        # a bad -params value beside the config's policy_kwargs string, on the shipped dataset
        f"assert train.main(['-n', '2', '-f', {str(logs)!r}, '-params', 'cql_alpha:-1']) == 2\n"
        "from rcql_sb3.cli import collect\n"
        "new = ['--env', 'Hopper-v5', '--dataset-id', 'mine/hopper/x-v0']\n"
        f"assert collect.main([*new, '--policy', {str(tmp_path / 'agent.zip')!r}, '-n', '10']) == 2\n"
        f"assert collect.main([*new, '--from-replay-buffer', {str(tmp_path / 'buffer.pkl')!r}]) == 2\n"
        "print(sorted(m for m in heavy if m in sys.modules))\n"
    )
    env = {**os.environ, "MINARI_DATASETS_PATH": str(tmp_path / "minari")}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["[]", "[]"], proc.stdout
    assert "nope/hopper/typo-v0 not found" in proc.stderr and "no model at" in proc.stderr, proc.stderr
    assert "cql_alpha=-1 is invalid" in proc.stderr and "unknown env 'Hoper-v5'" in proc.stderr, proc.stderr
    assert f"no model at {tmp_path / 'agent.zip'}" in proc.stderr and "no replay buffer at" in proc.stderr
    assert not logs.exists()  # nothing written
    # the lazy exports still give the classes, and an unknown name is an AttributeError
    import rcql_sb3
    import rcql_sb3.experiment

    assert rcql_sb3.RCQL is RCQL and rcql_sb3.experiment.run_training is train.run_training
    assert set(rcql_sb3.__all__) <= set(dir(rcql_sb3))
    with pytest.raises(AttributeError, match="no attribute 'RQCL'"):
        rcql_sb3.RQCL  # noqa: B018


# ------------------------------------------------ user errors: one line, exit 2, nothing written


def assert_one_line_error(code, err, *parts):
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    for part in parts:
        assert part in err, err


@pytest.mark.parametrize(
    "param, message",
    [
        ("cql_alpha:abc", "hyperparameter cql_alpha='abc' is invalid: cql_alpha must be a number >= 0"),
        ("cql_alpha:-1", "hyperparameter cql_alpha=-1 is invalid: cql_alpha must be a number >= 0"),
        ("batch_size:0", "hyperparameter batch_size=0 is invalid: batch_size must be an integer >= 1"),
        ("gamma:1.5", "hyperparameter gamma=1.5 is invalid: gamma must be a number in (0, 1]"),
        ("learning_rate:0", "hyperparameter learning_rate=0 is invalid"),
        ("penalty_form:'bogus'", "penalty_form must be one of 'weighted', 'logits_mean'"),
        ("precision:fp16", "precision must be one of 'fp32', 'bf16'"),
        ("relaxation:yes", "relaxation must be True or False"),
        ("behavior_pretrain_steps:2.5", "behavior_pretrain_steps must be an integer >= 0"),
        ("no_such_argument:1", "unknown hyperparameter 'no_such_argument' for rcql: use one of"),
        ("cql_alhpa:1", "unknown hyperparameter 'cql_alhpa' for rcql: did you mean 'cql_alpha'? (use one of"),
        ("learning_starts:10", "set it in the entry's finetune: block, used with --finetune-steps N"),
        # rl-zoo's env keys say why they have no use, not a look-alike ("n_envs" -> "env")
        ("n_envs:2", "unknown hyperparameter 'n_envs' for rcql: offline training steps no envs"),
        ("normalize:True", "VecNormalize would scale them twice: remove it"),
        (
            'policy_kwargs:"dict(net_arc=[64])"',
            "policy_kwargs has 'net_arc', which RCQLPolicy does not take: did you mean 'net_arch'?",
        ),  # fmt: skip
    ],
)
def test_bad_hyperparameters_fail_before_anything_is_written(
    param, message, tiny_dataset_id, tmp_path, capsys
):
    logs = tmp_path / "logs"
    code, _, err = run_main(
        train, ["--dataset", tiny_dataset_id, "-f", str(logs), "-n", "2", "-params", param], capsys
    )
    assert_one_line_error(code, err, "rcql-train: error: ", message)
    assert not logs.exists()


def test_bad_config_entry_and_whole_float_steps(tiny_dataset_id, tmp_path, capsys):
    conf = tmp_path / "conf.yml"
    conf.write_text(yaml.safe_dump({"default": {"n_timesteps": 5, "policy": "MlpPolicy", "tau": 0}}))
    argv = ["--dataset", tiny_dataset_id, "-f", str(tmp_path / "logs"), "-conf", str(conf)]
    code, _, err = run_main(train, argv, capsys)
    assert_one_line_error(code, err, "tau=0 is invalid: tau must be a number in (0, 1]")
    conf.write_text("- a list, not a mapping\n")
    code, _, err = run_main(train, argv, capsys)
    assert_one_line_error(code, err, "must map task names to hyperparameters")
    conf.write_text("default:\n  batch_size: 16\n  policy_kwargs: [1, 2\n")  # where, not only what
    code, _, err = run_main(train, argv, capsys)
    where = "while parsing a flow sequence at line 3, column 18: expected ',' or ']'"
    assert_one_line_error(code, err, where, "line 4, column 1")
    assert not (tmp_path / "logs").exists()
    # rl-zoo writes step counts as floats (n_timesteps: !!float 1e6): whole ones are taken as ints
    conf.write_text(yaml.safe_dump({"default": {"n_timesteps": 3.0, "behavior_pretrain_steps": 4.0}}))
    code, _, err = run_main(
        train, [*argv, "--eval-freq", "-1", "--verbose", "0", "-params", *TINY[:4]], capsys
    )
    assert code == 0, err
    config = yaml.safe_load(next((tmp_path / "logs").glob("rcql/*/*/config.yml")).read_text())
    assert config["n_timesteps"] == 3 and config["behavior_pretrain_steps"] == 5  # TINY's -params win


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--env", "CartPole-v1"], "RCQL needs a continuous (Box) action space; CartPole-v1 has Discrete(2)"),
        (["--algo", "bc", "--env", "CartPole-v1"], "BC needs a continuous (Box) action space"),
        (
            ["--env", "HalfCheetah-v5"],
            (
                "observation space has shape (11,) but the env's has (17,)",
                "use the env the dataset was collected in, Hopper-v5.",
            ),
        ),
        (["--eval-episodes", "0"], "--eval-episodes must be >= 1"),
        (["--device", "tpu9"], "--device tpu9: not a torch device"),
    ],
)
def test_unusable_env_or_flag_fails_before_anything_is_written(
    argv, message, tiny_dataset_id, tmp_path, capsys
):
    logs = tmp_path / "logs"
    code, _, err = run_main(train, ["--dataset", tiny_dataset_id, "-f", str(logs), "-n", "2", *argv], capsys)
    assert_one_line_error(code, err, *([message] if isinstance(message, str) else message))
    assert not logs.exists()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["-n", "-5"], "-n -5: give a positive number of gradient steps, or leave it out (-1, as rl-zoo)"),
        (["--ref-min-score", "1"], "--ref-min-score needs --ref-max-score too"),
        (["--ref-max-score", "1"], "--ref-max-score needs --ref-min-score too"),
        (
            ["--ref-min-score", "2", "--ref-max-score", "2"],
            "--ref-min-score and --ref-max-score are both 2.0",
        ),
    ],
)
def test_bad_step_count_or_reference_scores_fail_before_anything_is_written(
    argv, message, tiny_dataset_id, tmp_path, capsys
):
    logs = tmp_path / "logs"
    try:
        code, _, err = run_main(train, ["--dataset", tiny_dataset_id, "-f", str(logs), *argv], capsys)
    except SystemExit as e:  # argparse's own error
        code, err = e.code, capsys.readouterr().err
    assert_one_line_error(code, err, message)
    assert not logs.exists()


def test_reference_scores_given_to_train_score_its_evaluations_and_stay_with_the_model(
    tiny_dataset_id, tmp_path
):
    kwargs = dict(n_timesteps=2, seed=0, log_folder=tmp_path / "logs", hyperparams=parse_params(TINY))
    refs = dict(ref_min_score=-100.0, ref_max_score=100.0)
    result = train.run_training(
        "rcql", tiny_dataset_id, eval_freq=2, eval_episodes=1, verbose=0, **refs, **kwargs
    )
    # not the dataset's D4RL ones
    assert (result["ref_min_score"], result["ref_max_score"]) == (-100.0, 100.0)
    evaluations = np.load(result["evaluations_path"])
    np.testing.assert_allclose(evaluations["normalized_scores"], (evaluations["results"] + 100.0) / 2.0)
    info = RCQL.load(result["model_path"]).dataset_info
    assert (info.ref_min_score, info.ref_max_score) == (-100.0, 100.0)


def test_tools_write_each_warning_as_one_line_and_restore_the_format(capsys):
    import argparse
    import warnings

    from rcql_sb3.cli.common import run_cli

    shown = []

    def run(args):
        for category in (UserWarning, RuntimeWarning):
            shown.append(
                warnings.formatwarning("no reference scores", category, "/venv/bin/rcql-x", 8, "main()")
            )
        return 0

    before = warnings.formatwarning
    assert run_cli(argparse.ArgumentParser(prog="rcql-x"), run, []) == 0
    assert shown == [
        "rcql-x: warning: no reference scores\n",
        "rcql-x: RuntimeWarning: no reference scores\n",
    ]
    assert warnings.formatwarning is before


@pytest.fixture
def broken_dataset(tiny_dataset_id, minari_root, request):
    """A copy of the tiny dataset whose HDF5 file is cut to half ("truncated") or has its header zeroed."""
    import json
    import shutil

    dataset_id = f"rcqltest/hopper/broken-{request.param}-v0"
    folder = minari_root / dataset_id
    shutil.rmtree(folder, ignore_errors=True)
    shutil.copytree(minari_root / tiny_dataset_id, folder)
    meta = folder / "data" / "metadata.json"
    meta.write_text(json.dumps({**json.loads(meta.read_text()), "dataset_id": dataset_id}))
    hdf5 = folder / "data" / "main_data.hdf5"
    data = bytearray(hdf5.read_bytes())
    if request.param == "truncated":
        data = data[: len(data) // 2]
    else:
        data[:4096] = bytes(4096)
    hdf5.write_bytes(bytes(data))
    if request.param == "missing":
        hdf5.unlink()
    yield dataset_id, hdf5
    shutil.rmtree(folder, ignore_errors=True)


@pytest.fixture(scope="module")
def tiny_model_zips(tiny_dataset_id, tmp_path_factory):
    """An untrained RCQL and BC model of the tiny dataset (saved right after construction)."""
    import gymnasium as gym

    folder = tmp_path_factory.mktemp("models")
    for name, cls in (("rcql", RCQL), ("bc", BC)):
        # a fresh policy_kwargs each: SB3 adds its own entries to the dict it is given
        model = cls("MlpPolicy", gym.make("Hopper-v5"), dataset=tiny_dataset_id, batch_size=16,
                    policy_kwargs={"net_arch": [16, 16]}, device="cpu")  # fmt: skip
        model.save(folder / f"{name}.zip")
    return {"rcql": folder / "rcql.zip", "bc": folder / "bc.zip"}


@pytest.mark.parametrize("broken_dataset", ["truncated", "zeroed"], indirect=True)
def test_corrupt_dataset_file_is_one_line_in_train_and_evaluate(
    broken_dataset, tiny_model_zips, tmp_path, capsys
):
    dataset_id, hdf5 = broken_dataset
    logs = tmp_path / "logs"
    code, _, err = run_main(train, ["--dataset", dataset_id, "-f", str(logs), "-n", "2"], capsys)
    assert_one_line_error(code, err, str(hdf5), "looks truncated or corrupt", f"minari download {dataset_id}")
    assert not logs.exists()
    argv = ["--model", str(tiny_model_zips["rcql"]), "--dataset", dataset_id, "-n", "1"]
    code, _, err = run_main(evaluate, argv, capsys)
    assert_one_line_error(code, err, str(hdf5), "looks truncated or corrupt", "--no-behavior")


@pytest.mark.parametrize("broken_dataset", ["missing"], indirect=True)
def test_incomplete_dataset_folder_is_one_line(broken_dataset, tiny_model_zips, tmp_path, capsys):
    dataset_id, hdf5 = broken_dataset
    logs = tmp_path / "logs"
    code, _, err = run_main(train, ["--dataset", dataset_id, "-f", str(logs), "-n", "2"], capsys)
    assert_one_line_error(
        code, err, f"dataset {dataset_id} in", "looks incomplete or corrupt", "minari download"
    )
    assert not logs.exists()
    argv = ["--model", str(tiny_model_zips["rcql"]), "--dataset", dataset_id, "-n", "1"]
    code, _, err = run_main(evaluate, argv, capsys)
    assert_one_line_error(code, err, "looks incomplete or corrupt", "--no-behavior")


def test_unreadable_evaluations_and_discrete_collect_are_one_line(minari_root, tmp_path, capsys):
    from rcql_sb3.cli import collect

    run = tmp_path / "logs" / "rcql" / "task_1"
    run.mkdir(parents=True)
    (run / "evaluations.npz").write_bytes(b"cut short")
    code, _, err = run_main(plot, [str(tmp_path / "logs"), "-o", str(tmp_path / "curves.png")], capsys)
    assert_one_line_error(code, err, f"cannot read {run / 'evaluations.npz'}")
    assert not (tmp_path / "curves.png").exists()
    argv = ["--env", "CartPole-v1", "--policy", "random", "-n", "5", "--dataset-id", "rcqltest/cartpole/x-v0"]
    code, _, err = run_main(collect, argv, capsys)
    assert_one_line_error(code, err, "CartPole-v1 has Discrete(2)")


def test_model_for_other_spaces_or_algorithm_is_one_line(tiny_dataset_id, tiny_model_zips, tmp_path, capsys):
    code, _, err = run_main(
        evaluate, ["--model", str(tiny_model_zips["rcql"]), "--env", "HalfCheetah-v5"], capsys
    )
    assert_one_line_error(
        code, err, "was trained with observation space", "HalfCheetah-v5 has", "--env Hopper-v5"
    )
    code, _, err = run_main(evaluate, ["--model", str(tiny_model_zips["bc"]), "--algo", "rcql"], capsys)
    assert_one_line_error(code, err, "was saved by bc, not rcql")
    damaged = tmp_path / "damaged.zip"
    damaged.write_bytes(tiny_model_zips["rcql"].read_bytes()[:2000])
    code, _, err = run_main(evaluate, ["--model", str(damaged)], capsys)
    assert_one_line_error(code, err, "is not a Stable-Baselines3 model zip")

    logs = tmp_path / "logs"
    argv = ["--dataset", tiny_dataset_id, "-f", str(logs), "-n", "2", "-i", str(tiny_model_zips["bc"])]
    code, _, err = run_main(train, argv, capsys)
    assert_one_line_error(code, err, "was saved by bc, not rcql: pass the --algo it was trained with")
    assert not logs.exists()


def test_evaluate_checks_reference_scores_and_the_dataset_before_the_episodes(
    tiny_dataset_id, tiny_model_zips, capsys, monkeypatch
):
    from rcql_sb3 import evaluation

    monkeypatch.setattr(evaluation, "evaluate_model", lambda *a, **k: pytest.fail("episodes ran first"))
    model = ["--model", str(tiny_model_zips["rcql"]), "-n", "1"]
    code, _, err = run_main(evaluate, [*model, "--ref-min-score", "5", "--ref-max-score", "5"], capsys)
    assert_one_line_error(code, err, "--ref-min-score and --ref-max-score must differ")
    monkeypatch.undo()
    code, out, _ = run_main(evaluate, [*model, "--dataset", "rcqltest/hopper/tiny-typo-v0"], capsys)
    assert code == 0 and "note: dataset rcqltest/hopper/tiny-typo-v0 is not in the local Minari root" in out


def test_seed_is_drawn_and_recorded_and_flags_own_what_they_set(tiny_dataset_id, tmp_path, capsys):
    logs = tmp_path / "logs"
    argv = ["--algo", "bc", "--dataset", tiny_dataset_id, "-f", str(logs), "-n", "2", "--eval-freq", "-1"]
    seeds = []
    for n in (1, 2):  # no --seed, as rl_zoo3: a random seed per run, printed and recorded
        code, out, err = run_main(train, [*argv, "-params", "batch_size:16"], capsys)
        assert code == 0, err
        run = logs / "bc" / f"{tiny_dataset_id.replace('/', '-')}_{n}" / tiny_dataset_id.replace("/", "-")
        seed = yaml.safe_load((run / "config.yml").read_text())["seed"]
        assert isinstance(seed, int) and 0 <= seed < 2**32 - 1
        assert yaml.safe_load((run / "args.yml").read_text())["seed"] == seed and f", seed {seed}," in out
        seeds.append(seed)
    assert seeds[0] != seeds[1]
    # RCQL's header says what -n does not count
    code, out, err = run_main(
        train,
        ["--dataset", tiny_dataset_id, "-f", str(logs), "-n", "2", "--eval-freq", "-1", "-params", *TINY],
        capsys,
    )
    assert code == 0, err
    assert "2 gradient steps after 5 steps of behavior pre-training (behavior_pretrain_steps), seed " in out

    # what a flag sets is not a hyperparameter: -params or an entry that sets it is refused
    flags = [("dataset:x/y-v0", "--dataset"), ("env:Walker2d-v5", "--env"), ("seed:5", "--seed")]
    flags += [("verbose:0", "--verbose"), ("tensorboard_log:tb", "-tb/--tensorboard-log")]
    for key, flag in flags:
        code, _, err = run_main(train, [*argv, "-params", key], capsys)
        assert_one_line_error(
            code, err, f"-params {key.split(':')[0]}:... is what {flag} sets: pass {flag} instead"
        )
    conf = tmp_path / "bc.yml"
    conf.write_text(f"{tiny_dataset_id}:\n  n_timesteps: 2\n  dataset: {tiny_dataset_id}\n  seed: 3\n")
    code, _, err = run_main(train, [*argv, "-conf", str(conf)], capsys)
    assert_one_line_error(
        code, err, f"entry '{tiny_dataset_id}' of {conf} sets seed: 3, which the run's --seed sets"
    )
    conf.write_text(f"{tiny_dataset_id}:\n  n_timesteps: 2\n  dataset: {tiny_dataset_id}\n")  # its own: fine
    code, _, err = run_main(train, [*argv, "-conf", str(conf), "--seed", "4"], capsys)
    assert code == 0, err
    assert len(list((logs / "bc").iterdir())) == 3  # the refused ones made no run folder


def test_failed_runs_are_marked_and_skipped(tiny_dataset_id, tmp_path, capsys):
    from stable_baselines3.common.callbacks import BaseCallback

    class FailAt(BaseCallback):
        def __init__(self, step, error):
            super().__init__()
            self.step, self.error = step, error

        def _on_step(self):
            if self.num_timesteps == self.step:
                raise self.error
            return True

    logs = tmp_path / "logs"
    kwargs = dict(n_timesteps=4, seed=0, log_folder=logs, hyperparams=parse_params(TINY), verbose=0)
    kwargs.update(eval_freq=2, eval_episodes=1)
    finished = train.run_training("rcql", tiny_dataset_id, **kwargs)
    with pytest.raises(RuntimeError, match="boom"):
        train.run_training("rcql", tiny_dataset_id, callbacks=[FailAt(3, RuntimeError("boom"))], **kwargs)
    with pytest.raises(KeyboardInterrupt) as interrupted:
        train.run_training("rcql", tiny_dataset_id, callbacks=[FailAt(3, KeyboardInterrupt())], **kwargs)
    task = tiny_dataset_id.replace("/", "-")
    run1, run2, run3 = (logs / "rcql" / f"{task}_{i}" for i in (1, 2, 3))
    assert Path(finished["run_path"]) == run1 and not (run1 / "FAILED").exists()
    failed = (run2 / "FAILED").read_text()
    assert failed.startswith("RuntimeError: boom\n") and "Traceback" in failed
    assert (run2 / "evaluations.npz").is_file()  # evaluated at step 2, before it failed
    # Ctrl-C keeps the model trained so far, as rl_zoo3 does, and the folder says where it stopped
    said = f"interrupted at gradient step 3 of 4; the model so far is {run3 / f'{task}.zip'}"
    assert str(interrupted.value).startswith(said) and f"continue it with -i {run3 / f'{task}.zip'}" in str(
        interrupted.value
    )
    assert not (run3 / "FAILED").exists() and (run3 / "INTERRUPTED").read_text().startswith(said)
    assert RCQL.load(run3 / f"{task}.zip").num_timesteps == 3

    # rcql-evaluate takes the latest run that did not fail (an interrupted one, with a note), and says
    # which it skipped
    argv = ["--algo", "rcql", "--dataset", tiny_dataset_id, "-f", str(logs), "-n", "1", "--no-behavior"]
    code, out, err = run_main(evaluate, argv, capsys)
    assert code == 0, err
    assert f"note: {run3} was {said}" in out and f"model:   {run3 / f'{task}.zip'}" in out
    code, out, err = run_main(evaluate, [*argv, "--exp-id", "2"], capsys)
    assert_one_line_error(code, err, f"run {run2} failed (RuntimeError: boom; see its FAILED file)")
    (run3 / "INTERRUPTED").rename(run3 / "FAILED")  # as if it had failed: the latest good run is run 1
    code, out, err = run_main(evaluate, argv, capsys)
    assert code == 0, err
    assert f"skipping {run3}: it failed ({said}" in out
    assert f"skipping {run2}: it failed (RuntimeError: boom)" in out
    assert f"model:   {run1 / f'{task}.zip'}" in out
    (run3 / "FAILED").rename(run3 / "INTERRUPTED")
    code, _, err = run_main(evaluate, [*argv, "--exp-id", "9"], capsys)  # runs exist, not this one
    assert_one_line_error(
        code, err, f"no run 9 of rcql on {tiny_dataset_id} in {logs / 'rcql'}: its runs are [1, 2, 3]"
    )

    # rcql-plot leaves the failed run's curve out, and says so; the interrupted one's is in, with a note
    code, out, err = run_main(plot, [str(logs), "-o", str(tmp_path / "curves.png")], capsys)
    assert code == 0, err
    assert f"skipping {run2}: it failed (RuntimeError: boom)" in out and f"rcql {task}: 2 run(s)" in out
    assert f"note: {run3} was interrupted at gradient step 3 of 4: its curve stops there" in out
    code, _, err = run_main(plot, [str(run2), "-o", str(tmp_path / "curves.png")], capsys)
    assert_one_line_error(
        code, err, f"every run with evaluations under {run2} failed ({run2}: RuntimeError: boom)"
    )

    # a training run that diverges is one line too, and marked
    code, _, err = run_main(
        train,
        ["--dataset", tiny_dataset_id, "-f", str(logs), "-n", "3", "--eval-freq", "-1", "--verbose", "0",
         "-params", *TINY, "learning_rate:1e30", "actor_learning_rate:1e30", "cql_alpha:1e30"],
        capsys,
    )  # fmt: skip
    assert_one_line_error(code, err, "non-finite value")
    assert (logs / "rcql" / f"{task}_4" / "FAILED").read_text().startswith("FloatingPointError: ")


def test_an_interrupt_in_the_behavior_pretraining_keeps_no_untrained_model(
    tiny_dataset_id, tmp_path, monkeypatch
):
    from rcql_sb3.behavior import BehaviorMixin
    from rcql_sb3.experiment.errors import TrainingInterrupted

    def interrupted(self, *args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(BehaviorMixin, "pretrain_behavior", interrupted)
    logs = tmp_path / "logs"
    kwargs = dict(
        n_timesteps=4, seed=0, log_folder=logs, hyperparams=parse_params(TINY), verbose=0, eval_freq=-1
    )
    said = "interrupted during the behavior pre-training, before the first gradient step: no model was saved"
    with pytest.raises(KeyboardInterrupt, match=said) as stopped:
        train.run_training("rcql", tiny_dataset_id, **kwargs)
    assert not isinstance(stopped.value, TrainingInterrupted)  # nothing to continue with -i
    (run,) = (logs / "rcql").iterdir()
    assert not list(run.glob("*.zip")) and not (run / "INTERRUPTED").exists()
    assert (run / "FAILED").read_text().startswith(said)  # rcql-evaluate and rcql-plot skip it


def test_suite_runs_outside_the_checkout():
    """MuJoCo writes MUJOCO_LOG.TXT into the working directory (conftest moves it to a temporary one)."""
    import gymnasium as gym

    log = REPO / "MUJOCO_LOG.TXT"
    before = log.stat().st_mtime_ns if log.exists() else None
    gym.make("Hopper-v5").close()
    assert Path.cwd().resolve() != REPO
    assert (log.stat().st_mtime_ns if log.exists() else None) == before


@pytest.mark.skipif(sys.platform == "win32", reason="SIGTERM")
def test_a_killed_training_job_saves_its_model_like_an_interrupted_one(tiny_dataset_id, tmp_path):
    import signal
    import time

    logs = tmp_path / "logs"
    argv = [
        "--dataset",
        tiny_dataset_id,
        "-f",
        str(logs),
        "-n",
        "100000",
        "--eval-freq",
        "-1",
        "--log-interval",
        "10",
    ]
    proc = subprocess.Popen(
        [sys.executable, "-m", "rcql_sb3.train", *argv, "--verbose", "0", "-params", *TINY],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )  # fmt: skip
    run = logs / "rcql" / f"{tiny_dataset_id.replace('/', '-')}_1"
    try:
        for _ in range(1200):  # the gradient steps have begun once the log has their losses (a busy
            log = run / "progress.csv"  # machine: not before; a stop in the pre-training keeps no model)
            if (log.is_file() and "train/critic_loss" in log.read_text()) or proc.poll() is not None:
                break
            time.sleep(0.1)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGTERM)  # `kill`, or a batch scheduler ending the job
        _, err = proc.communicate(timeout=300)  # it saves its model first
    finally:
        proc.kill()
    assert proc.returncode == 130 and "rcql-train: interrupted at gradient step " in err, err
    assert (run / "INTERRUPTED").read_text().startswith("interrupted at gradient step ")
    assert not (run / "FAILED").exists() and (run / f"{tiny_dataset_id.replace('/', '-')}.zip").is_file()


def test_plot_keeps_grid_points_and_study_trials_apart_and_merges_only_seeds():
    from rcql_sb3.cli.plot import group_label

    npz = "evaluations.npz"
    assert group_label(Path("logs/rcql/bench-hopper-medium-v0_3") / npz) == "rcql bench-hopper-medium-v0"
    grid = [
        Path(f"sweep/rcql__t-v0__relax_log_c={c}__s{seed}/rcql/t-v0_1") / npz
        for c in ("-2.0", "2.0")
        for seed in (0, 1)
    ]
    assert [group_label(p) for p in grid] == ["rcql__t-v0__relax_log_c=-2.0"] * 2 + [
        "rcql__t-v0__relax_log_c=2.0"
    ] * 2
    study = [Path(f"optimize/trial_{n}/s{seed}/rcql/t-v0_1") / npz for n in (0, 1) for seed in (0, 1)]
    assert [group_label(p) for p in study] == ["trial_0 rcql t-v0"] * 2 + ["trial_1 rcql t-v0"] * 2
    single_seed = [Path(f"optimize/trial_{n}/rcql/t-v0_1") / npz for n in (0, 1)]
    assert [group_label(p) for p in single_seed] == ["trial_0 rcql t-v0", "trial_1 rcql t-v0"]


def test_plot_leaves_fine_tuning_phases_out_of_a_folder_search_unless_asked(tmp_path):
    from rcql_sb3.cli.plot import find_evaluations, group_label, plot_learning_curves

    run = tmp_path / "logs" / "rcql" / "t-v0_1"
    (run / "finetune").mkdir(parents=True)
    for path, steps in ((run, [5, 10]), (run / "finetune", [100, 200])):
        np.savez(path / "evaluations.npz", timesteps=np.array(steps), results=np.ones((2, 1)))
    assert find_evaluations([tmp_path / "logs"]) == [run / "evaluations.npz"]
    assert find_evaluations([run / "finetune"]) == [run / "finetune" / "evaluations.npz"]
    assert group_label(run / "finetune" / "evaluations.npz") == "rcql t-v0 fine-tuning"
    result = plot_learning_curves([run / "finetune"], tmp_path / "online.png")
    assert list(result["lines"]) == ["rcql t-v0 fine-tuning"] and (tmp_path / "online.png").is_file()
    assert result["unit"] == "env steps"  # and the offline curve's, beside it, gradient steps
    assert plot_learning_curves([run], tmp_path / "both.png")["unit"] == "gradient steps"


def test_video_without_moviepy_says_which_extra_and_leaves_no_empty_folder(tmp_path, capsys):
    from rcql_sb3.cli.evaluate import make_video_env, probe_renderer

    if importlib.util.find_spec("moviepy") is not None:
        pytest.skip("moviepy is installed: videos are written")
    os.environ.setdefault("MUJOCO_GL", "egl")
    if probe_renderer("Hopper-v5") is not None:
        pytest.skip("no offscreen renderer here")
    assert make_video_env("Hopper-v5", tmp_path / "videos", "x", 1) is None
    assert 'pip install "rcql-sb3[video]"' in capsys.readouterr().out
    assert not (tmp_path / "videos").exists()


def test_evaluate_takes_rl_zoo_enjoy_flags_and_the_last_checkpoint(tmp_path, capsys, monkeypatch):
    """enjoy.py's --load-last-checkpoint picks the checkpoint of the most steps (by number, not by
    name: 15 before 5); its --deterministic and --no-render are accepted; conflicting flags are one line."""
    from rcql_sb3.experiment.errors import UserError
    from rcql_sb3.experiment.folder import find_model

    run = tmp_path / "rcql" / "a-hopper-x-v0_1"
    run.mkdir(parents=True)
    with pytest.raises(UserError, match="runs save checkpoints only with --save-freq"):
        find_model(tmp_path, "rcql", "a/hopper/x-v0", load_last_checkpoint=True)
    for steps in (5, 15, 10):
        (run / f"rl_model_{steps}_steps.zip").write_bytes(b"")
    assert (
        find_model(tmp_path, "rcql", "a/hopper/x-v0", load_last_checkpoint=True).name
        == "rl_model_15_steps.zip"
    )
    with pytest.raises(
        UserError, match="checkpoints there: rl_model_5_steps.zip, rl_model_10_steps.zip, rl_model_15"
    ):
        find_model(tmp_path, "rcql", "a/hopper/x-v0", load_checkpoint=7)

    seen = {}
    monkeypatch.setattr(evaluate, "run_evaluation", lambda args: seen.update(vars(args)))
    common = ["--algo", "rcql", "--dataset", "a/hopper/x-v0", "-f", str(tmp_path)]
    assert evaluate.main([*common, "--load-last-checkpoint", "--deterministic", "--no-render"]) == 0
    assert seen["load_last_checkpoint"] and not seen["stochastic"]
    for clash in (["--stochastic", "--deterministic"], ["--load-best", "--load-last-checkpoint"]):
        with pytest.raises(SystemExit) as exc:
            evaluate.main([*common, *clash])
        assert exc.value.code == 2
        assert "not allowed with argument" in capsys.readouterr().err


def test_a_continued_run_records_the_network_it_trains(tiny_dataset_id, tiny_model_zips, tmp_path, capsys):
    """-i keeps the zip's network (as rl-zoo): config.yml says so, not the config's policy_kwargs."""
    logs = tmp_path / "logs"
    small = [p for p in TINY if not p.startswith("policy_kwargs")]
    argv = ["--dataset", tiny_dataset_id, "-f", str(logs), "-n", "2", "--eval-freq", "-1", "--seed", "0"]
    argv += ["-i", str(tiny_model_zips["rcql"]), "-params", "policy_kwargs:dict(net_arch=[64, 64])", *small]
    code, out, err = run_main(train, argv, capsys)
    assert code == 0, err
    assert "keeps its own network, policy_kwargs dict(net_arch=[16, 16])" in out
    task = tiny_dataset_id.replace("/", "-")
    config = yaml.safe_load((logs / "rcql" / f"{task}_1" / task / "config.yml").read_text())
    assert eval_policy_kwargs(config["policy_kwargs"]) == {"net_arch": [16, 16]}
    assert RCQL.load(logs / "rcql" / f"{task}_1" / f"{task}.zip").policy.net_arch == [16, 16]
    # stopped and resumed (without -i, as a resume asks), it still records the zip's network
    argv[argv.index("-f") + 1] = str(tmp_path / "resumed")
    checkpoints = ["--checkpoint-dir", str(tmp_path / "ckpt"), "--checkpoint-freq", "1"]
    assert run_main(train, [*argv, *checkpoints], capsys)[0] == 0
    resume = [a for a in argv if a != "-i" and a != str(tiny_model_zips["rcql"])]
    resume[resume.index("-n") + 1] = "3"
    code, out, err = run_main(train, [*resume, *checkpoints], capsys)
    assert code == 0 and "Resuming from the checkpoint at step 2" in out, err
    config = yaml.safe_load((tmp_path / "resumed" / "rcql" / f"{task}_1" / task / "config.yml").read_text())
    assert eval_policy_kwargs(config["policy_kwargs"]) == {"net_arch": [16, 16]}


def test_policy_kwargs_text_reads_back_as_the_models_network(tiny_dataset_id):
    import gymnasium as gym
    import torch as th
    from torch import nn

    from rcql_sb3.experiment.config import policy_kwargs_text

    asked = {
        "net_arch": {"pi": [8], "qf": [8, 8]},
        "activation_fn": nn.Tanh,
        "optimizer_class": th.optim.AdamW,
    }
    model = RCQL("MlpPolicy", gym.make("Hopper-v5"), dataset=tiny_dataset_id, policy_kwargs=dict(asked))
    text = policy_kwargs_text(model)
    assert eval_policy_kwargs(text) == asked  # SB3's and RCQL's own entries (use_sde, behavior_lr) left out
    default = RCQL("MlpPolicy", gym.make("Hopper-v5"), dataset=tiny_dataset_id)
    assert eval_policy_kwargs(policy_kwargs_text(default)) == {
        "net_arch": {"pi": [256, 256], "qf": [256, 256]}
    }


def test_a_model_path_without_its_zip_suffix_loads_as_in_sb3(tiny_model_zips):
    from rcql_sb3.cli.evaluate import load_model

    stem = str(tiny_model_zips["rcql"])[: -len(".zip")]
    assert isinstance(load_model(stem), RCQL)  # SB3's load appends .zip too
    with pytest.raises(CLIError, match="no model at"):
        load_model(stem + "-missing")


def test_an_option_given_twice_is_noted_as_the_last_one_wins(capsys):
    """rl-zoo's -params keeps the last list only: a wrapper's -params and the user's own would silently
    lose the first (a probe trained 2x256 networks for 10 minutes that way)."""
    from rcql_sb3.cli import sweep, train

    args = train.build_parser().parse_args(
        ["-params", "batch_size:32", "-n", "5", "-params", "n_action_samples:2"]
    )
    assert args.hyperparams == ["n_action_samples:2"] and args.n_timesteps == 5  # argparse's rule, kept
    assert (
        "note: -params is given more than once: the last one replaces the earlier ones"
        in capsys.readouterr().err
    )
    train.build_parser().parse_args(["-n", "10", "-n", "-5"])
    assert "note: -n is given more than once" in capsys.readouterr().err
    train.build_parser().parse_args(["-params", "batch_size:32", "n_action_samples:2", "-n", "5"])
    assert capsys.readouterr().err == ""
    sweep.build_parser().parse_args(["g.yml", "--hyperparams", "a:1", "-params", "b:2"])
    assert "note: -params is given more than once" in capsys.readouterr().err
