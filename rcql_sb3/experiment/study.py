"""``--optimize`` studies: :class:`StudySettings` (what every process needs to join a study), the
multi-seed objective on plain Optuna storage (heartbeat retries that keep a trial's finished seeds),
and :func:`run_optimize`, which runs a study this way or as a Ray Tune search
(:mod:`~rcql_sb3.experiment.tune_search`) and prints the best trial as a ``zoo_configs`` entry."""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from rcql_sb3.experiment.algos import ALGOS, get_algo_class
from rcql_sb3.experiment.config import resolve_hyperparams, task_name
from rcql_sb3.experiment.errors import USER_ERRORS, UserError
from rcql_sb3.experiment.grid import Grid, run_grid_cell
from rcql_sb3.experiment.process import process_token
from rcql_sb3.experiment.records import git_commit, jsonable, machine_info, write_record
from rcql_sb3.experiment.runner import RayRun, import_ray, install_shipped_datasets, run_on_ray
from rcql_sb3.experiment.search import (
    MAX_RETRY,
    SEARCH_SPACES,
    WORKER_ATTR,
    best_params_block,
    check_search_space,
    condition_of,
    counted_trials,
    import_optuna,
    parse_search_space,
    retry_callback_class,
    retry_interrupted,
    sample_params,
    split_trials,
)

#: How often a process tries to open a study's database whose tables another process is creating.
STORAGE_ATTEMPTS = 5


def record_name(trial_number: int, seed: int) -> str:
    """:return: the file name (without ``.json``) of a trial's record of one seed."""
    return f"trial_{trial_number:03d}_s{seed}"


