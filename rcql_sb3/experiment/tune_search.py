"""A single-seed ``--optimize`` study as a Ray Tune search: ``OptunaSearch`` proposes (on the study's
Optuna storage), a Tune scheduler prunes on the evaluation score, every trial is one offline run.

- ``--pruner median``: ``MedianStoppingRule`` (after ``--n-startup-trials`` trials and a third of the
  steps, a trial below the median of the others at the same step stops); ``halving``:
  ``ASHAScheduler`` (reduction factor 4, from the first evaluation); ``none``: ``FIFOScheduler``.
- The schedulers and Optuna compare trials at the same gradient step (rl-zoo's pruning steps), not at
  Tune's iteration count: :class:`StudySearch` reports to Optuna at ``timesteps``.
- The Optuna trial keeps what the study needs afterwards (its number names the run folder
  ``<log folder>/trial_<N>/``; the resolved ``hyperparams`` and ``run_path`` become user attributes).
  A trial stopped by the scheduler, or whose losses diverged, is PRUNED; a user mistake stops the
  search with its one-line error.
- ``tune.with_resources`` reserves ``cpus_per_run`` CPUs per trial (and as many torch threads);
  ``--n-jobs`` trials run at once; ``FailureConfig`` restarts a trial whose worker died once; a search
  on a ``--storage`` that was stopped continues with ``Tuner.restore(..., resume_errored=True)``.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from stable_baselines3.common.callbacks import BaseCallback

from rcql_sb3.experiment.errors import USER_ERRORS, UserError
from rcql_sb3.experiment.process import process_token
from rcql_sb3.experiment.records import jsonable
from rcql_sb3.experiment.runner import default_env_vars, fit, import_ray, init_ray, setup_worker
from rcql_sb3.experiment.search import (
    WORKER_ATTR,
    DefineByRun,
    counted_trials,
    fail_dead_trials,
    import_optuna,
    trial_score,
)

if TYPE_CHECKING:
    from rcql_sb3.experiment.study import StudySettings

TRIAL_NUMBER = "optuna_trial_number"  # the Optuna trial's number, added to the Tune config


class TuneReporter(BaseCallback):
    """The run's ``callback_after_eval``: reports the trial's score so far to Tune after every evaluation.

    :param score: ``final`` (the last evaluation) or ``last3`` (the mean of the last three)
    """

    def __init__(self, score: str = "final") -> None:
        super().__init__()
        self.score_rule = score
        self.scores: list[float] = []
        self.timesteps = 0

    @property
    def score(self) -> float:
        if not self.scores:
            return float("nan")
        window = self.scores[-3:] if self.score_rule == "last3" else self.scores[-1:]
        return float(sum(window) / len(window))

    def _on_step(self) -> bool:
        from ray import tune

        self.scores.append(trial_score(self.parent))
        self.timesteps = int(self.parent.num_timesteps)
        tune.report({"score": self.score, "timesteps": self.timesteps})
        return True


def _tune_trial(
    config: dict[str, Any], settings: StudySettings, env_vars: dict[str, str], threads: int
) -> None:
    """One trial: the offline run with the proposed hyperparameters, reporting after each evaluation."""
    from ray import tune

    from rcql_sb3.experiment.run import run_training

    setup_worker(env_vars, threads)
    config = dict(config)
    number = config.pop(TRIAL_NUMBER)
    reporter = TuneReporter(settings.score)
    try:
        result = run_training(
            algo=settings.algo,
            dataset=settings.dataset,
            n_timesteps=settings.n_timesteps,
            seed=settings.seed,
            log_folder=Path(settings.log_folder) / f"trial_{number}",
            hyperparams={**settings.fixed, **config},
            env=settings.env,
            conf_file=settings.conf_file,
            eval_freq=settings.eval_freq,
            eval_episodes=settings.eval_episodes,
            device=settings.device,
            verbose=settings.verbose,
            callback_after_eval=reporter,
        )
    except FloatingPointError as e:  # sampled hyperparameters can make training diverge: a bad trial
        tune.report({"score": reporter.score, "timesteps": reporter.timesteps, "error": f"diverged: {e}"})
        return
    except USER_ERRORS as e:  # fails every trial the same way: the search stops
        tune.report({"score": math.nan, "timesteps": 0, "user_error": " ".join(str(e).split())})
        return
    tune.report(
        {
            "score": reporter.score,
            "timesteps": settings.n_timesteps,
            "finished": True,
            # a JSON string: Tune flattens nested results before the searcher sees them
            "hyperparams": json.dumps(jsonable(result["hyperparams"])),
            "run_path": result["run_path"],
        }
    )


def _search_class() -> type:
    from ray.tune.search.optuna import OptunaSearch

    optuna = import_optuna()
    state = optuna.trial.TrialState

    class StudySearch(OptunaSearch):
        """Tune's ``OptunaSearch`` with the study's bookkeeping (see the module docstring)."""

        def suggest(self, trial_id: str) -> dict[str, Any] | None:
            config = super().suggest(trial_id)
            if config is not None:
                ot_trial = self._ot_trials[trial_id]
                # the driver asks and tells, without heartbeats: naming it lets a later driver find
                # the trials that a stopped one left running (fail_dead_trials)
                ot_trial.set_user_attr(WORKER_ATTR, process_token())
                config[TRIAL_NUMBER] = ot_trial.number
            return config

        def on_trial_result(self, trial_id: str, result: dict[str, Any]) -> None:
            if not (result.get("finished") or result.get("user_error")):  # both repeat the last step
                self._ot_trials[trial_id].report(result[self.metric], int(result["timesteps"]))

        def on_trial_complete(
            self, trial_id: str, result: dict[str, Any] | None = None, error: bool = False
        ) -> None:
            if trial_id in self._completed_trials:
                return
            ot_trial, result = self._ot_trials[trial_id], result or {}
            for key in ("run_path", "error"):
                if key in result:
                    ot_trial.set_user_attr(key, result[key])
            if "hyperparams" in result:
                ot_trial.set_user_attr("hyperparams", json.loads(result["hyperparams"]))
            if result.get("finished"):
                self._ot_study.tell(ot_trial, result[self.metric], state=state.COMPLETE)
            elif error or result.get("user_error"):
                self._ot_study.tell(ot_trial, state=state.FAIL)
            else:  # stopped by the scheduler, or diverged
                self._ot_study.tell(ot_trial, state=state.PRUNED)
            self._completed_trials.add(trial_id)

    return StudySearch


def _scheduler(settings: StudySettings) -> Any:
    from ray.tune.schedulers import ASHAScheduler, FIFOScheduler, MedianStoppingRule

    if settings.pruner == "median":
        # rl-zoo: no pruning before the first third of the budget (early scores say little)
        return MedianStoppingRule(
            time_attr="timesteps",
            metric="score",
            mode="max",
            grace_period=settings.n_timesteps // 3,
            min_samples_required=settings.n_startup_trials,
        )
    if settings.pruner == "halving":
        return ASHAScheduler(
            time_attr="timesteps",
            metric="score",
            mode="max",
            max_t=settings.n_timesteps,
            grace_period=settings.eval_freq,
            reduction_factor=4,
        )
    return FIFOScheduler()


def _user_error_stopper() -> Any:
    from ray import tune

    class StopOnUserError(tune.Stopper):
        """Stops the search at the first user mistake (an unknown parameter fails every trial alike)."""

        def __init__(self) -> None:
            self.error: str | None = None

        def __call__(self, trial_id: str, result: dict[str, Any]) -> bool:
            self.error = self.error or result.get("user_error")
            return bool(result.get("user_error"))

        def stop_all(self) -> bool:
            return self.error is not None

    return StopOnUserError()


def trials_to_run(study: Any, n_trials: int, max_trials: int | None, restoring: bool) -> int:
    """
    :param study: the study, on its storage
    :param n_trials: trials asked for
    :param max_trials: ``--max-trials`` (None: no cap)
    :param restoring: the stopped search is restored (``Tuner.restore``), which continues the trials
        its driver left running; else nothing would ever tell them, and they would count towards
        ``--max-trials`` for ever: the trials of a driver that is gone are failed first, and retried
        with their parameters (:func:`~rcql_sb3.experiment.search.fail_dead_trials`)
    :return: how many trials to run in this call
    """
    if not restoring:
        fail_dead_trials(study)
    if max_trials is None:
        return n_trials
    return min(n_trials, max(0, max_trials - counted_trials(study, settle=False)))


def run_tune_study(settings: StudySettings, n_trials: int, options: Mapping[str, Any]) -> Any:
    """
    Run ``n_trials`` trials of a single-seed study as a Ray Tune search (the module docstring says how).

    :param settings: the study (``settings.seeds`` None; ``settings.log_folder`` absolute)
    :param n_trials: trials to run in this call (added to those already in the storage)
    :param options: the other arguments of :func:`rcql_sb3.experiment.study.run_optimize` (``n_jobs``:
        trials at once, ``cpus_per_run``/``gpus_per_run``: reserved per trial, ...)
    :return: the Optuna study
    """
    n_jobs, ray_address = options.get("n_jobs", 1), options.get("ray_address")
    cpus_per_run, gpus_per_run = options.get("cpus_per_run", 1.0), options.get("gpus_per_run", 0.0)
    max_trials = options.get("max_trials")
    from rcql_sb3.experiment.study import default_params

    ray = import_ray()
    from ray import tune

    optuna = import_optuna()
    study = settings.make_study()  # its sampler is seeded per trial number
    # the searcher asks and tells in this process: no heartbeats (Optuna sends them from optimize only)
    storage = optuna.storages.get_storage(settings.storage) if settings.storage else None
    points = []
    if options.get("enqueue_defaults") and storage is not None:
        study.enqueue_trial(default_params(settings), skip_if_exists=True)
    elif options.get("enqueue_defaults"):
        points = [default_params(settings)]
    experiment = Path(settings.log_folder) / "tune" / settings.study_name
    # only with a storage: the restored searcher's trials are then the study's (in memory they are lost)
    stopped = not (experiment / "finished").is_file()
    restoring = storage is not None and stopped and tune.Tuner.can_restore(str(experiment))
    n_trials = trials_to_run(study, n_trials, max_trials, restoring)
    if max_trials is not None:
        print(f"study '{settings.study_name}': {n_trials} trial(s) to run towards --max-trials {max_trials}")
    search = _search_class()(
        DefineByRun(settings.space, settings.fixed),
        metric="score",
        mode="max",
        points_to_evaluate=points,
        sampler=study.sampler,
        study_name=settings.study_name,
        storage=storage,
    )
    if n_trials == 0:
        return study
    stopper = _user_error_stopper()
    trainable = tune.with_resources(
        tune.with_parameters(
            _tune_trial, settings=settings, env_vars=default_env_vars(), threads=max(1, int(cpus_per_run))
        ),
        {"cpu": cpus_per_run, "gpu": gpus_per_run},
    )
    init_kwargs = dict(options.get("ray_init_kwargs") or {})
    started = init_ray(ray_address, options.get("num_cpus"), verbose=settings.verbose + 1, **init_kwargs)
    try:
        if restoring:
            print(f"continuing the stopped search in {experiment} (Tuner.restore)")
            tuner = tune.Tuner.restore(str(experiment), trainable, resume_errored=True)
        else:
            shutil.rmtree(experiment, ignore_errors=True)
            tuner = tune.Tuner(
                trainable,
                tune_config=tune.TuneConfig(
                    search_alg=search,
                    scheduler=_scheduler(settings),
                    num_samples=n_trials,
                    max_concurrent_trials=n_jobs,
                    # a pruned trial's training thread must not live on in a reused process
                    reuse_actors=False,
                ),
                run_config=tune.RunConfig(
                    name=experiment.name,
                    storage_path=str(experiment.parent),
                    stop=stopper,
                    failure_config=tune.FailureConfig(max_failures=1),
                    verbose=0,
                ),
            )
        fit(tuner)
    finally:
        if started:
            ray.shutdown()
    if stopper.error is not None:
        raise UserError(stopper.error)
    (experiment / "finished").touch()
    if storage is None:
        return search._ot_study  # the in-memory study lives in the searcher (OptunaSearch has no getter)
    return optuna.load_study(study_name=settings.study_name, storage=storage)
