"""``python -m rcql_sb3.train`` / ``rcql-train``: train RCQL, CQL or BC on a Minari dataset, rl-zoo style.

Flags follow rl_zoo3's ``train.py``; hyperparameters come from ``zoo_configs/<algo>.yml`` (an entry
per task: the dataset id, else the env id, else ``default``) with ``-params key:value`` overrides.
Each run writes ``<log-folder>/<algo>/<task>_<N>/``::

    <task>.zip            the final model            best_model.zip   best evaluation so far
    evaluations.npz       SB3's keys + normalized_scores
    progress.csv          training statistics        rl_model_<steps>_steps.zip  checkpoints
    <task>/config.yml     resolved hyperparameters   <task>/args.yml  the command-line arguments

where ``<task>`` is the dataset id with ``/`` replaced by ``-``. Offline, a timestep is one gradient step.
With ``--finetune-steps N`` the model then fine-tunes online for N env steps (``RCQL.finetune`` with the
config's ``finetune:`` block) and writes the same files, counted in env steps, to ``<run>/finetune/``.
Hyperparameters are checked (rcql_sb3/params.py) before the folder is made; a run that fails or is
interrupted once it exists gets a ``FAILED`` file (the error, then its traceback), and ``rcql-evaluate``,
``rcql-plot`` and the benchmark runner skip it.
"""

from __future__ import annotations

import argparse
import ast
import importlib.resources
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
import yaml

from rcql_sb3.cli.common import (
    FAILED_FILE,
    CLIError,
    OneLineArgumentParser,
    detect_algo,
    get_algo_class,
    marks_failure,
    run_cli,
)
from rcql_sb3.cli.train_finetune import resolve_finetune, run_finetune
from rcql_sb3.datasets import DEFAULT_DATASET_ID, ensure_dataset
from rcql_sb3.params import HyperparameterError, check_hyperparams, hyperparameters

if TYPE_CHECKING:
    from importlib.resources.abc import Traversable

# --algo name -> (class name for get_algo_class, kwargs that define the algorithm, applied under the config)
ALGOS: dict[str, tuple[str, dict[str, Any]]] = {
    "rcql": ("rcql", {}),
    "cql": ("rcql", {"relaxation": False, "optimality_weighting": False}),
    "bc": ("bc", {}),
}
# Keys of a config entry that are not constructor arguments of the algorithm.
NON_ALGO_KEYS = ("n_timesteps", "policy", "dataset", "env", "finetune")


def task_name(dataset_id: str) -> str:
    """:return: the folder name of a dataset id: ``bench/hopper/medium-v0`` -> ``bench-hopper-medium-v0``."""
    return dataset_id.replace("/", "-")


def parse_value(text: str) -> Any:
    """
    A ``-params`` value, as rl-zoo reads them: a Python literal (``1e-4``, ``True``, ``[256, 256]``,
    ``None``), ``dict(...)`` / ``nn.ReLU`` expressions for ``policy_kwargs``, else the plain string.

    :param text: the text after ``key:``
    :return: the value
    """
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        pass
    if text.startswith("dict(") or text.startswith("nn."):
        return text  # evaluated with the policy_kwargs rules in resolve_hyperparams
    return text


def parse_params(items: Sequence[str] | None) -> dict[str, Any]:
    """
    :param items: ``key:value`` strings (rl-zoo's ``-params``)
    :return: the overrides
    """
    params: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition(":")
        if not sep or not key:
            raise CLIError(f"-params takes key:value pairs (e.g. cql_alpha:10), got '{item}'")
        params[key] = parse_value(value)
    return params


def eval_policy_kwargs(value: Any) -> dict[str, Any]:
    """
    ``policy_kwargs`` from a config: a mapping, or rl-zoo's string form ``"dict(net_arch=[256, 256])"``
    (evaluated with only ``dict`` and ``torch.nn`` in scope, as rl-zoo does with its configs).

    :param value: dict, string or None
    :return: the keyword arguments
    """
    if value is None:
        return {}
    if isinstance(value, dict):
        return dict(value)
    from torch import nn

    try:
        result = eval(str(value), {"__builtins__": {}}, {"dict": dict, "nn": nn})  # noqa: S307
    except Exception as e:
        raise CLIError(f"cannot read policy_kwargs {value!r}: {e}") from e
    if not isinstance(result, dict):
        raise CLIError(f"policy_kwargs must be a dict, got {value!r}")
    return result