@dataclass
class StudySettings:
    """Everything a process (the driver or a Ray worker) needs to join a study and run trials."""

    algo: str
    dataset: str
    n_timesteps: int
    eval_freq: int
    eval_episodes: int
    fixed: dict[str, Any]
    space: dict[str, tuple[Any, ...]]
    log_folder: str
    study_name: str
    storage: str | None
    sampler: str = "tpe"
    pruner: str = "median"
    n_startup_trials: int = 5
    seed: int = 0
    env: str | None = None
    conf_file: str | None = None
    device: str = "cpu"
    verbose: int = 0
    # Several seeds per trial: the trial's value is the mean of its runs' scores (no pruning then:
    # a seed's intermediate scores say little about the mean). None: one run with ``seed``.
    seeds: list[int] | None = None
    # "final": the last evaluation's score; "last3": the mean of the last three evaluations
    score: str = "final"
    # where each run of a trial writes its benchmark record (``trial_<n>_s<seed>.json``); None: nowhere
    records_dir: str | None = None
    # with records_dir: every run of a multi-seed trial checkpoints this often into
    # ``<records_dir>/checkpoints/trial_<first attempt>_s<seed>/``, so a retried trial resumes it
    checkpoint_freq: int = 2000

    def make_storage(self) -> Any:
        """
        :return: the Optuna storage: ``storage`` with heartbeats for a database URL, so that a trial
            whose process was killed (a stopped session) is marked failed by the next process that
            joins the study and retried with the same parameters (``RetryFailedTrialCallback``).
            Processes that open a new database at the same moment race to create its tables (Optuna
            issue 1092: "table alembic_version already exists"): the loser tries again once the
            winner's tables are there, up to :data:`STORAGE_ATTEMPTS` times
        """
        optuna = import_optuna()
        if self.storage is None or "://" not in self.storage:
            return self.storage
        from sqlalchemy.exc import SQLAlchemyError

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            if hasattr(optuna.storages, "RetryHeartbeatStaleTrialCallback"):  # optuna >= 4.9
                retry = {"heartbeat_stale_trial_callback": retry_callback_class()(max_retry=MAX_RETRY)}
            else:
                retry = {"failed_trial_callback": retry_callback_class()(max_retry=MAX_RETRY)}
            for attempt in range(1, STORAGE_ATTEMPTS + 1):
                try:
                    return optuna.storages.RDBStorage(
                        self.storage, heartbeat_interval=60, grace_period=180, **retry
                    )
                except SQLAlchemyError:
                    if attempt == STORAGE_ATTEMPTS:
                        raise
                    time.sleep(0.5 * attempt)

    def make_study(self) -> Any:
        """
        :return: the study (created, or loaded from ``storage`` when it exists), its sampler seeded
            per trial with ``seed`` + the trial's number (:class:`~.samplers.TrialSeededSampler`):
            processes that join one study, at once or one after another, never repeat each other's
            proposals
        """
        optuna = import_optuna()
        from rcql_sb3.experiment.samplers import TrialSeededSampler

        if self.pruner == "median":
            # rl-zoo: no pruning before the first third of the budget (early scores say little)
            pruner = optuna.pruners.MedianPruner(
                n_startup_trials=self.n_startup_trials, n_warmup_steps=self.n_timesteps // 3
            )
        elif self.pruner == "halving":
            pruner = optuna.pruners.SuccessiveHalvingPruner(min_resource=1, reduction_factor=4)
        else:
            pruner = optuna.pruners.NopPruner()
        return optuna.create_study(
            study_name=self.study_name,
            storage=self.make_storage(),
            sampler=TrialSeededSampler(self.sampler, self.seed, self.n_startup_trials),
            pruner=pruner,
            direction="maximize",
            load_if_exists=True,
        )

    def _recorded_scores(self, number: int, params: dict[str, Any]) -> dict[str, float]:
        """
        Seed scores of trial ``number`` read from its records (a process stopped after writing a
        seed's record and before storing its score in the study leaves only the record).
        """
        if self.records_dir is None:
            return {}
        found = {}
        for seed in self.seeds:
            path = Path(self.records_dir) / f"{record_name(number, seed)}.json"
            if not path.is_file():
                continue
            record = json.loads(path.read_text())
            value = record.get(f"{self.score}_score")
            if record.get("params") == params and value is not None:
                found[str(seed)] = float(value)
        return found

    def multi_seed_objective(self, trial: Any) -> float:
        """
        One trial of several seeds: a run per seed with the sampled hyperparameters, each written as a
        benchmark record; the value is the mean of the runs' ``score``. A retried trial (its process
        was killed) reuses the seeds that its earlier attempts finished.
        """
        optuna = import_optuna()
        trial.set_user_attr(WORKER_ATTR, process_token())  # first: see search.fail_dead_trials
        hyperparams = {**self.fixed, **sample_params(trial, self.space, self.fixed)}
        scores: dict[str, float] = {}
        trials = {t.number: t for t in trial.study.get_trials(deepcopy=False)}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            history = retry_callback_class().retry_history(trials[trial.number])
        for number in history:
            scores.update(trials[number].user_attrs.get("seed_scores", {}))
            for seed, value in self._recorded_scores(number, trial.params).items():
                scores.setdefault(seed, value)
        trial.set_user_attr("seed_scores", scores)
        first_attempt = history[0] if history else trial.number
        for seed in self.seeds:
            if str(seed) in scores:
                continue
            checkpoint_dir = None
            if self.records_dir is not None:
                checkpoint_dir = Path(self.records_dir) / "checkpoints" / record_name(first_attempt, seed)
            try:
                record = run_grid_cell(
                    label=self.algo,
                    algo=self.algo,
                    dataset=self.dataset,
                    seed=seed,
                    n_timesteps=self.n_timesteps,
                    hyperparams=hyperparams,
                    eval_freq=self.eval_freq,
                    eval_episodes=self.eval_episodes,
                    log_folder=str(Path(self.log_folder) / f"trial_{trial.number}" / f"s{seed}"),
                    conf_file=self.conf_file,
                    device=self.device,
                    verbose=self.verbose,
                    checkpoint_dir=checkpoint_dir,
                    checkpoint_freq=self.checkpoint_freq,
                )
            except FloatingPointError as e:
                trial.set_user_attr("error", str(e))
                raise optuna.TrialPruned(f"diverged: {e}") from e
            value = record[f"{self.score}_score"]
            if value is None:
                raise UserError(f"{self.dataset} has no reference scores: --seeds needs normalized scores")
            if self.records_dir is not None:
                record.update(
                    study=self.study_name,
                    trial=trial.number,
                    params=dict(trial.params),
                    machine=machine_info(),
                    commit=git_commit(),
                )
                write_record(self.records_dir, record_name(trial.number, seed), record)
            scores[str(seed)] = float(value)
            trial.set_user_attr("seed_scores", scores)
            trial.set_user_attr("hyperparams", jsonable(record["hyperparams"]))
            if checkpoint_dir is not None:  # last: until the score is stored, a retry resumes from it
                shutil.rmtree(checkpoint_dir, ignore_errors=True)
        return float(sum(scores[str(seed)] for seed in self.seeds) / len(self.seeds))

    def optimize(self, n_trials: int, study: Any = None) -> int:
        """
        Run ``n_trials`` trials of the study in this process.

        :param n_trials: trials to run
        :param study: the study, if this process has it already
        :return: the number of trials run
        """
        study = self.make_study() if study is None else study
        fatal: list[BaseException] = []

        def objective(trial: Any) -> float:
            try:
                return self.multi_seed_objective(trial)
            except USER_ERRORS as e:  # a user mistake fails every trial the same way: stop the study
                fatal.append(e)
                raise
            except KeyboardInterrupt:  # Ctrl-C: the next call retries it, with the seeds it finished
                retry_interrupted(trial)
                raise

        def stop_on_fatal(study: Any, trial: Any) -> None:
            if fatal:
                study.stop()

        # other exceptions fail one trial (recorded in the study) and the study goes on
        study.optimize(objective, n_trials=n_trials, catch=(Exception,), callbacks=[stop_on_fatal])
        if fatal:
            raise fatal[0]
        return n_trials


