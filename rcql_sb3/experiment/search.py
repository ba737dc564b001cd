"""What an ``--optimize`` study searches and how it reads: search spaces (rl-zoo's ``sample_<algo>_params``,
with conditional entries), a trial's score, the trials that count, and the best trial as a
``zoo_configs`` entry. Shared by the Optuna studies (:mod:`~rcql_sb3.experiment.study`) and the Tune
search (:mod:`~rcql_sb3.experiment.tune_search`)."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from datetime import datetime
from typing import Any

import yaml

from rcql_sb3.experiment.errors import UserError
from rcql_sb3.experiment.process import token_alive

OPTUNA_HINT = 'pip install "rcql-sb3[optuna]"'


def import_optuna() -> Any:
    """:return: the ``optuna`` module, or a one-line :class:`UserError` saying how to install it."""
    try:
        import optuna
    except ImportError as e:
        raise UserError(f"--optimize needs Optuna, which is not installed: {OPTUNA_HINT}") from e
    return optuna


# What --optimize samples, per algorithm: name -> ("float", low, high, log) | ("int", low, high, log)
# | ("categorical", [choices]), optionally followed by a condition {other: value}: the parameter is
# sampled only in trials where `other` took `value` (e.g. relax_c_quantile only with relax_log_c="auto").
# Ranges lie around zoo_configs' defaults, about an order of magnitude wide. A grid file's
# `search_space` replaces entries (same forms, or {type, low, high, log, when} / {choices, when});
# parameters fixed with -params or `hyperparams` are not sampled.
SEARCH_SPACES: dict[str, dict[str, tuple[Any, ...]]] = {
    "rcql": {
        "cql_alpha": ("float", 0.5, 20.0, True),
        "relax_alpha": ("float", 0.25, 4.0, True),
        # None: log rho, the uniform density (the thesis's default C); larger C keeps more penalty
        "relax_log_c": ("categorical", [None, -2.0, 0.0, 2.0, 4.0, "auto"]),
        "relax_c_quantile": ("float", 0.1, 0.9, False, {"relax_log_c": "auto"}),
        "weight_temperature": ("float", 1.0, 100.0, True),
        "weight_clip": ("categorical", [5.0, 10.0, 20.0, 50.0]),
        "actor_learning_rate": ("float", 1e-5, 3e-4, True),
        "learning_rate": ("float", 1e-4, 1e-3, True),
    },
    "cql": {
        "cql_alpha": ("float", 0.5, 20.0, True),
        "actor_learning_rate": ("float", 1e-5, 3e-4, True),
        "learning_rate": ("float", 1e-4, 1e-3, True),
    },
    "bc": {
        "learning_rate": ("float", 1e-5, 1e-3, True),
        "batch_size": ("categorical", [64, 128, 256, 512]),
    },
}


def parse_search_space(space: Mapping[str, Any]) -> dict[str, tuple[Any, ...]]:
    """
    :param space: name -> ``[choices]``, ``{choices: [...], when}`` or ``{type: float|int, low, high,
        log, when}``; ``when: {other: value}`` samples the parameter only where ``other`` took ``value``;
        ``None`` (YAML ``null``) removes a parameter of the default space from the search
    :return: the :data:`SEARCH_SPACES` form (None for a removed parameter)
    """
    out: dict[str, tuple[Any, ...] | None] = {}
    for name, spec in space.items():
        if spec is None:  # drop a default entry: the zoo config's value is used
            out[name] = None
        elif isinstance(spec, (list, tuple)) and spec and spec[0] in ("float", "int", "categorical"):
            out[name] = tuple(spec)
        elif isinstance(spec, (list, tuple)):
            out[name] = ("categorical", list(spec))
        elif isinstance(spec, Mapping) and "choices" in spec:
            out[name] = ("categorical", list(spec["choices"]))
        elif isinstance(spec, Mapping) and spec.get("type", "float") in ("float", "int"):
            try:
                out[name] = (
                    spec.get("type", "float"),
                    spec["low"],
                    spec["high"],
                    bool(spec.get("log", False)),
                )
            except KeyError as e:
                raise UserError(f"search_space.{name} needs low and high") from e
        else:
            raise UserError(f"search_space.{name}: use a list of choices or {{type, low, high, log}}")
        if isinstance(spec, Mapping) and "when" in spec:
            if not isinstance(spec["when"], Mapping):
                raise UserError(f"search_space.{name}.when: give {{parameter: value}}")
            out[name] = (*out[name], dict(spec["when"]))
    return out


def condition_of(spec: tuple[Any, ...]) -> Mapping[str, Any] | None:
    """:return: the ``{other: value}`` condition of a search-space entry, if it has one."""
    return spec[-1] if isinstance(spec[-1], Mapping) else None


def sample_params(
    trial: Any, space: Mapping[str, tuple[Any, ...]], fixed: Mapping[str, Any]
) -> dict[str, Any]:
    """
    Sample one trial's hyperparameters (rl-zoo's ``sample_<algo>_params``).

    :param trial: ``optuna.Trial``
    :param space: name -> search-space tuple
    :param fixed: parameters set by the user: not sampled
    :return: the sampled values
    """
    params: dict[str, Any] = {}
    for name, spec in space.items():
        if name in fixed:
            continue
        condition = condition_of(spec)
        if condition and any({**fixed, **params}.get(k) != v for k, v in condition.items()):
            continue
        kind = spec[0]
        if kind == "float":
            params[name] = trial.suggest_float(name, float(spec[1]), float(spec[2]), log=bool(spec[3]))
        elif kind == "int":
            params[name] = trial.suggest_int(name, int(spec[1]), int(spec[2]), log=bool(spec[3]))
        else:
            params[name] = trial.suggest_categorical(name, list(spec[1]))
    return params


class DefineByRun:
    """The search space as Optuna's define-by-run function (a class, not a closure: Tune pickles it)."""

    def __init__(self, space: Mapping[str, tuple[Any, ...]], fixed: Mapping[str, Any]) -> None:
        self.space, self.fixed = dict(space), dict(fixed)

    def __call__(self, trial: Any) -> dict[str, Any]:
        return sample_params(trial, self.space, self.fixed)