def config_dir() -> Traversable:
    """
    :return: the folder of the shipped ``<algo>.yml`` files, the package data ``rcql_sb3.zoo_configs``: in
        a checkout a symlink to the repository's top-level ``zoo_configs/``, in a wheel the files
        themselves. Where a checkout has no symlinks (git on Windows without them), that folder itself.
    """
    try:
        return importlib.resources.files("rcql_sb3.zoo_configs")
    except ModuleNotFoundError:
        return Path(__file__).resolve().parents[2] / "zoo_configs"


def default_conf_file(algo: str) -> Traversable:
    """:return: the shipped ``zoo_configs/<algo>.yml`` (see :func:`config_dir`)."""
    return config_dir() / f"{algo}.yml"


def resolve_hyperparams(
    algo: str,
    dataset_id: str,
    env_id: str | None = None,
    conf_file: str | Path | None = None,
    overrides: dict[str, Any] | None = None,
) -> tuple[str, dict[str, Any]]:
    """
    The hyperparameters of one run: the config entry of the task (dataset id, else env id, else
    ``default``), then ``overrides`` on top.

    :param algo: ``rcql``, ``cql`` or ``bc``
    :param dataset_id: the dataset's Minari id
    :param env_id: the env id (second lookup key)
    :param conf_file: YAML file (default: ``zoo_configs/<algo>.yml``)
    :param overrides: ``-params`` values
    :return: (the config key used, hyperparameters including ``n_timesteps`` and ``policy``)
    """
    path = Path(conf_file) if conf_file is not None else default_conf_file(algo)
    if not path.is_file():
        raise CLIError(f"config file {path} not found: pass -conf/--conf-file PATH.yml")
    try:
        config = yaml.safe_load(path.read_text()) or {}
    except (OSError, UnicodeDecodeError) as e:
        raise CLIError(f"cannot read {path}: {e}") from e
    except yaml.YAMLError as e:
        raise CLIError(f"cannot parse {path}: {str(e).splitlines()[0]}") from e
    if not isinstance(config, dict):
        raise CLIError(f"{path} must map task names to hyperparameters, got a {type(config).__name__}")
    for key in (dataset_id, env_id, "default"):
        if key is not None and key in config:
            break
    else:
        raise CLIError(
            f"no hyperparameters for '{dataset_id}'{f' or {env_id}' if env_id else ''} in {path}: "
            "add an entry for it (or a 'default' entry), or pass -conf with another file"
        )
    if not isinstance(config[key] or {}, dict):
        raise CLIError(f"entry '{key}' of {path} must map hyperparameter names to values")
    hyperparams = dict(config[key] or {})
    hyperparams.update(overrides or {})
    return key, hyperparams


def check_config(algo: str, params: dict[str, Any]) -> dict[str, Any]:
    """
    Check a resolved config entry against the hyperparameter table (rcql_sb3/params.py) before
    anything is built or written.

    :param algo: ``rcql``, ``cql`` or ``bc``
    :param params: the entry with ``-params`` applied (``policy_kwargs`` may still be a string)
    :return: the entry with ``policy_kwargs`` evaluated and whole floats made ints where ints belong
    :raises HyperparameterError: for an unknown name or a value that is not allowed
    """
    known = hyperparameters(algo, config=True)

    def unknown(name: str) -> None:
        raise HyperparameterError(
            f"unknown hyperparameter '{name}' for {algo}: use one of {', '.join(sorted(known))}"
        )

    params = dict(params)
    if "policy_kwargs" in params:
        params["policy_kwargs"] = eval_policy_kwargs(params["policy_kwargs"])
    return check_hyperparams(algo, params, config=True, coerce=True, on_unknown=unknown)


def check_device(device: str) -> None:
    """Fail in one line for a torch device that does not exist here (torch would fail mid-setup)."""
    import torch as th

    try:
        parsed = th.device(device) if device != "auto" else None
    except (RuntimeError, TypeError) as e:
        raise CLIError(f"--device {device}: not a torch device (use auto, cpu, cuda or cuda:N)") from e
    if parsed is not None and parsed.type == "cuda" and not th.cuda.is_available():
        raise CLIError(f"--device {device}: this torch has no CUDA device available (use --device cpu)")


