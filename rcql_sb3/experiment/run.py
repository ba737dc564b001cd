"""One offline run, rl-zoo style, in parts: checks and dataset, model, callbacks, run folder, results.

:func:`run_training` puts them together (the code of ``rcql-train``, callable in-process by the sweeps and
the benchmarks). The parts: :func:`check_run_flags`, :func:`open_dataset` (the one time a run opens
its Minari dataset: the envs and the transitions come from that object), :func:`make_env`,
:func:`rcql_sb3.experiment.config.resolve_run`, :func:`find_resume`, :func:`build_model`,
:func:`rcql_sb3.experiment.folder.make_run_folder`, :func:`make_callbacks`.
"""

from __future__ import annotations

import dataclasses
import difflib
import os
import secrets
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym

from rcql_sb3.experiment.algos import ALGOS, check_algo, constructor_defaults, detect_algo, get_algo_class
from rcql_sb3.experiment.callbacks import (
    check_tensorboard,
    evaluation_summary,
    make_eval_callback,
    make_logger,
)
from rcql_sb3.experiment.config import RunSpec, eval_policy_kwargs, policy_kwargs_text, resolve_run
from rcql_sb3.experiment.errors import TrainingInterrupted, UserError
from rcql_sb3.experiment.finetune import run_finetune
from rcql_sb3.experiment.folder import (
    make_run_folder,
    marks_failure,
    run_failure,
    run_interruption,
    write_run_config,
)
from rcql_sb3.experiment.records import git_commit, json_values

if TYPE_CHECKING:
    import minari

    from rcql_sb3.checkpoint import TrainingCheckpoint


def check_device(device: str) -> None:
    """Fail in one line for a torch device that does not exist here (torch would fail mid-setup)."""
    from rcql_sb3.params import HyperparameterError
    from rcql_sb3.params import check_device as check_device_name

    try:
        check_device_name(device)  # the constructor's check
    except HyperparameterError as e:
        raise UserError(f"--device {device}: not a torch device (use auto, cpu, cuda or cuda:N)") from e
    if device == "auto":
        return  # torch is imported once the run is set up, past the checks of every other flag
    import torch as th

    if th.device(device).type == "cuda" and not th.cuda.is_available():
        raise UserError(f"--device {device}: this torch has no CUDA device available (use --device cpu)")


def check_run_flags(
    algo: str, eval_freq: int, eval_episodes: int, device: str, trained_agent: str | Path | None
) -> None:
    """Fail in one line for flags that cannot work, before anything is opened or built."""
    check_algo(algo)
    if eval_freq > 0 and eval_episodes < 1:
        raise UserError(
            f"--eval-episodes must be >= 1 when evaluating (--eval-freq {eval_freq}), got {eval_episodes}"
        )
    check_device(device)
    if trained_agent is None:
        return
    if not (str(trained_agent).endswith(".zip") and os.path.isfile(trained_agent)):
        raise UserError(f"--trained-agent {trained_agent} is not a saved model .zip")
    class_name = ALGOS[algo][0]
    if detect_algo(trained_agent) != class_name:
        raise UserError(
            f"--trained-agent {trained_agent} was saved by {detect_algo(trained_agent)}, not {class_name}: "
            "pass the --algo it was trained with"
        )


def check_ref_scores(ref_min_score: float | None, ref_max_score: float | None) -> None:
    """Fail in one line for reference scores that cannot give a normalized score."""
    if (ref_min_score is None) != (ref_max_score is None):
        given, missing = (
            ("--ref-min-score", "--ref-max-score")
            if ref_max_score is None
            else ("--ref-max-score", "--ref-min-score")
        )
        raise UserError(f"{given} needs {missing} too: a normalized score takes both reference returns")
    if ref_min_score is not None and ref_min_score == ref_max_score:
        raise UserError(
            f"--ref-min-score and --ref-max-score are both {ref_min_score}: they must differ (the "
            "normalized score divides by their difference)"
        )


