"""What an ``--optimize`` study searches and how it reads: search spaces (rl-zoo's ``sample_<algo>_params``,
with conditional entries), a trial's score, the trials that count, and the best trial as a
``zoo_configs`` entry. Shared by the Optuna studies (:mod:`~rcql_sb3.experiment.study`) and the Tune
search (:mod:`~rcql_sb3.experiment.tune_search`)."""

from __future__ import annotations

import difflib
import math
import warnings
from collections.abc import Collection, Mapping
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


RANGE_KEYS = ("type", "low", "high", "log", "when")
CHOICE_KEYS = ("choices", "when")


def parse_search_space(space: Mapping[str, Any]) -> dict[str, tuple[Any, ...]]:
    """
    :param space: name -> ``[choices]``, ``{choices: [...], when}`` or ``{type: float|int, low, high,
        log, when}``; ``when: {other: value}`` samples the parameter only where ``other`` took ``value``;
        ``None`` (YAML ``null``) removes a parameter of the default space from the search
    :return: the :data:`SEARCH_SPACES` form (None for a removed parameter); :func:`check_search_space`
        checks the values
    """
    out: dict[str, tuple[Any, ...] | None] = {}
    for name, spec in space.items():
        if isinstance(spec, Mapping):
            allowed = CHOICE_KEYS if "choices" in spec else RANGE_KEYS
            if unknown := [str(key) for key in spec if key not in allowed]:
                hint = " (for a grid of values, list them as choices)" if "step" in unknown else ""
                raise UserError(
                    f"search_space.{name}: unknown key {unknown[0]!r}{hint}: a range takes "
                    f"{', '.join(RANGE_KEYS)}; a categorical entry takes {', '.join(CHOICE_KEYS)}"
                )
        if spec is None:  # drop a default entry: the zoo config's value is used
            out[name] = None
        elif isinstance(spec, (list, tuple)) and spec and spec[0] in ("float", "int", "categorical"):
            out[name] = tuple(spec)
        elif isinstance(spec, (list, tuple)):
            out[name] = ("categorical", list(spec))
        elif isinstance(spec, Mapping) and "choices" in spec:
            if not isinstance(spec["choices"], (list, tuple)):
                raise UserError(f"search_space.{name}.choices: give a list of values")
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
        elif isinstance(spec, Mapping):
            raise UserError(
                f"search_space.{name}.type: {spec['type']!r} is not a range type: use float or int, "
                "or give the values as choices"
            )
        else:
            raise UserError(f"search_space.{name}: use a list of choices or {{type, low, high, log}}")
        if isinstance(spec, Mapping) and "when" in spec:
            if not isinstance(spec["when"], Mapping):
                raise UserError(f"search_space.{name}.when: give {{parameter: value}}")
            out[name] = (*out[name], dict(spec["when"]))
    return out


def _bound(name: str, which: str, value: Any) -> float:
    """A range's bound as a number (PyYAML reads ``1e-4`` without a dot as a string)."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            pass
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise UserError(f"search_space.{name}: {which} {value!r} is not a number")
    return value


def _never_holds(
    name: str,
    condition: Mapping[str, Any],
    checked: Mapping[str, tuple[Any, ...]],
    space: Mapping[str, Any],
    fixed: Mapping[str, Any],
) -> str | None:
    """:return: why entry ``name``'s ``when`` can never hold, or None where it can."""
    for other, value in condition.items():
        if other in fixed:
            continue  # the user fixed it: the parameter is sampled only if that value matches
        if other not in checked:
            where = "comes after it" if other in space else "is neither sampled nor fixed"
            return (
                f"search_space.{name}.when: {other!r} {where}, so the condition never holds: "
                f"sample {other} before {name}, or fix it with -params"
            )
        other_spec = checked[other]
        if other_spec[0] == "categorical" and value not in other_spec[1]:
            return f"search_space.{name}.when: {other} never takes {value!r} (its choices: {other_spec[1]!r})"
        number = isinstance(value, (int, float)) and not isinstance(value, bool)
        if other_spec[0] != "categorical" and not (number and other_spec[1] <= value <= other_spec[2]):
            return (
                f"search_space.{name}.when: {other} never takes {value!r} "
                f"(its range: {other_spec[1]!r} to {other_spec[2]!r})"
            )
    return None