def get_latest_run_id(log_path: Path, task: str) -> int:
    """:return: the largest ``N`` of the ``<task>_<N>`` folders in ``log_path`` (0 when none), as rl-zoo."""
    run_ids = [0]
    for path in log_path.glob(f"{task}_*"):
        suffix = path.name[len(task) + 1 :]
        if suffix.isdigit():
            run_ids.append(int(suffix))
    return max(run_ids)


def check_dataset(dataset_id: str) -> None:
    """Fail with what to do when a Minari dataset is not available locally."""
    from minari.storage import get_dataset_path

    ensure_dataset(dataset_id)  # the datasets shipped with the package are copied in on first use
    folder = get_dataset_path(dataset_id)
    if not (folder / "data").is_dir():
        raise CLIError(
            f"dataset {dataset_id} not found in {get_dataset_path()}: download it with "
            f"`minari download {dataset_id}`, or set MINARI_DATASETS_PATH to the folder that holds it"
        )
    import minari

    try:  # reads the metadata only; the data file is read (and checked) when the model is built
        minari.load_dataset(dataset_id)
    except (ValueError, OSError, KeyError) as e:  # JSONDecodeError is a ValueError
        raise CLIError(
            f"dataset {dataset_id} in {folder} cannot be opened, it looks incomplete or corrupt "
            f"({' '.join(str(e).split())}): delete the folder and fetch it again with "
            f"`minari download {dataset_id}` (a dataset shipped with rcql-sb3 is copied in again on its "
            "next use)"
        ) from e


def make_env(dataset_id: str, env_id: str | None) -> gym.Env:
    """The dataset's env (from its Minari metadata), or ``env_id`` when given."""
    if env_id is not None:
        try:
            return gym.make(env_id)
        except gym.error.Error as e:
            raise CLIError(f"unknown env '{env_id}': {e}") from e
    from rcql_sb3.data import recover_env

    return recover_env(dataset_id)


def _make_logger(run_path: Path, tensorboard_log: str | None, tb_name: str, verbose: int) -> Any:
    from stable_baselines3.common.logger import Logger, make_output_format

    formats = [make_output_format("csv", str(run_path))]
    if verbose >= 1:
        formats.append(make_output_format("stdout", str(run_path)))
    if tensorboard_log is not None:
        try:
            import tensorboard  # noqa: F401
        except ImportError as e:
            raise CLIError("--tensorboard-log needs tensorboard: pip install tensorboard") from e
        tb_path = Path(tensorboard_log) / tb_name
        formats.append(make_output_format("tensorboard", str(tb_path)))
    return Logger(str(run_path), formats)