def open_dataset(dataset_id: str) -> minari.MinariDataset:
    """
    Open a run's Minari dataset (its metadata; the data file is read when the model is built), with
    what to do when it is missing or damaged. A dataset shipped with the package is copied into the
    Minari root on first use.

    :param dataset_id: Minari id
    :return: the open dataset, from which the run makes its envs and reads its transitions
    """
    from rcql_sb3.data import dataset_path, is_local, minari_root, open_minari
    from rcql_sb3.data.minari_io import DATASET_ID_FORM, is_dataset_id, local_dataset_ids
    from rcql_sb3.datasets import ensure_dataset

    if not is_dataset_id(dataset_id):
        raise UserError(f"dataset {dataset_id!r} is not a Minari dataset id: {DATASET_ID_FORM}")
    ensure_dataset(dataset_id)
    if not is_local(dataset_id):
        close = difflib.get_close_matches(dataset_id, local_dataset_ids(), n=3)
        near = f" (did you mean {' or '.join(close)}?)" if close else ""
        raise UserError(
            f"dataset {dataset_id} not found in {minari_root()}{near}: download it with "
            f"`minari download {dataset_id}`, or set MINARI_DATASETS_PATH to the folder that holds it"
        )
    try:
        return open_minari(dataset_id)
    except (ValueError, OSError, KeyError) as e:  # JSONDecodeError is a ValueError
        raise UserError(
            f"dataset {dataset_id} in {dataset_path(dataset_id)} cannot be opened, it looks incomplete or "
            f"corrupt ({' '.join(str(e).split())}): delete the folder and fetch it again with "
            f"`minari download {dataset_id}` (a dataset shipped with rcql-sb3 is copied in again on its "
            "next use)"
        ) from e


def make_env(dataset: minari.MinariDataset, env_id: str | None = None) -> gym.Env:
    """:return: the dataset's env (from its Minari metadata), or ``env_id``'s when given."""
    if env_id is not None:
        try:
            return gym.make(env_id)
        except gym.error.Error as e:
            raise UserError(f"unknown env '{env_id}': {e}") from e
    return dataset.recover_environment()


def check_default_dataset_fits(dataset_id: str, env_id: str) -> None:
    """
    Refuse ``--env`` without ``--dataset`` where the default dataset does not fit the env, reading the
    package's own copy: nothing is copied into the Minari root for a run that is refused.

    :param dataset_id: the default dataset's id (shipped with the package)
    :param env_id: the ``--env`` given
    :raises UserError: when the env's observation or action shape differs from the dataset's
    """
    from rcql_sb3.data import open_minari
    from rcql_sb3.datasets import shipped_dataset_path

    shipped = shipped_dataset_path(dataset_id)
    data = open_minari(shipped if shipped is not None else dataset_id)
    probe = make_env(data, env_id)
    try:
        fits = (
            probe.observation_space.shape == data.observation_space.shape
            and probe.action_space.shape == data.action_space.shape
        )
    finally:
        probe.close()
    if not fits:
        raise UserError(
            f"--env {env_id} without --dataset: the default dataset {dataset_id} is "
            f"{getattr(data.env_spec, 'id', 'another env')}'s and does not fit {env_id}; pass --dataset "
            f"with a dataset of {env_id} (a Minari id)"
        )


def find_resume(
    checkpoint_dir: str | Path | None,
    checkpoint_freq: int,
    n_timesteps: int,
    trained_agent: str | Path | None,
) -> TrainingCheckpoint | None:
    """
    :return: the checkpoint in ``checkpoint_dir`` that this run resumes, or None (a new run); fails
        in one line for a checkpoint that cannot be resumed
    """
    from rcql_sb3.checkpoint import latest_checkpoint

    resume = latest_checkpoint(checkpoint_dir) if checkpoint_dir is not None else None
    if resume is not None and trained_agent is not None:
        raise UserError(
            f"{checkpoint_dir} holds a checkpoint to resume: drop --trained-agent, or the checkpoint"
        )
    # a checkpoint at the run's last step is resumed too: a stop between it and the saved model or
    # the caller's record would otherwise leave a run that can be neither resumed nor finished
    if resume is not None and resume.step > n_timesteps:
        raise UserError(
            f"the checkpoint in {checkpoint_dir} is at step {resume.step}, past the end of this "
            f"{n_timesteps}-step run: nothing to resume (delete the folder to train again)"
        )
    if checkpoint_dir is not None and checkpoint_freq < 1:
        raise UserError(f"--checkpoint-freq must be >= 1, got {checkpoint_freq}")
    return resume


#: what a resumed run may set otherwise than its checkpoint: the compiled step makes the same updates
#: (tests/test_compile.py), a longer run continues the same one, the fine-tuning phase comes after
RESUME_MAY_CHANGE = frozenset({"compile", "n_timesteps", "finetune"})