def default_params(settings: StudySettings) -> dict[str, Any]:
    """
    :return: the values the searched parameters take without a search (the zoo config's entry for
        the dataset, else the algorithm's constructor default), e.g. to enqueue as the first trial
    """
    import inspect

    _, config = resolve_hyperparams(settings.algo, settings.dataset, None, settings.conf_file, settings.fixed)
    config = {**ALGOS[settings.algo][1], **config}
    signature = inspect.signature(get_algo_class(ALGOS[settings.algo][0]).__init__).parameters
    params: dict[str, Any] = {}
    for name, spec in settings.space.items():
        if name in settings.fixed:
            continue
        condition = condition_of(spec)
        if condition and any(params.get(k, config.get(k)) != v for k, v in condition.items()):
            continue
        params[name] = config[name] if name in config else signature[name].default
    return params


def _optimize_task(settings: StudySettings, n_trials: int, worker_index: int) -> dict[str, Any]:
    """A Ray job of ``--optimize``: join the shared study and run this worker's share of the trials."""
    settings.optimize(n_trials)  # the sampler is seeded per trial number: the workers propose apart
    return {"worker": worker_index, "n_trials": n_trials}


def run_optimize(
    settings: StudySettings,
    n_trials: int,
    n_jobs: int = 1,
    ray_address: str | None = None,
    num_cpus: int | None = None,
    cpus_per_run: float = 1.0,
    gpus_per_run: float = 0.0,
    ray_init_kwargs: Mapping[str, Any] | None = None,
    max_trials: int | None = None,
    enqueue_defaults: bool = False,
) -> tuple[Any, str]:
    """
    Run an Optuna study, then print and save the best parameters. With one seed per trial it is a Ray
    Tune search (:func:`rcql_sb3.experiment.tune_search.run_tune_study`: ``OptunaSearch`` on
    ``settings.storage``, a Tune scheduler pruning on the evaluation score, ``n_jobs`` trials at once);
    with several seeds per trial it runs on Optuna's storage directly, in this process or (``n_jobs``
    > 1, or a Ray address) in Ray workers that all join the study in ``settings.storage`` (heartbeat
    retries that keep the finished seeds, see docs/SWEEPS.md).

    :param settings: the study
    :param n_trials: trials to run in this call (added to those already in the storage)
    :param n_jobs: parallel workers
    :param ray_address: Ray cluster (None: ``RAY_ADDRESS``; with neither and ``n_jobs`` > 1: local Ray)
    :param num_cpus: CPUs of a local Ray instance
    :param cpus_per_run: CPUs Ray reserves per worker
    :param gpus_per_run: GPUs Ray reserves per worker
    :param ray_init_kwargs: further ``ray.init`` arguments
    :param max_trials: run only as many trials as the study lacks to count this many (finished or
        running, see :func:`counted_trials`): rerunning the same command tops a stopped study up
    :param enqueue_defaults: make the untuned values (:func:`default_params`) the study's first trial
    :return: (the study, the YAML block)
    """
    ray_address = ray_address or os.environ.get("RAY_ADDRESS") or None
    use_ray = n_jobs > 1 or ray_address is not None
    log_folder = Path(settings.log_folder).resolve()
    log_folder.mkdir(parents=True, exist_ok=True)
    settings = replace(settings, log_folder=str(log_folder))
    if settings.seeds is None:  # one run per trial: a Tune search, pruned by a Tune scheduler
        from rcql_sb3.experiment.tune_search import run_tune_study

        options = dict(n_jobs=n_jobs, ray_address=ray_address, num_cpus=num_cpus, cpus_per_run=cpus_per_run)
        options.update(gpus_per_run=gpus_per_run, ray_init_kwargs=ray_init_kwargs, max_trials=max_trials)
        study = run_tune_study(settings, n_trials, {**options, "enqueue_defaults": enqueue_defaults})
        return _finish_study(study, settings)
    if use_ray and settings.storage is None:
        # workers are separate processes: they meet in a database, not in this process's memory
        settings = replace(settings, storage=f"sqlite:///{log_folder / (settings.study_name + '.db')}")
        print(f"study storage: {settings.storage} (pass --storage for a database all nodes can reach)")
    study = settings.make_study()  # the driver creates it first so that the workers only load it
    if enqueue_defaults:
        study.enqueue_trial(default_params(settings), skip_if_exists=True)
    if max_trials is not None:
        n_trials = min(n_trials, max(0, max_trials - counted_trials(study, owned=True)))
        print(f"study '{settings.study_name}': {n_trials} trial(s) to run towards --max-trials {max_trials}")
    if n_trials == 0:
        pass
    elif use_ray:
        shares = split_trials(n_trials, n_jobs)
        runs = [
            RayRun(
                f"{settings.study_name}__worker{i}", {"settings": settings, "n_trials": k, "worker_index": i}
            )
            for i, k in enumerate(shares)
        ]
        report = run_on_ray(
            _optimize_task,
            runs,
            log_folder / "workers",
            ray_address=ray_address,
            num_cpus=num_cpus,
            cpus_per_run=cpus_per_run,
            gpus_per_run=gpus_per_run,
            max_retries=0,
            worker_writes=False,
            skip_finished=False,  # a study is resumed through its storage, not through worker files
            ray_init_kwargs=ray_init_kwargs,
        )
        for name, error in report.failed.items():
            print(f"worker {name} failed: {error}", file=sys.stderr)
        study = settings.make_study()  # reload: the workers' trials are in the storage
    else:
        settings.optimize(n_trials, study=study)
    return _finish_study(study, settings)