def trial_score(evaluation: Any) -> float:
    """:return: the last evaluation's mean normalized score (its mean return without reference scores)."""
    if evaluation.has_reference_scores:
        return float(evaluation.last_normalized_score)
    return float(evaluation.last_mean_reward)


#: How often a trial whose process died is retried (Optuna's ``max_retry``).
MAX_RETRY = 3


def retry_callback_class() -> type:
    """:return: Optuna's callback that re-enqueues a trial whose heartbeat stopped (renamed in 4.9)."""
    optuna = import_optuna()
    return getattr(optuna.storages, "RetryHeartbeatStaleTrialCallback", None) or (
        optuna.storages.RetryFailedTrialCallback
    )


def retry_callback(storage: Any) -> Any:
    """:return: the storage's stale-trial callback, or (a study loaded from a plain URL, as
    run_tuning.pick_study does) Optuna's retry callback with :data:`MAX_RETRY`"""
    callback = getattr(storage, "get_heartbeat_stale_trial_callback", lambda: None)()
    return callback if callback is not None else retry_callback_class()(max_retry=MAX_RETRY)


#: The user attribute in which a trial names the process running it (:func:`process_token`).
WORKER_ATTR = "worker"


def fail_dead_trials(study: Any, grace_s: float | None = None) -> list[int]:
    """
    Fail the running trials whose process is gone, where the heartbeats cannot tell: a trial that
    names (``WORKER_ATTR``) a dead process of this machine, or one that has named no process
    ``grace_s`` seconds after it started (its worker died between asking for it and running it, so it
    never sent a heartbeat, and Optuna's stale-trial check skips trials without one). Each is retried
    like a trial whose heartbeat stopped: by the storage's stale-trial callback, or by Optuna's retry
    callback (``MAX_RETRY``) where the study was loaded without one. Only for studies whose
    objective names its process (the multi-seed objective); trials of other hosts are left to the
    heartbeats.

    :param grace_s: seconds a trial may run without naming its process (default: the storage's
        heartbeat grace period, else 180)
    :return: the numbers of the trials failed
    """
    optuna = import_optuna()
    storage = study._storage
    if grace_s is None:
        grace_s = getattr(storage, "grace_period", None) or 180.0
    now = datetime.now()
    failed = []
    for trial in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
        owner = trial.user_attrs.get(WORKER_ATTR)
        if owner is None:
            started = trial.datetime_start
            dead = started is not None and (now - started).total_seconds() > grace_s
        else:
            dead = token_alive(owner) is False
        if not dead:
            continue
        try:
            storage.set_trial_state_values(trial._trial_id, state=optuna.trial.TrialState.FAIL)
        except RuntimeError:  # finished meanwhile
            continue
        failed.append(trial.number)
        retry_callback(storage)(study, storage.get_trial(trial._trial_id))
    return failed