def run_training(
    algo: str = "rcql",
    dataset: str | None = None,
    n_timesteps: int | None = None,
    seed: int | None = 0,
    log_folder: str | Path = "logs",
    hyperparams: dict[str, Any] | None = None,
    env: str | None = None,
    conf_file: str | Path | None = None,
    eval_freq: int = 5000,
    eval_episodes: int = 10,
    save_freq: int = -1,
    tensorboard_log: str | None = None,
    device: str = "auto",
    progress: bool = False,
    trained_agent: str | Path | None = None,
    log_interval: int = 1000,
    num_threads: int = -1,
    callbacks: Sequence[Any] = (),
    verbose: int = 1,
    cli_args: dict[str, Any] | None = None,
    checkpoint_dir: str | Path | None = None,
    checkpoint_freq: int = 10_000,
    finetune_steps: int | None = None,
) -> dict[str, Any]:
    """
    Train one model and write an rl-zoo-style run folder; callable in-process (benchmarks, sweeps).

    :param algo: ``rcql``, ``cql`` (RCQL with relaxation and optimality weighting off) or ``bc``
    :param dataset: Minari dataset id (default: the dataset shipped with the package)
    :param n_timesteps: gradient steps (default: the config's ``n_timesteps``)
    :param seed: random seed (None: random)
    :param log_folder: root of the run folders (``<log_folder>/<algo>/<task>_<N>``)
    :param hyperparams: overrides of the config entry (like ``-params``)
    :param env: evaluation env id (default: the dataset's env)
    :param conf_file: hyperparameter YAML (default: ``zoo_configs/<algo>.yml``)
    :param eval_freq: evaluate every this many gradient steps (<= 0: no evaluation)
    :param eval_episodes: episodes per evaluation
    :param save_freq: save a checkpoint every this many gradient steps (<= 0: none)
    :param tensorboard_log: TensorBoard root folder (None: off)
    :param device: torch device
    :param progress: show a progress bar
    :param trained_agent: model zip to continue training from
    :param log_interval: dump training statistics every this many gradient steps
    :param num_threads: torch CPU threads (-1: torch's default). On a busy machine one thread can be
        several times faster than two that compete with other processes for the cores
    :param callbacks: further SB3 callbacks (e.g. a Ray Tune reporter)
    :param verbose: 0 silent, 1 info
    :param cli_args: the command-line arguments, saved as ``args.yml``
    :param checkpoint_dir: write a resumable checkpoint (:mod:`rcql_sb3.checkpoint`) here every
        ``checkpoint_freq`` gradient steps; when it already holds one, resume that run instead (same
        run folder, evaluations and log continued, same result as a run that was never stopped)
    :param checkpoint_freq: gradient steps between resumable checkpoints
    :param finetune_steps: env steps of online fine-tuning after the offline training (None or < 0: the
        config's ``finetune: n_timesteps``, else none); eval/save frequencies count env steps there
    :return: ``algo``, ``dataset``, ``env_id``, ``seed``, ``run_path``, ``model_path``,
        ``best_model_path`` (or None), ``evaluations_path`` (or None), ``config_path``, ``hyperparams``,
        ``n_timesteps``, ``train_time_s``, ``steps_per_second``, ``ref_min_score``, ``ref_max_score``,
        ``last_mean_return``, ``last_normalized_score``, ``best_mean_return``, ``best_normalized_score``
        (the evaluation values are None without evaluation or reference scores), ``resumed_from``
        (the checkpoint's step, or None)
        (the evaluation values are None without evaluation or reference scores), and ``finetune``: None,
        or the fine-tuning phase's results (:func:`rcql_sb3.cli.train_finetune.run_finetune`)
    """
    from stable_baselines3.common.callbacks import CheckpointCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from rcql_sb3.checkpoint import TrainingCheckpointCallback, latest_checkpoint
    from rcql_sb3.data import DatasetError
    from rcql_sb3.evaluation import NormalizedEvalCallback

    if algo not in ALGOS:
        raise CLIError(f"unknown algorithm '{algo}': use one of {', '.join(ALGOS)}")
    if eval_freq > 0 and eval_episodes < 1:
        raise CLIError(
            f"--eval-episodes must be >= 1 when evaluating (--eval-freq {eval_freq}), got {eval_episodes}"
        )
    check_device(device)
    if trained_agent is not None and not (
        str(trained_agent).endswith(".zip") and os.path.isfile(trained_agent)
    ):
        raise CLIError(f"--trained-agent {trained_agent} is not a saved model .zip")
    class_name, fixed = ALGOS[algo]
    if trained_agent is not None and detect_algo(trained_agent) != class_name:
        raise CLIError(
            f"--trained-agent {trained_agent} was saved by {detect_algo(trained_agent)}, not {class_name}: "
            "pass the --algo it was trained with"
        )
    if num_threads > 0:
        import torch as th

        th.set_num_threads(num_threads)
    dataset = dataset or DEFAULT_DATASET_ID
    check_dataset(dataset)
    train_env = make_env(dataset, env)
    env_id = train_env.spec.id if train_env.spec is not None else env
    if not isinstance(train_env.action_space, gym.spaces.Box):
        raise CLIError(
            f"{class_name.upper()} needs a continuous (Box) action space; "
            f"{env_id or 'the env'} has {train_env.action_space}"
        )
    config_key, params = resolve_hyperparams(algo, dataset, env_id, conf_file, hyperparams)
    if n_timesteps is not None and n_timesteps > 0:
        params["n_timesteps"] = n_timesteps
    finetune_steps, finetune_kwargs = resolve_finetune(algo, params, finetune_steps)
    if finetune_steps == 0:
        params.pop("finetune", None)  # recorded only for runs that fine-tune
    checked = check_config(algo, params)
    # the saved config.yml keeps policy_kwargs as written (rl-zoo's string form is valid YAML, nn.ReLU is not)
    params = {**checked, **{k: params[k] for k in ("policy_kwargs",) if k in params}}
    n_timesteps = params.get("n_timesteps")
    if n_timesteps is None:
        raise CLIError("give the number of gradient steps: -n/--n-timesteps N, or n_timesteps in the config")
    resume = latest_checkpoint(checkpoint_dir) if checkpoint_dir is not None else None
    if resume is not None and trained_agent is not None:
        raise CLIError(
            f"{checkpoint_dir} holds a checkpoint to resume: drop --trained-agent, or the checkpoint"
        )
    if resume is not None and resume.step >= n_timesteps:
        raise CLIError(
            f"the checkpoint in {checkpoint_dir} is at step {resume.step}, the end of this "
            f"{n_timesteps}-step run: nothing to resume (delete the folder to train again)"
        )
    if checkpoint_dir is not None and checkpoint_freq < 1:
        raise CLIError(f"--checkpoint-freq must be >= 1, got {checkpoint_freq}")

    algo_class = get_algo_class(class_name)
    kwargs = {**fixed, **{k: v for k, v in checked.items() if k not in NON_ALGO_KEYS}}

    try:
        if trained_agent is not None or resume is not None:
            # as rl-zoo: the saved network architecture wins over the config's policy_kwargs
            kwargs.pop("policy_kwargs", None)
            path = trained_agent if resume is None else resume.model_path
            model = algo_class.load(path, env=train_env, dataset=dataset, device=device, **kwargs)
        else:
            model = algo_class(
                params.get("policy", "MlpPolicy"),
                train_env,
                dataset=dataset,
                seed=seed,
                device=device,
                **kwargs,
            )
    except TypeError as e:
        # a name the table knows but this version of the class does not take: name it, no traceback
        raise CLIError(f"bad hyperparameter for {algo}: {e}") from e
    except DatasetError as e:  # e.g. --env with other spaces than the dataset's
        raise CLIError(f"dataset {dataset}: {e}") from e
    except ValueError as e:
        if trained_agent is not None and "spaces do not match" in str(e):  # SB3's check_for_correct_spaces
            raise CLIError(
                f"--trained-agent {trained_agent} was trained in other spaces than {env_id}'s ({e}): "
                "continue it on a dataset of the env it was trained in"
            ) from e
        raise

    task = task_name(dataset)
    log_path = Path(log_folder) / algo
    if resume is not None:  # the same run folder (made again if this checkout never had it)
        run_path = log_path / resume.meta["run_name"]
    else:
        run_path = log_path / f"{task}_{get_latest_run_id(log_path, task) + 1}"
    try:
        (run_path / task).mkdir(parents=True, exist_ok=resume is not None)
        (run_path / FAILED_FILE).unlink(missing_ok=True)  # a resumed run is no longer the failed one
    except OSError as e:
        raise CLIError(f"cannot create the run folder {run_path}: {e.strerror or e} (pick another -f)") from e
    # from here on a failure leaves the folder marked FAILED (rcql-evaluate and rcql-plot skip it)
    with marks_failure(run_path):
        config_path = run_path / task / "config.yml"
        saved_config = {
            "algo": algo,
            "dataset": dataset,
            "env": env_id,
            "seed": seed,
            "config_key": config_key,
        }
        saved_config.update(params)
        with open(config_path, "w") as f:
            yaml.safe_dump(saved_config, f, sort_keys=False)
        if cli_args is not None:
            with open(run_path / task / "args.yml", "w") as f:
                yaml.safe_dump(cli_args, f, sort_keys=False)
        if verbose >= 1:
            steps = f"{n_timesteps} gradient steps"
            print(f"{algo} on {dataset} ({env_id}), {steps}, config '{config_key}': {run_path}")

        model.set_logger(
            _make_logger(run_path, tensorboard_log, f"{task}_{run_path.name.rsplit('_', 1)[1]}", verbose)
        )

        callback_list = list(callbacks)
        eval_callback = None
        if eval_freq > 0:
            eval_env = DummyVecEnv([lambda: Monitor(make_env(dataset, env))])
            if seed is not None:
                eval_env.seed(seed)
            eval_callback = NormalizedEvalCallback(
                eval_env,
                n_eval_episodes=eval_episodes,
                eval_freq=eval_freq,
                log_path=str(run_path),
                best_model_save_path=str(run_path),
                verbose=verbose,
                evaluate_at_end=True,
            )
            callback_list.append(eval_callback)
        if save_freq > 0:
            callback_list.append(
                CheckpointCallback(save_freq, str(run_path), name_prefix="rl_model", verbose=verbose)
            )
        if checkpoint_dir is not None:  # after the evaluation, so a checkpoint holds its step's evaluation
            meta = {
                "run_name": run_path.name,
                "algo": algo,
                "dataset": dataset,
                "seed": seed,
                "n_timesteps": n_timesteps,
            }
            prior = resume.meta.get("train_time_s", 0.0) if resume is not None else 0.0
            callback_list.append(
                TrainingCheckpointCallback(
                    checkpoint_dir, checkpoint_freq, eval_callback, meta, prior, verbose
                )
            )
        if resume is not None:
            resume.restore(model, eval_callback)
            if verbose >= 1:
                print(f"Resuming from the checkpoint at step {resume.step}: {resume.path}")

        start = time.perf_counter()
        model.learn(
            n_timesteps - (resume.step if resume is not None else 0),
            callback=callback_list,
            log_interval=log_interval,
            reset_num_timesteps=trained_agent is None and resume is None,
            progress_bar=progress,
        )
        # a resumed run counts the time of its earlier stretches too (up to their last checkpoint)
        train_time = time.perf_counter() - start + (resume.meta.get("train_time_s", 0.0) if resume else 0.0)
        model_path = run_path / f"{task}.zip"
        model.save(model_path)

        ref_min, ref_max = model.dataset_info.get("ref_min_score"), model.dataset_info.get("ref_max_score")
        result: dict[str, Any] = {
            "algo": algo,
            "dataset": dataset,
            "env_id": env_id,
            "seed": seed,
            "run_path": str(run_path),
            "model_path": str(model_path),
            "best_model_path": None,
            "evaluations_path": None,
            "config_path": str(config_path),
            "hyperparams": params,
            "n_timesteps": n_timesteps,
            "train_time_s": train_time,
            "steps_per_second": n_timesteps / train_time if train_time > 0 else float("nan"),
            "resumed_from": resume.step if resume is not None else None,
            "ref_min_score": ref_min,
            "ref_max_score": ref_max,
            "last_mean_return": None,
            "last_normalized_score": None,
            "best_mean_return": None,
            "best_normalized_score": None,
        }
        if eval_callback is not None and eval_callback.evaluations_timesteps:
            result.update(
                best_model_path=str(run_path / "best_model.zip"),
                evaluations_path=str(run_path / "evaluations.npz"),
                last_mean_return=eval_callback.last_mean_reward,
                best_mean_return=eval_callback.best_mean_reward,
            )
            if eval_callback.has_reference_scores:
                result.update(
                    last_normalized_score=eval_callback.last_normalized_score,
                    best_normalized_score=float(
                        np.max(np.mean(eval_callback.evaluations_normalized, axis=1))
                    ),
                )
        if verbose >= 1:
            print(
                f"Trained {n_timesteps} gradient steps in {train_time:.0f} s "
                f"({result['steps_per_second']:.1f} steps/s). Saved model to {model_path}"
            )
            if result["evaluations_path"]:
                print(f"Evaluations: {result['evaluations_path']}, best model: {result['best_model_path']}")
        result["finetune"] = None
        if finetune_steps > 0:
            result["finetune"] = run_finetune(
                model,
                finetune_steps,
                finetune_kwargs,
                run_path / "finetune",
                task,
                make_eval_env=lambda: Monitor(make_env(dataset, env)),
                make_logger=lambda path: _make_logger(path, tensorboard_log, f"{task}_finetune", verbose),
                seed=seed,
                eval_freq=eval_freq,
                eval_episodes=eval_episodes,
                save_freq=save_freq,
                progress=progress,
                verbose=verbose,
            )
        train_env.close()
        return result


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(
        prog="rcql-train", description="Train RCQL / CQL / BC on a Minari dataset (rl-zoo style)."
    )
    parser.add_argument("--algo", default="rcql", choices=list(ALGOS), help="algorithm (default: rcql)")
    parser.add_argument(
        "--dataset",
        default=None,
        help=f"Minari dataset id, e.g. mujoco/hopper/medium-v0 (default: the shipped {DEFAULT_DATASET_ID})",
    )
    parser.add_argument("--env", default=None, help="evaluation env id (default: the dataset's env)")
    parser.add_argument(
        "-n", "--n-timesteps", type=int, default=-1, help="gradient steps (default: from config)"
    )
    parser.add_argument("--seed", type=int, default=0, help="random seed (default: 0; -1: random)")
    parser.add_argument("-f", "--log-folder", default="logs", help="log folder (default: logs)")
    parser.add_argument(
        "-conf", "--conf-file", default=None, help="hyperparameter YAML (default: zoo_configs/<algo>.yml)"
    )
    parser.add_argument(
        "-params",
        "--hyperparams",
        nargs="+",
        default=None,
        metavar="KEY:VALUE",
        help='override hyperparameters, e.g. -params cql_alpha:10 policy_kwargs:"dict(net_arch=[64, 64])"',
    )
    parser.add_argument(
        "--eval-freq", type=int, default=5000, help="evaluate every N gradient steps (<= 0: never)"
    )
    parser.add_argument("--eval-episodes", type=int, default=10, help="episodes per evaluation (default: 10)")
    parser.add_argument(
        "--save-freq", type=int, default=-1, help="checkpoint every N gradient steps (<= 0: never)"
    )
    parser.add_argument(
        "--checkpoint-dir",
        default=None,
        help="write resumable checkpoints here; rerunning with the same folder resumes the stopped run",
    )
    parser.add_argument(
        "--checkpoint-freq", type=int, default=10_000, help="gradient steps between resumable checkpoints"
    )
    parser.add_argument("-tb", "--tensorboard-log", default=None, help="TensorBoard log folder")
    parser.add_argument("--device", default="auto", help="torch device: auto, cpu, cuda (default: auto)")
    parser.add_argument("-P", "--progress", action="store_true", help="show a progress bar")
    parser.add_argument("-i", "--trained-agent", default=None, help="model .zip to continue training from")
    parser.add_argument(
        "--log-interval", type=int, default=1000, help="log training stats every N gradient steps"
    )
    parser.add_argument(
        "--num-threads", type=int, default=-1, help="torch CPU threads (default: -1, torch's choice)"
    )
    parser.add_argument("--verbose", type=int, default=1, help="0: quiet, 1: info (default: 1)")
    parser.add_argument(
        "--finetune-steps",
        type=int,
        default=-1,
        help="then fine-tune online for N env steps (RCQL.finetune with the config's finetune: block; "
        "default: its n_timesteps, else none); written to <run>/finetune/",
    )
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``rcql-train`` / ``python -m rcql_sb3.train``."""
    parser = build_parser()

    def run(args: argparse.Namespace) -> int:
        run_training(
            algo=args.algo,
            dataset=args.dataset,
            n_timesteps=args.n_timesteps,
            seed=None if args.seed < 0 else args.seed,
            log_folder=args.log_folder,
            hyperparams=parse_params(args.hyperparams),
            env=args.env,
            conf_file=args.conf_file,
            eval_freq=args.eval_freq,
            eval_episodes=args.eval_episodes,
            save_freq=args.save_freq,
            tensorboard_log=args.tensorboard_log,
            device=args.device,
            progress=args.progress,
            trained_agent=args.trained_agent,
            log_interval=args.log_interval,
            num_threads=args.num_threads,
            verbose=args.verbose,
            cli_args=vars(args),
            checkpoint_dir=args.checkpoint_dir,
            checkpoint_freq=args.checkpoint_freq,
            finetune_steps=args.finetune_steps,
        )
        return 0

    return run_cli(parser, run, argv)


if __name__ == "__main__":
    sys.exit(main())