def pretraining(model: Any) -> str:
    """:return: what the header says of the behavior pre-training that a first ``learn`` runs first
    (``-n`` counts only the steps after it)."""
    steps = getattr(model, "behavior_pretrain_steps", 0)
    if not steps or not getattr(model, "needs_pretraining", False):
        return ""
    return f" after {steps} steps of behavior pre-training (behavior_pretrain_steps)"


#: constructor arguments the run sets itself (its dataset, seed, device, logging), not hyperparameters
RUN_ARGS = frozenset({"dataset", "seed", "device", "verbose", "tensorboard_log"})


def resolved_hyperparams(spec: RunSpec) -> dict[str, Any]:
    """
    Every constructor argument the run's model gets: the config entry's values over the class's
    defaults (the entry names only what it sets), as JSON keeps them (non-JSON values by their text).
    """
    defaults = constructor_defaults(spec.class_name)
    values = {k: v for k, v in defaults.items() if not k.startswith("_") and k not in RUN_ARGS}
    return json_values({**values, **spec.algo_kwargs, "policy": spec.policy})


def check_resume_matches(resume: TrainingCheckpoint, spec: RunSpec) -> None:
    """
    Refuse to resume a checkpoint under other hyperparameters than it was trained with (a config
    entry edited, or rewritten by a study, while the run was stopped): the run would silently be two.
    Checkpoints written before the meta kept the hyperparameters are not checked, nor the keys of
    :data:`RESUME_MAY_CHANGE`.
    """
    saved = resume.meta.get("hyperparams")
    if saved is None:
        return
    now = json_values(spec.hyperparams)
    changed = sorted(
        k
        for k in (set(saved) | set(now)) - RESUME_MAY_CHANGE
        if saved.get(k, "<unset>") != now.get(k, "<unset>")
    )
    if changed:
        diffs = ", ".join(f"{k}: {saved.get(k, '<unset>')!r} -> {now.get(k, '<unset>')!r}" for k in changed)
        raise UserError(
            f"the checkpoint in {resume.path.parent} was trained with other hyperparameters than this "
            f"run resolves to ({diffs}): restore the config entry, or delete the folder to train again"
        )


def build_model(
    spec: RunSpec,
    env: gym.Env,
    dataset: Any,
    device: str = "auto",
    trained_agent: str | Path | None = None,
    resume: TrainingCheckpoint | None = None,
) -> Any:
    """
    The run's model: new, continued from ``trained_agent``, or loaded from the checkpoint it resumes.

    :param spec: the run
    :param env: its env (spaces, evaluation)
    :param dataset: its dataset (the open ``MinariDataset``, or any form the algorithms accept)
    :param device: torch device
    :param trained_agent: model zip to continue from
    :param resume: checkpoint to resume
    :return: the model, with its dataset loaded
    """
    from rcql_sb3.data import DatasetError

    algo_class = get_algo_class(spec.class_name)
    kwargs = dict(spec.algo_kwargs)
    try:
        if trained_agent is not None or resume is not None:
            # as rl-zoo: the saved network architecture wins over the config's policy_kwargs
            kwargs.pop("policy_kwargs", None)
            path = trained_agent if resume is None else resume.model_path
            # the run's seed, not the zip's (as rl-zoo): -i model.zip --seed 1 and --seed 2 differ
            return algo_class.load(path, env=env, dataset=dataset, device=device, seed=spec.seed, **kwargs)
        return algo_class(spec.policy, env, dataset=dataset, seed=spec.seed, device=device, **kwargs)
    except TypeError as e:
        # a name the table knows but this version of the class does not take: name it, no traceback
        raise UserError(f"bad hyperparameter for {spec.algo}: {e}") from e
    except DatasetError as e:  # e.g. --env with other spaces than the dataset's
        raise UserError(f"dataset {spec.dataset}: {e}") from e
    except ValueError as e:
        if trained_agent is not None and "spaces do not match" in str(e):  # SB3's check_for_correct_spaces
            raise UserError(
                f"--trained-agent {trained_agent} was trained in other spaces than {spec.env_id}'s ({e}): "
                "continue it on a dataset of the env it was trained in"
            ) from e
        raise