def _finish_study(study: Any, settings: StudySettings) -> tuple[Any, str]:
    """Print the best trial as a ``zoo_configs`` entry and save it as ``<log folder>/<study>_best.yml``."""
    optuna = import_optuna()
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if not done:
        failed = [t for t in study.trials if t.state == optuna.trial.TrialState.FAIL]
        raise UserError(
            f"no trial of study '{settings.study_name}' completed ({len(study.trials)} trials, "
            f"{len(failed)} failed): see the warnings above"
        )
    _, entry = resolve_hyperparams(settings.algo, settings.dataset, settings.env, settings.conf_file)
    block = best_params_block(
        study, settings.dataset, settings.algo, entry.get("finetune"), entry.get("n_timesteps")
    )
    best_path = Path(settings.log_folder) / f"{settings.study_name}_best.yml"
    best_path.write_text(block)
    print(f"Number of finished trials: {len(study.trials)}")
    print(f"Best trial: {study.best_trial.number}, value {study.best_value:.2f}; saved to {best_path}")
    print(block, end="")
    return study, block


def study_settings(
    grid: Grid,
    study_name: str | None = None,
    storage: str | None = None,
    sampler: str = "tpe",
    pruner: str | None = None,
    n_startup_trials: int = 5,
    seed: int = 0,
    score: str = "final",
    verbose: int = 0,
) -> StudySettings:
    """
    The study of a grid (one algorithm, one dataset) as ``rcql-sweep --optimize`` runs it.

    :param grid: the grid (its ``search_space`` changes :data:`SEARCH_SPACES`; several ``seeds``: every
        trial runs each, its value is their mean)
    :param study_name: default ``<algo label>-<task>``
    :param storage: Optuna storage URL (None: in memory)
    :param sampler: ``tpe`` or ``random``
    :param pruner: ``median``, ``halving`` or ``none`` (None: ``median``, or ``none`` for a multi-seed
        study, whose trials are not pruned: a seed's intermediate scores say little about the mean)
    :param n_startup_trials: trials before TPE and pruning start
    :param seed: seed of the trials and the sampler
    :param score: ``final`` (last evaluation) or ``last3`` (mean of the last three)
    :param verbose: verbosity of the training runs
    :return: the settings
    """
    if len(grid.datasets) != 1 or len(grid.algos) != 1:
        raise UserError("--optimize tunes one algorithm on one dataset: pick them with --algo and --dataset")
    if not grid.n_timesteps:
        raise UserError("--optimize: give the gradient steps of a trial with -n/--n-timesteps")
    entry, dataset = grid.algos[0], grid.datasets[0]
    space: dict[str, Any] = dict(SEARCH_SPACES[entry.algo])
    space.update(parse_search_space(grid.search_space))
    space = {name: spec for name, spec in space.items() if spec is not None}
    fixed = {**grid.hyperparams, **entry.hyperparams, **grid.cli_params}
    space = check_search_space(entry.algo, space, fixed, given=set(grid.search_space))
    study_name = study_name or f"{entry.label}-{task_name(dataset)}"
    if len(grid.seeds) == 1 and grid.seeds[0] != seed:
        warnings.warn(
            f"a single-seed study trains every trial with --seed ({seed}), not the grid's seed "
            f"{grid.seeds[0]}: give --seed {grid.seeds[0]}, or several --seeds for a multi-seed study",
            UserWarning,
            stacklevel=2,
        )
    multi_seed = len(grid.seeds) > 1
    if multi_seed and pruner not in (None, "none"):
        warnings.warn(
            f"--pruner {pruner} has no effect in a multi-seed study (seeds {list(grid.seeds)}): its trials "
            "are not pruned, as a seed's intermediate scores say little about the mean; pass --pruner none",
            UserWarning,
            stacklevel=2,
        )
    pruner = pruner or ("none" if multi_seed else "median")
    return StudySettings(
        algo=entry.algo,
        dataset=dataset,
        n_timesteps=int(grid.n_timesteps),
        eval_freq=grid.resolved_eval_freq(),
        eval_episodes=int(grid.eval_episodes),
        fixed=fixed,
        space=space,
        log_folder=str(grid.log_folder or Path("logs") / "optimize" / study_name),
        study_name=study_name,
        storage=storage,
        sampler=sampler,
        pruner=pruner,
        n_startup_trials=n_startup_trials,
        seed=seed,
        conf_file=str(Path(grid.conf_file).resolve()) if grid.conf_file else None,
        device=grid.device,
        verbose=verbose,
        seeds=list(grid.seeds) if len(grid.seeds) > 1 else None,
        score=score,
        records_dir=str(Path(grid.results)) if grid.results else None,
    )