def check_search_space(
    algo: str,
    space: Mapping[str, tuple[Any, ...]],
    fixed: Mapping[str, Any],
    given: Collection[str] | None = None,
) -> dict[str, tuple[Any, ...]]:
    """
    Check a study's search space before any trial runs (else a bad entry fails every trial, one by
    one, with Optuna's message, which does not name the entry, or is never sampled without a word).

    :param algo: ``rcql``, ``cql`` or ``bc``
    :param space: name -> search-space tuple (:data:`SEARCH_SPACES`' form), in sampling order
    :param fixed: parameters set by the user (a ``when`` may name them)
    :param given: the entries the user wrote (a grid file's ``search_space``; None: all): a default
        entry whose condition the user's entries made impossible (``relax_c_quantile`` where
        ``relax_log_c``'s choices lack ``auto``) is left out, as it would never be sampled
    :return: the space, with bounds given as numeric strings made numbers
    :raises UserError: naming the entry and what is wrong: a name that is not a hyperparameter of
        ``algo``, a range with low > high, ``log`` with low <= 0, an int range with fractional bounds,
        a bound or choice the hyperparameter does not allow, an empty choice list, or a ``when`` on a
        parameter that is neither fixed nor sampled before it, or on a value it cannot take
    """
    from rcql_sb3.params import HyperparameterError, hyperparameters

    table = hyperparameters(algo, config=True)
    checked: dict[str, tuple[Any, ...]] = {}
    for name, spec in space.items():
        if name not in table:
            close = difflib.get_close_matches(name, list(table), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise UserError(f"search_space.{name}: {name!r} is not a hyperparameter of {algo}{hint}")
        condition = condition_of(spec)
        body = spec[:-1] if condition is not None else spec
        kind = body[0] if body else None
        try:
            if kind in ("float", "int") and len(body) == 4:
                low, high = _bound(name, "low", body[1]), _bound(name, "high", body[2])
                if low > high:
                    raise UserError(f"search_space.{name}: low {low!r} is above high {high!r}")
                if body[3] and low <= 0:
                    raise UserError(f"search_space.{name}: a log range needs low > 0, not {low!r}")
                if kind == "int":
                    if not (float(low).is_integer() and float(high).is_integer()):
                        raise UserError(
                            f"search_space.{name}: an int range needs whole bounds, not {low!r}, {high!r}"
                        )
                    low, high = int(low), int(high)
                elif table[name].kind is int:
                    raise UserError(f"search_space.{name}: {name} is an integer: use type: int")
                table[name].check(low, coerce=True)
                table[name].check(high, coerce=True)
                body = (kind, low, high, bool(body[3]))
            elif kind == "categorical" and len(body) == 2 and isinstance(body[1], (list, tuple)):
                if not body[1]:
                    raise UserError(f"search_space.{name}: the list of choices is empty")
                for choice in body[1]:
                    table[name].check(choice)
            else:
                raise UserError(
                    f"search_space.{name}: {spec!r} is not a search-space entry: use (float|int, low, high, "
                    "log) or (categorical, [choices]), optionally followed by {other: value}"
                )
        except HyperparameterError as e:
            raise UserError(f"search_space.{name}: {e}") from e
        if (never := _never_holds(name, condition or {}, checked, space, fixed)) is not None:
            if given is None or name in given:
                raise UserError(never)
            continue
        checked[name] = (*body, condition) if condition is not None else body
    return checked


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
    if callback is not None:
        return callback
    with warnings.catch_warnings():  # experimental in every Optuna release so far
        warnings.simplefilter("ignore", import_optuna().exceptions.ExperimentalWarning)
        return retry_callback_class()(max_retry=MAX_RETRY)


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
    trials name their process (the multi-seed objective names its worker, the Tune searcher its
    driver); trials of other hosts are left to the heartbeats.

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


def best_params_block(
    study: Any,
    dataset: str,
    algo: str,
    finetune: Mapping[str, Any] | None = None,
    n_timesteps: int | float | None = None,
) -> str:
    """
    :param study: the study
    :param dataset: its dataset id (the entry's key)
    :param algo: its algorithm
    :param finetune: the ``finetune:`` block of the config entry the trials ran from (a trial that does
        not fine-tune drops it from its resolved config): kept, so that the pasted entry still
        fine-tunes as the one it replaces
    :param n_timesteps: that entry's ``n_timesteps``: kept, so that the pasted entry trains as long as
        the one it replaces (None: the block has none, and ``rcql-train`` needs ``-n``)
    :return: the best trial as a ``zoo_configs/<algo>.yml`` entry (top-level key: the dataset id),
        complete on its own: the resolved config of the trial's run, sampled values included
    """
    trial = study.best_trial
    params = trial.user_attrs.get("hyperparams") or dict(trial.params)
    # a trial's n_timesteps is the study's budget: pasted into zoo_configs it would set every run's length
    params = {key: value for key, value in params.items() if key != "n_timesteps"}
    if n_timesteps is not None:
        params = {"n_timesteps": n_timesteps, **params}
    if finetune:
        params["finetune"] = dict(finetune)
    counts = {}
    for t in study.trials:
        counts[t.state.name.lower()] = counts.get(t.state.name.lower(), 0) + 1
    header = (
        f"# zoo_configs/{algo}.yml entry: best of Optuna study '{study.study_name}', trial {trial.number}, "
        f"score {trial.value:.2f} ({', '.join(f'{n} {s}' for s, n in sorted(counts.items()))})\n"
        f"# sampled: {', '.join(f'{k}={v!r}' for k, v in trial.params.items()) or 'nothing'}\n"
    )
    return header + yaml.safe_dump({dataset: params}, sort_keys=False, default_flow_style=False)