def keep_loaded_network(spec: RunSpec, model: Any, trained_agent: str | Path, verbose: int) -> RunSpec:
    """
    The run as ``config.yml`` records it when it continues ``-i`` model.zip: with the ``policy_kwargs``
    of the network the model has, which the zip decides (as in rl-zoo), not the config's; a note says
    so when the config asked for another.

    :param spec: the run as resolved from the config
    :param model: the loaded model
    :param trained_agent: the ``-i`` zip
    :param verbose: 1 prints the note
    :return: the run with the model's ``policy_kwargs``
    """
    loaded = policy_kwargs_text(model)
    asked = spec.hyperparams.get("policy_kwargs")
    try:
        same = asked is None or eval_policy_kwargs(asked) == eval_policy_kwargs(loaded)
    except UserError:  # a value the text cannot spell so that it reads back (an optimizer class)
        same = False
    if not same and verbose >= 1:
        print(
            f"note: -i {trained_agent} keeps its own network, policy_kwargs {loaded}; the config's "
            f"policy_kwargs {asked} are not used (config.yml records the model's)"
        )
    return dataclasses.replace(spec, hyperparams={**spec.hyperparams, "policy_kwargs": loaded})


def tensorboard_name(task: str, algo: str, run_path: Path) -> str:
    """
    A run's TensorBoard folder under ``-tb``, named as rl-zoo names it (``<tb>/<env>/<ALGO>_<N>``):
    ``<task>/<ALGO>_<N>``, N the run folder's number. Runs are numbered within their algorithm's
    folder, so the algorithm must be in the name: RCQL's and CQL's first runs of a dataset are both
    ``_1``. A run's fine-tuning phase writes beside it, ``<ALGO>_<N>_finetune``.

    :param task: the dataset's task name (``bench-hopper-medium-v0``)
    :param algo: ``rcql``, ``cql`` or ``bc``
    :param run_path: the run folder, ``<log folder>/<algo>/<task>_<N>``
    """
    return f"{task}/{algo.upper()}_{run_path.name.rsplit('_', 1)[1]}"


def stretches(resume: TrainingCheckpoint | None) -> list[dict[str, Any]]:
    """
    The stretches of a run, as its checkpoints keep them: for each, the step it started from and the
    commit of the code that ran it (a long run resumed by later sessions may span several commits).
    """
    earlier = list(resume.meta.get("stretches", [])) if resume is not None else []
    if resume is not None and not earlier:  # a checkpoint from before stretches were kept
        earlier = [{"from_step": 0, "commit": None}]
    return [*earlier, {"from_step": resume.step if resume is not None else 0, "commit": git_commit()}]


def make_callbacks(
    spec: RunSpec,
    run_path: Path,
    make_eval_env: Callable[[], Any],
    eval_freq: int = 5000,
    eval_episodes: int = 10,
    save_freq: int = -1,
    checkpoint_dir: str | Path | None = None,
    checkpoint_freq: int = 10_000,
    resume: TrainingCheckpoint | None = None,
    callbacks: Sequence[Any] = (),
    callback_after_eval: Any = None,
    verbose: int = 1,
    run_stretches: list[dict[str, Any]] | None = None,
    trained_agent: str | Path | None = None,
) -> tuple[list[Any], Any]:
    """
    The run's callbacks, in order: the caller's, the evaluation, SB3's checkpoints, the resumable
    checkpoints (after the evaluation, so that a checkpoint holds its step's evaluation).

    :param run_stretches: the run's :func:`stretches` for the checkpoints' meta (default: derived here)
    :param trained_agent: the ``-i`` zip the run continued, kept in the checkpoints' meta: a resumed run
        records that zip's network, not the config's (:func:`keep_loaded_network`)
    :return: (the callbacks, the evaluation callback or None)
    """
    from stable_baselines3.common.callbacks import CheckpointCallback

    from rcql_sb3.checkpoint import TrainingCheckpointCallback

    callback_list = list(callbacks)
    eval_callback = None
    if eval_freq > 0:
        eval_callback = make_eval_callback(
            make_eval_env, run_path, eval_freq, eval_episodes, spec.seed, verbose, callback_after_eval
        )
        callback_list.append(eval_callback)
    if save_freq > 0:
        saves = CheckpointCallback(save_freq, str(run_path), name_prefix="rl_model", verbose=verbose)
        # it counts its own calls, one per gradient step: a resumed run's count goes on from its step, so
        # that rl_model_<N>_steps.zip stays at multiples of save_freq after a resume at any step
        saves.n_calls = resume.step if resume is not None else 0
        callback_list.append(saves)
    if checkpoint_dir is not None:
        meta = checkpoint_meta(spec, run_path, stretches(resume) if run_stretches is None else run_stretches)
        if trained_agent is not None:
            meta["trained_agent"] = str(trained_agent)
        prior = resume.meta.get("train_time_s", 0.0) if resume is not None else 0.0
        callback_list.append(
            TrainingCheckpointCallback(checkpoint_dir, checkpoint_freq, eval_callback, meta, prior, verbose)
        )
    return callback_list, eval_callback