def describe_study(settings: StudySettings) -> None:
    """Print what a study would run (``--dry-run``)."""
    print(
        f"study '{settings.study_name}': {settings.algo} on {settings.dataset}, "
        f"{settings.n_timesteps} steps per trial"
    )
    print(f"fixed: {settings.fixed or 'nothing'}")
    if settings.seeds:
        print(f"seeds per trial: {settings.seeds} (value: mean {settings.score} score; not pruned)")
    else:
        print(f"seed of every trial: {settings.seed} (--seed); pruner: {settings.pruner}")
    for name, spec in settings.space.items():
        print(f"sampled: {name} {'(fixed)' if name in settings.fixed else spec}")


def optimize_grid(settings: StudySettings, n_trials: int, **options: Any) -> tuple[Any, str]:
    """
    Check that what the study needs is installed, copy a shipped dataset in, then :func:`run_optimize`
    (the command line's ``--optimize`` and ``benchmarks/run_tuning.py``).

    :param settings: the study
    :param n_trials: trials to run in this call
    :param options: the other arguments of :func:`run_optimize`
    """
    import_optuna()
    parallel = options.get("n_jobs", 1) > 1 or options.get("ray_address") or os.environ.get("RAY_ADDRESS")
    if settings.seeds is None or parallel:
        import_ray()
    install_shipped_datasets([settings.dataset])
    return run_optimize(settings, n_trials, **options)