def retry_interrupted(trial: Any) -> None:
    """
    Queue the retry of a running trial that an interrupt (Ctrl-C) stops: Optuna fails it and never
    retries it, so it is retried as a trial whose process died is (:func:`fail_dead_trials`): the same
    parameters, its earlier attempts named, so a multi-seed trial keeps the seeds it finished.
    """
    storage = trial.study._storage
    retry_callback(storage)(trial.study, storage.get_trial(trial._trial_id))


def counted_trials(study: Any, owned: bool = False, settle: bool = True) -> int:
    """
    :param owned: the study's trials name their process (:data:`WORKER_ATTR`): a trial whose process
        died is found without waiting for its heartbeat, also one that died before its first heartbeat
        (:func:`fail_dead_trials`)
    :param settle: first mark the trials whose process died as failed (they are retried); False only
        reads the study (a dead trial still counts as running)
    :return: trials of the study that count towards ``--max-trials``: finished (complete or pruned)
        and running ones
    """
    optuna = import_optuna()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        if settle:
            optuna.storages.fail_stale_trials(study)
            if owned:
                fail_dead_trials(study)
    states = (
        optuna.trial.TrialState.COMPLETE,
        optuna.trial.TrialState.PRUNED,
        optuna.trial.TrialState.RUNNING,
    )
    return len(study.get_trials(deepcopy=False, states=states))


def split_trials(n_trials: int, n_workers: int) -> list[int]:
    """:return: ``n_trials`` spread over at most ``n_workers`` workers (no empty worker)."""
    n_workers = max(1, min(n_workers, n_trials))
    return [n_trials // n_workers + (i < n_trials % n_workers) for i in range(n_workers)]


def best_params_block(study: Any, dataset: str, algo: str) -> str:
    """
    :return: the best trial as a ``zoo_configs/<algo>.yml`` entry (top-level key: the dataset id),
        complete on its own: the resolved config of the trial's run, sampled values included
    """
    trial = study.best_trial
    params = trial.user_attrs.get("hyperparams") or dict(trial.params)
    # a trial's n_timesteps is the study's budget: pasted into zoo_configs it would set every run's length
    params = {key: value for key, value in params.items() if key != "n_timesteps"}
    counts = {}
    for t in study.trials:
        counts[t.state.name.lower()] = counts.get(t.state.name.lower(), 0) + 1
    header = (
        f"# zoo_configs/{algo}.yml entry: best of Optuna study '{study.study_name}', trial {trial.number}, "
        f"score {trial.value:.2f} ({', '.join(f'{n} {s}' for s, n in sorted(counts.items()))})\n"
        f"# sampled: {', '.join(f'{k}={v!r}' for k, v in trial.params.items()) or 'nothing'}\n"
    )
    return header + yaml.safe_dump({dataset: params}, sort_keys=False, default_flow_style=False)