def checkpoint_meta(spec: RunSpec, run_path: Path, run_stretches: list[dict[str, Any]]) -> dict[str, Any]:
    """What each resumable checkpoint of a run keeps in its ``meta.json``, offline and fine-tuning alike."""
    return {
        "run_name": run_path.name,
        "algo": spec.algo,
        "dataset": spec.dataset,
        "seed": spec.seed,
        "n_timesteps": spec.n_timesteps,
        "hyperparams": json_values(spec.hyperparams),
        "stretches": run_stretches,
    }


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
    callback_after_eval: Any = None,
    save_replay_buffer: bool = False,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
) -> dict[str, Any]:
    """
    Train one model and write an rl-zoo-style run folder; callable in-process (benchmarks, sweeps).

    :param algo: ``rcql``, ``cql`` (RCQL with relaxation and optimality weighting off) or ``bc``
    :param dataset: Minari dataset id (default: the dataset shipped with the package)
    :param n_timesteps: gradient steps (default: the config's ``n_timesteps``)
    :param seed: random seed (None: one is drawn, recorded in the run's config and result; a resumed run
        keeps its checkpoint's)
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
    :param callbacks: further SB3 callbacks
    :param verbose: 0 silent, 1 info
    :param cli_args: the command-line arguments, saved as ``args.yml``
    :param checkpoint_dir: write a resumable checkpoint (:mod:`rcql_sb3.checkpoint`) here every
        ``checkpoint_freq`` gradient steps; when it already holds one, resume that run instead (same
        run folder, evaluations and log continued, same result as a run that was never stopped)
    :param checkpoint_freq: gradient steps between resumable checkpoints
    :param finetune_steps: env steps of online fine-tuning after the offline training (None or < 0: the
        config's ``finetune: n_timesteps``, else none); eval/save frequencies count env steps there
    :param callback_after_eval: an SB3 callback the evaluation calls after each evaluation (its
        ``parent`` is the :class:`rcql_sb3.evaluation.NormalizedEvalCallback`), e.g. a search's reporter
    :param save_replay_buffer: write the fine-tuning's online buffer as ``<run>/finetune/replay_buffer.pkl``
        (and with its ``save_freq`` checkpoints); needs fine-tuning (offline, the buffer is the dataset)
    :param ref_min_score: return of a random policy, for the normalized scores (both or neither; default:
        the dataset's metadata). They replace the dataset's in ``model.dataset_info``, so the saved
        model keeps them for ``rcql-evaluate``
    :param ref_max_score: return of an expert policy, for the normalized scores
    :return: ``algo``, ``dataset``, ``env_id``, ``seed``, ``run_path``, ``model_path``,
        ``best_model_path`` (or None), ``evaluations_path`` (or None), ``config_path``, ``hyperparams``
        (the config entry with the overrides), ``resolved_hyperparams`` (:func:`resolved_hyperparams`),
        ``n_timesteps``, ``train_time_s`` (every stretch of ``learn``: evaluations and the behavior
        pre-training included), ``steps_per_second`` (``n_timesteps / train_time_s``), ``pretrain_time_s``
        (the part of this call's time before its first gradient step: the behavior pre-training; about
        0 without one, as in a resumed run), ``ref_min_score``, ``ref_max_score``,
        ``last_mean_return``, ``last_normalized_score``, ``best_mean_return``, ``best_normalized_score``
        (the evaluation values are None without evaluation or reference scores), ``resumed_from``
        (the checkpoint's step, or None), ``stretches`` (with ``checkpoint_dir``: each stretch's first
        step and commit, see :func:`stretches`; else None), and ``finetune``: None, or the
        fine-tuning phase's results (:func:`rcql_sb3.experiment.finetune.run_finetune`)
    """
    from rcql_sb3.datasets import DEFAULT_DATASET_ID

    check_run_flags(algo, eval_freq, eval_episodes, device, trained_agent)
    check_ref_scores(ref_min_score, ref_max_score)
    check_tensorboard(tensorboard_log)
    if num_threads > 0:
        import torch as th

        th.set_num_threads(num_threads)
    defaulted = dataset is None
    dataset = dataset or DEFAULT_DATASET_ID
    if defaulted and env is not None:
        check_default_dataset_fits(dataset, env)
    data = open_dataset(dataset)
    train_env = make_env(data, env)
    env_id = train_env.spec.id if train_env.spec is not None else env
    if not isinstance(train_env.action_space, gym.spaces.Box):
        raise UserError(
            f"{ALGOS[algo][0].upper()} needs a continuous (Box) action space; "
            f"{env_id or 'the env'} has {train_env.action_space}"
        )
    spec = resolve_run(algo, dataset, env_id, seed, conf_file, hyperparams, n_timesteps, finetune_steps)
    if save_replay_buffer and spec.finetune_steps <= 0:
        raise UserError(
            "--save-replay-buffer saves the online buffer of a fine-tuning, and this run does not fine-tune "
            "(offline, the buffer is the dataset itself): add --finetune-steps N, or n_timesteps to the "
            "config entry's finetune: block"
        )
    if spec.config_key == "default" and verbose >= 1:
        print(
            f"note: {conf_file or f'zoo_configs/{algo}.yml'} has no entry for {dataset} or {env_id}: "
            "its 'default' entry is used"
        )
    fixed = ALGOS[algo][1]
    unlike = {k: spec.algo_kwargs[k] for k in fixed if spec.algo_kwargs.get(k) != fixed[k]}
    if unlike and verbose >= 1:  # the entry and -params win, but the folder and records say algo
        print(
            f"note: the config or -params set {', '.join(f'{k}={v!r}' for k, v in unlike.items())}, which "
            f"--algo {algo} fixes at {', '.join(f'{k}={fixed[k]!r}' for k in unlike)}: the run trains "
            f"with the former and is filed as {algo}"
        )
    resume = find_resume(checkpoint_dir, checkpoint_freq, spec.n_timesteps, trained_agent)
    if seed is None:
        # drawn here, as rl_zoo3 draws it, so that the run records the seed it used; a resumed run
        # keeps its own
        kept = resume.meta.get("seed") if resume is not None else None
        seed = kept if kept is not None else secrets.randbelow(2**32 - 1)
        spec = dataclasses.replace(spec, seed=seed)
        if cli_args is not None:
            cli_args = {**cli_args, "seed": seed}
    if resume is not None:
        check_resume_matches(resume, spec)
    model = build_model(spec, train_env, data, device, trained_agent, resume)
    if ref_min_score is not None:
        model.dataset_info = dataclasses.replace(
            model.dataset_info, ref_min_score=ref_min_score, ref_max_score=ref_max_score
        )
    # config.yml says which network the run trains: a run continued with -i keeps the zip's, also when
    # resumed (without -i; its checkpoints say which zip). The checkpoints keep the config's spec,
    # which a resumed run is checked against
    continued = trained_agent if resume is None else resume.meta.get("trained_agent")
    quiet = 0 if resume is not None else verbose  # said when the run began
    recorded = spec if continued is None else keep_loaded_network(spec, model, continued, quiet)
    resumed_name = resume.meta["run_name"] if resume is not None else None
    # a fine-tuning stopped by Ctrl-C or the stop signal saved its model too: its run folder says it
    # stopped (read before make_run_folder clears the marks of a resumed run)
    resumed_path = Path(log_folder) / spec.algo / resumed_name if resumed_name is not None else None
    stopped = resumed_path is not None and (
        run_interruption(resumed_path) is not None or run_failure(resumed_path) is not None
    )
    run_path = make_run_folder(log_folder, spec, resumed_name)
    finished = run_path / "finetune" / f"{spec.task}.zip"
    if resume is not None and spec.finetune_steps > 0 and finished.is_file() and not stopped:
        raise UserError(
            f"{run_path} is finished, its fine-tuning too ({finished}): nothing to resume (delete "
            f"{checkpoint_dir} to train again)"
        )
    # from here on a failure leaves the folder marked FAILED (rcql-evaluate and rcql-plot skip it), an
    # interruption saves the model so far and marks it INTERRUPTED (they take it)
    with marks_failure(run_path):
        config_path = write_run_config(run_path, recorded, cli_args)
        if verbose >= 1:
            before = pretraining(model) if resume is None else ""
            print(
                f"{algo} on {dataset} ({env_id}), {spec.n_timesteps} gradient steps{before}, "
                f"seed {spec.seed}, config '{spec.config_key}': {run_path}"
            )
        tb_name = tensorboard_name(spec.task, algo, run_path)
        model.set_logger(make_logger(run_path, tensorboard_log, tb_name, verbose))

        def make_eval_env() -> gym.Env:
            from stable_baselines3.common.monitor import Monitor

            return Monitor(make_env(data, env))

        # each stretch's commit: asked of git once per run (the checkpoints' meta and the result)
        run_stretches = stretches(resume) if checkpoint_dir is not None else None
        callback_list, eval_callback = make_callbacks(
            spec, run_path, make_eval_env, eval_freq, eval_episodes, save_freq, checkpoint_dir,
            checkpoint_freq, resume, callbacks, callback_after_eval, verbose, run_stretches, continued,
        )  # fmt: skip
        if resume is not None:
            resume.restore(model, eval_callback)
            if verbose >= 1:
                print(f"Resuming from the checkpoint at step {resume.step}: {resume.path}")

        start = time.perf_counter()
        steps_left = spec.n_timesteps - (resume.step if resume is not None else 0)
        if steps_left == 0 and verbose >= 1:  # stopped after its last checkpoint: save and report
            print(f"The checkpoint is at the run's last step ({resume.step}): finishing it without training")
        # learn() also for no step left: what it does around the steps (the env's reset, the callbacks'
        # start and end, the last log dump) is what a fine-tuning that follows starts from
        model_path = run_path / f"{spec.task}.zip"
        try:
            try:
                model.learn(
                    steps_left,
                    callback=callback_list,
                    log_interval=log_interval,
                    reset_num_timesteps=trained_agent is None and resume is None,
                    progress_bar=progress,
                )
            finally:  # SB3 ends its callbacks only when learn ends normally: the stop signal is free again
                if checkpoint_dir is not None:
                    from rcql_sb3.stop_signal import StopRequests

                    StopRequests.end_training()
        except KeyboardInterrupt as e:
            # as rl_zoo3: Ctrl-C keeps the model trained so far (the run folder says it was interrupted)
            from rcql_sb3.checkpoint import CheckpointStop, latest_checkpoint

            if getattr(model, "needs_pretraining", False):
                # stopped inside the behavior pre-training, before any gradient step: a new run's actor and
                # critics are untrained and -i would pre-train again, so nothing is worth keeping (FAILED)
                raise KeyboardInterrupt(
                    "interrupted during the behavior pre-training, before the first gradient step: no "
                    "model was saved; rerun the same command to start the run again"
                ) from e
            model.save(model_path)
            last = latest_checkpoint(checkpoint_dir, check=False) if checkpoint_dir is not None else None
            if isinstance(e, CheckpointStop):  # its checkpoint is of this very step
                go_on = "its checkpoint is of this step: rerun the same command to resume from it"
            elif checkpoint_dir is None:
                go_on = f"continue it with -i {model_path}"
            elif last is not None:
                go_on = f"rerun the same command to resume from its last checkpoint, at step {last.step}"
            else:
                go_on = (
                    f"no checkpoint yet, the first is at step {checkpoint_freq}: rerunning starts it again"
                )
            raise TrainingInterrupted(
                f"interrupted at gradient step {model.num_timesteps} of {spec.n_timesteps}; the model so far "
                f"is {model_path} ({go_on})"
            ) from e
        # a resumed run counts the time of its earlier stretches too (up to their last checkpoint)
        train_time = time.perf_counter() - start + (resume.meta.get("train_time_s", 0.0) if resume else 0.0)
        pretrain_time = model.pretrain_time_s  # this call's, inside train_time
        model.save(model_path)

        result: dict[str, Any] = {
            "algo": algo,
            "dataset": dataset,
            "env_id": env_id,
            "seed": seed,
            "run_path": str(run_path),
            "model_path": str(model_path),
            "config_path": str(config_path),
            "hyperparams": recorded.hyperparams,
            "resolved_hyperparams": resolved_hyperparams(spec),
            "n_timesteps": spec.n_timesteps,
            "train_time_s": train_time,
            "steps_per_second": spec.n_timesteps / train_time if train_time > 0 else float("nan"),
            "pretrain_time_s": pretrain_time,
            "resumed_from": resume.step if resume is not None else None,
            "stretches": run_stretches,
            "ref_min_score": model.dataset_info.ref_min_score,
            "ref_max_score": model.dataset_info.ref_max_score,
        }
        result.update(evaluation_summary(eval_callback, run_path))
        if verbose >= 1:
            # a resumed run reports its whole training (its time is that of every stretch)
            this_call = (
                ""
                if resume is None
                else f"; {steps_left} of them now, from the checkpoint at step {resume.step}"
            )
            # the pre-training's minutes are named: on a short run they are much of the time
            included = "evaluations" + (
                f" and {pretrain_time:.0f} s of pre-training before the first step"
                if pretrain_time >= 0.5
                else ""
            )
            print(
                f"Trained {spec.n_timesteps} gradient steps in {train_time:.0f} s "
                f"({result['steps_per_second']:.1f} steps/s, {included} included{this_call}). "
                f"Saved model to {model_path}"
            )
            if result["evaluations_path"]:
                print(f"Evaluations: {result['evaluations_path']}, best model: {result['best_model_path']}")
        result["finetune"] = None
        if spec.finetune_steps > 0:
            from rcql_sb3.checkpoint import CheckpointStop, latest_checkpoint

            finetune_path = run_path / "finetune"
            online_dir = Path(checkpoint_dir) / "finetune" if checkpoint_dir is not None else None
            online = latest_checkpoint(online_dir) if online_dir is not None and resume is not None else None
            if online is not None and online.step > spec.finetune_steps:
                raise UserError(
                    f"the fine-tuning checkpoint {online.path} is at env step {online.step}, past this run's "
                    f"{spec.finetune_steps}: ask for at least {online.step} (--finetune-steps), or delete "
                    f"{online_dir} to fine-tune again from the offline model"
                )
            if online is not None:
                # the stopped fine-tuning goes on from its checkpoint, in its own folder
                offline_model = model
                model = build_model(spec, train_env, offline_model.offline_buffer, device, None, online)
                model.dataset_info = offline_model.dataset_info  # with the run's reference scores
                if verbose >= 1:
                    print(f"Resuming the fine-tuning from env step {online.step}: {online.path}")
            elif resume is not None and finetune_path.exists():
                # a fine-tuning stopped before its first checkpoint (or run without them) starts again
                # from the offline model; what the stopped one wrote is kept beside it
                n = 1
                while finetune_path.with_name(f"finetune.stopped-{n}").exists():
                    n += 1
                finetune_path.rename(finetune_path.with_name(f"finetune.stopped-{n}"))
                if verbose >= 1:
                    print(f"Fine-tuning again from the offline model; the stopped one: finetune.stopped-{n}")
            try:
                result["finetune"] = run_finetune(
                    model,
                    spec.finetune_steps,
                    spec.finetune_kwargs,
                    finetune_path,
                    spec.task,
                    make_eval_env=make_eval_env,
                    make_logger=lambda path: make_logger(
                        path, tensorboard_log, f"{tb_name}_finetune", verbose
                    ),
                    seed=seed,
                    eval_freq=eval_freq,
                    eval_episodes=eval_episodes,
                    save_freq=save_freq,
                    progress=progress,
                    verbose=verbose,
                    save_replay_buffer=save_replay_buffer,
                    checkpoint_dir=online_dir,
                    checkpoint_freq=checkpoint_freq,
                    resume=online,
                    meta=(
                        {
                            **checkpoint_meta(spec, run_path, run_stretches),
                            "finetune_steps": spec.finetune_steps,
                        }
                        if online_dir is not None
                        else None
                    ),
                )
            except KeyboardInterrupt as e:
                # the offline model is complete, and so is each checkpoint of the fine-tuning
                last = latest_checkpoint(online_dir, check=False) if online_dir is not None else None
                if isinstance(e, CheckpointStop):
                    go_on = "its checkpoint is of this env step: rerunning the same command resumes from it"
                elif last is not None:
                    go_on = f"rerunning the same command resumes the fine-tuning from env step {last.step}"
                elif checkpoint_dir is not None:
                    go_on = (
                        "no fine-tuning checkpoint yet: rerunning the same command fine-tunes again from it"
                    )
                else:
                    go_on = (
                        f"fine-tune it again with RCQL.load({str(model_path)!r}, dataset=...).finetune(...)"
                    )
                raise TrainingInterrupted(
                    f"interrupted while fine-tuning, at env step {model.num_timesteps} of "
                    f"{spec.finetune_steps}: the model so far is {finetune_path / f'{spec.task}.zip'}; the "
                    f"offline model {model_path} is complete ({go_on})"
                ) from e
        train_env.close()
        return result
