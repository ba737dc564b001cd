"""Named jobs on Ray Tune: the grid runner of ``rcql-sweep``, ``benchmarks/run_quality.py --ray`` and the
Optuna workers of a multi-seed ``--optimize``.

Each job is one Tune trial of a ``Tuner`` whose ``param_space`` is ``tune.grid_search`` over the job
names; ``tune.with_resources`` reserves ``cpus_per_run`` CPUs (and GPUs) per trial, and the trial runs
with as many torch threads. The trial writes ``<results>/<name>.json`` itself (a shared filesystem: the
result survives even if the driver dies) and reports the record, which the driver writes into its own
results folder as well (no shared filesystem needed).

Failures: ``FailureConfig(max_failures=max_retries)`` restarts a trial whose worker died (killed, out of
memory, node lost). A job that raises fails the same way again, so it is not run again within a call
(the retry re-raises its first error at once); it is reported by name, leaves ``<name>.failed.txt``,
and the other jobs go on. A later call skips the jobs whose ``.json`` exists; when the jobs left are
exactly the unfinished and errored trials of the previous call's experiment (a stopped or failed
sweep, unchanged), it continues that experiment with ``Tuner.restore(..., resume_errored=True)``.
Ctrl-C stops the sweep with ``KeyboardInterrupt`` (:func:`fit`).
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import shutil
import time
import traceback
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rcql_sb3.experiment.errors import UserError
from rcql_sb3.experiment.records import git_commit, jsonable, machine_info, write_record

RAY_HINT = 'pip install "rcql-sb3[ray]"'
# Ray colours the tracebacks it forwards; the .failed.txt files are for reading in an editor.
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
# The driver's variables that the jobs need, forwarded to the workers: the Minari root and the
# cluster cache (paths, made absolute), and the MuJoCo renderer.
FORWARDED_ENV = {"MINARI_DATASETS_PATH": True, "RCQL_SB3_CACHE_DIR": True, "MUJOCO_GL": False}


def import_ray() -> Any:
    """:return: the ``ray`` module (with Ray Tune), or a one-line :class:`UserError` naming the extra."""
    try:
        import ray
        import ray.tune  # noqa: F401
    except ImportError as e:
        raise UserError(f"sweeps run on Ray Tune, which is not installed: {RAY_HINT}") from e
    return ray


@dataclass
class RayRun:
    """
    One job of a sweep: ``fn(**kwargs)`` in a Tune trial, returning a JSON-serializable record.

    :param name: unique name, also the result file's stem (``<results>/<name>.json``)
    :param kwargs: keyword arguments of the job function (picklable; paths absolute for a cluster)
    """

    name: str
    kwargs: dict[str, Any] = field(default_factory=dict)


@dataclass
class SweepReport:
    """
    What a sweep did.

    :param finished: names of the runs that finished in this call
    :param skipped: names whose result file already existed
    :param failed: name -> one-line error of the runs that raised, were killed or were cancelled
    :param records: name -> result record of the finished runs
    :param results_dir: the driver's results folder
    """

    finished: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    records: dict[str, dict[str, Any]] = field(default_factory=dict)
    results_dir: Path | None = None


class RunFailed(Exception):
    """A job that raised in an earlier attempt of the same call: its error, not run again."""


def describe_error(error: BaseException) -> str:
    """:return: one line naming a failed job's error (the worker's exception, not Ray's wrapper)."""
    cause = getattr(error, "cause", None)  # RayTaskError wraps the exception raised in the worker
    error = cause if isinstance(cause, BaseException) else error
    lines = [line for line in _ANSI.sub("", str(error)).strip().splitlines() if line.strip()]
    if isinstance(error, RunFailed):
        return lines[0] if lines else "failed"
    return f"{type(error).__name__}: {lines[0].strip() if lines else ''}".rstrip(": ")


def init_ray(
    address: str | None = None,
    num_cpus: int | None = None,
    verbose: int = 1,
    **init_kwargs: Any,
) -> bool:
    """
    Connect to Ray: to a running instance if this process already has one (tests, notebooks), to the
    cluster at ``address`` (or ``RAY_ADDRESS``), else start Ray on this machine's cores.

    :param address: cluster address (``auto``, ``ray://host:10001``, ``host:6379``); None: ``RAY_ADDRESS``
    :param num_cpus: CPUs of a local instance (None: all); ignored when joining a cluster
    :param verbose: 0: do not forward the workers' output to this terminal
    :param init_kwargs: further ``ray.init`` arguments
    :return: True when this call started or joined Ray (the caller shuts it down), False if it was up
    """
    ray = import_ray()
    if verbose < 2:  # Tune's own progress lines; this package prints one line per finished run
        logging.getLogger("ray.tune").setLevel(logging.WARNING)
    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or None
    kwargs: dict[str, Any] = {"log_to_driver": verbose > 0, **init_kwargs}
    if address:
        ray.init(address=address, **kwargs)
    else:
        ray.init(num_cpus=num_cpus, **kwargs)
    return True


def default_env_vars() -> dict[str, str]:
    """:return: the variables of :data:`FORWARDED_ENV` that are set here (paths absolute)."""
    env: dict[str, str] = {}
    for name, is_path in FORWARDED_ENV.items():
        value = os.environ.get(name)
        if value:
            env[name] = str(Path(value).resolve()) if is_path else value
    return env


def setup_worker(env_vars: Mapping[str, str], num_threads: int) -> None:
    """A trial's first step: the driver's environment and as many torch threads as CPUs reserved."""
    # Ray does not forward the driver's environment: set the variables here (the data layer reads
    # MINARI_DATASETS_PATH at call time) rather than through a runtime_env, which also works with the
    # minimal install, without the runtime-env agent.
    os.environ.update(env_vars)
    import torch as th

    th.set_num_threads(num_threads)  # no oversubscribed node


def install_shipped_datasets(datasets: Sequence[str]) -> None:
    """Copy the package's own datasets into the Minari root once, here, before the trials start: runs
    starting together in several workers of one machine would otherwise all copy the same one."""
    from rcql_sb3.datasets import ensure_dataset

    for dataset in datasets:
        ensure_dataset(dataset)


def _log(message: str, verbose: int) -> None:
    if verbose >= 1:
        print(f"[{time.strftime('%H:%M:%S')}] {message}", flush=True)


def _run_trial(
    config: dict[str, Any],
    fn: Callable[..., Mapping[str, Any]],
    jobs: dict[str, dict[str, Any]],
    results_dir: str | None,
    env_vars: dict[str, str],
    num_threads: int,
    extra: dict[str, Any],
    attempt: str,
) -> None:
    """The body of every trial: set up the worker, run the job, write and report its record."""
    from ray import tune

    setup_worker(env_vars, num_threads)
    name = config["name"]
    # An exception of the job, kept in the trial's folder: FailureConfig restarts a trial for any failure,
    # but only a lost worker is worth a second attempt (within the same call, ``attempt``)
    marker = Path(tune.get_context().get_trial_dir()) / "job_error.txt"
    if marker.is_file():
        previous, _, error = marker.read_text().partition("\n")
        if previous == attempt:
            raise RunFailed(error)
    start = time.time()
    try:
        record = dict(fn(**jobs[name]))
    except Exception as e:
        with contextlib.suppress(OSError):
            marker.parent.mkdir(parents=True, exist_ok=True)
            marker.write_text(f"{attempt}\n{describe_error(e)}\n{traceback.format_exc()}")
        raise
    record.setdefault("name", name)
    record.setdefault("wall_time_s", time.time() - start)
    record.setdefault("machine", machine_info())
    record.update(extra)
    if "commit" not in record:  # the caller's (run_quality's, taken at its start) else this checkout's
        record["commit"] = git_commit()
    record = jsonable(record)
    if results_dir is not None:
        try:
            write_record(results_dir, name, record)
        except OSError as e:  # no shared filesystem here: the driver writes the reported record
            record["worker_write_error"] = repr(e)
    tune.report({"record": record})


def fit(tuner: Any) -> Any:
    """
    ``tuner.fit()``, where Ctrl-C raises ``KeyboardInterrupt`` as everywhere else in the tools (Tune's
    own handler would end the run and return, leaving unfinished trials to tell from failed ones); the
    experiment state Tune saved as it went lets the next call restore it.
    """
    previous = os.environ.get("TUNE_DISABLE_SIGINT_HANDLER")
    os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = "1"
    try:
        return tuner.fit()
    finally:
        if previous is None:
            os.environ.pop("TUNE_DISABLE_SIGINT_HANDLER")
        else:
            os.environ["TUNE_DISABLE_SIGINT_HANDLER"] = previous


def _pending_trials(experiment: Path) -> set[str] | None:
    """:return: the job names of a stored experiment's trials that did not finish, or None (none stored)."""
    from ray import tune

    if not tune.Tuner.can_restore(str(experiment)):
        return None
    try:
        trials = tune.ExperimentAnalysis(str(experiment)).trials
    except (OSError, ValueError, KeyError):  # an unreadable experiment state: start a new one
        return None
    return {t.config.get("name") for t in trials if t.status != "TERMINATED"}


def run_on_ray(
    fn: Callable[..., Mapping[str, Any]],
    runs: Sequence[RayRun],
    results_dir: str | Path,
    ray_address: str | None = None,
    num_cpus: int | None = None,
    cpus_per_run: float = 1.0,
    gpus_per_run: float = 0.0,
    max_retries: int = 1,
    worker_writes: bool = True,
    env_vars: Mapping[str, str] | None = None,
    extra: Mapping[str, Any] | None = None,
    max_runs: int | None = None,
    skip_finished: bool = True,
    verbose: int = 1,
    ray_init_kwargs: Mapping[str, Any] | None = None,
    experiment_dir: str | Path | None = None,
) -> SweepReport:
    """
    Run named jobs as Ray Tune trials, skipping those already finished, and collect their records.

    :param fn: job function; importable in the workers (a module-level function: Ray pickles it)
    :param runs: the jobs, with unique names
    :param results_dir: the driver's results folder (made absolute: the workers get the same path)
    :param ray_address: cluster address (None: ``RAY_ADDRESS``, else start Ray locally)
    :param num_cpus: CPUs of a local Ray instance (None: all cores)
    :param cpus_per_run: CPUs Tune reserves per job (also the job's torch threads)
    :param gpus_per_run: GPUs Tune reserves per job
    :param max_retries: restarts of a job whose worker died (``FailureConfig(max_failures=...)``); a job
        that raised is not run again within the call
    :param worker_writes: also write the result file from the worker (False: only the driver writes)
    :param env_vars: environment of the jobs (default: the driver's :data:`FORWARDED_ENV` variables)
    :param extra: fields added to every record (e.g. the git commit)
    :param max_runs: run at most this many unfinished jobs
    :param skip_finished: skip the jobs whose result file exists (False: run every job)
    :param verbose: 0 quiet, 1 one line per finished or failed job, 2 Tune's own output too
    :param ray_init_kwargs: further ``ray.init`` arguments (when this call starts Ray)
    :param experiment_dir: the Tune experiment's folder (default: ``<results_dir>/.tune/sweep``)
    :return: the report
    """
    check_unique_names(runs)
    results_dir = Path(results_dir).resolve()
    results_dir.mkdir(parents=True, exist_ok=True)
    report = SweepReport(results_dir=results_dir)
    todo = []
    for run in runs:
        if skip_finished and (results_dir / f"{run.name}.json").is_file():
            report.skipped.append(run.name)
        else:
            todo.append(run)
    if max_runs is not None:
        todo = todo[: max(0, max_runs)]
    if report.skipped:
        _log(f"{len(report.skipped)} run(s) already finished in {results_dir}: skipped", verbose)
    if not todo:
        return report

    ray = import_ray()
    from ray import tune

    started = init_ray(ray_address, num_cpus, verbose=verbose, **dict(ray_init_kwargs or {}))
    experiment = Path(experiment_dir).resolve() if experiment_dir else results_dir / ".tune" / "sweep"
    trainable = tune.with_resources(
        tune.with_parameters(
            _run_trial,
            fn=fn,
            jobs={run.name: run.kwargs for run in todo},
            results_dir=str(results_dir) if worker_writes else None,
            env_vars=dict(default_env_vars() if env_vars is None else env_vars),
            num_threads=max(1, int(cpus_per_run)),
            extra=dict(extra or {}),
            attempt=uuid.uuid4().hex,  # a new call runs again the jobs that raised in an earlier one
        ),
        {"cpu": cpus_per_run, "gpu": gpus_per_run},
    )

    class Progress(tune.Callback):
        """A line as each run ends (Tune reports the results only when the whole grid has ended)."""

        def __init__(self) -> None:
            self.said: set[str] = set()

        def on_trial_complete(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
            record = (trial.last_result or {}).get("record")
            if record is not None:
                self.said.add(trial.config["name"])
                _log(f"done {trial.config['name']}{_summary(record)}", verbose)

        def on_trial_error(self, iteration: int, trials: list, trial: Any, **info: Any) -> None:
            _log(f"FAILED {trial.config['name']} (its error is listed at the end)", verbose)

    progress = Progress()
    try:
        if _pending_trials(experiment) == {run.name for run in todo}:
            _log(f"continuing the stopped sweep in {experiment} (Tuner.restore)", verbose)
            tuner = tune.Tuner.restore(str(experiment), trainable, resume_errored=True)
        else:
            shutil.rmtree(experiment, ignore_errors=True)
            tuner = tune.Tuner(
                trainable,
                param_space={"name": tune.grid_search([run.name for run in todo])},
                tune_config=tune.TuneConfig(reuse_actors=False),  # every job in a fresh process
                run_config=tune.RunConfig(
                    name=experiment.name,
                    storage_path=str(experiment.parent),
                    failure_config=tune.FailureConfig(max_failures=max_retries),
                    verbose=0 if verbose < 2 else 1,
                    callbacks=[progress, *numbers_only_tensorboard()],
                ),
            )
        cpus = ray.cluster_resources().get("CPU", 0)
        _log(f"submitted {len(todo)} run(s) to Ray Tune ({cpus:g} CPUs)", verbose)
        results = fit(tuner)
    finally:
        if started:
            ray.shutdown()
    pending = {run.name for run in todo}
    for result in results:  # the workers wrote their records already (shared disk); the driver's copy
        name = result.config["name"]
        record = (result.metrics or {}).get("record")
        if name not in pending:
            continue
        if result.error is None and record is not None:
            write_record(results_dir, name, record)
            (results_dir / f"{name}.failed.txt").unlink(missing_ok=True)
            report.finished.append(name)
            report.records[name] = record
            if name not in progress.said:  # a restored sweep's runs have no progress lines
                _log(f"done {name}{_summary(record)}", verbose)
        elif result.error is not None:
            report.failed[name] = describe_error(result.error)
            (results_dir / f"{name}.failed.txt").write_text(f"{name}\n{_ANSI.sub('', str(result.error))}\n")
            _log(f"FAILED {name}: {report.failed[name]}", verbose)
    for name in sorted(pending - set(report.finished) - set(report.failed)):  # no record, no error
        report.failed[name] = f"ended without a record (see the Tune experiment in {experiment})"
    return report


def numbers_only_tensorboard() -> list:
    """
    Ray Tune's TensorBoard logger, given only the record's numbers (``ray/tune/record/final_score``,
    ``.../steps_per_second``, ...), as a one-element list, or none without tensorboardX. Tune adds its
    own logger otherwise, which tries every list of the record as a histogram: the evaluation curve and
    the list of dicts beside it fail, and each sweep warned "You are trying to log an invalid value".
    """
    from ray.tune.logger import TBXLoggerCallback
    from ray.tune.utils import flatten_dict

    class NumbersOnly(TBXLoggerCallback):
        def log_trial_result(self, iteration: int, trial: Any, result: dict) -> None:
            flat = flatten_dict(result, delimiter="/")
            numbers = {key: value for key, value in flat.items() if not isinstance(value, (list, tuple))}
            super().log_trial_result(iteration, trial, numbers)

    try:
        return [NumbersOnly()]
    except ImportError:  # Tune then warns that tensorboardX is missing, as without this logger
        return []


def check_unique_names(runs: Sequence[RayRun]) -> None:
    """Refuse runs that share a name: their result files (``<name>.json``) would overwrite each other."""
    names = [run.name for run in runs]
    duplicates = sorted({name for name in names if names.count(name) > 1})
    if duplicates:
        raise UserError(f"run names must be unique, repeated: {', '.join(duplicates)}")


def _summary(record: Mapping[str, Any]) -> str:
    parts = []
    if isinstance(record.get("final_score"), (int, float)):
        parts.append(f"final score {record['final_score']:.1f}")
    if isinstance(record.get("steps_per_second"), (int, float)):
        parts.append(f"{record['steps_per_second']:.1f} steps/s")
    if isinstance(record.get("wall_time_s"), (int, float)):
        parts.append(f"{record['wall_time_s']:.0f} s")
    return f": {', '.join(parts)}" if parts else ""


def print_report(report: SweepReport, total: int) -> None:
    """Print the sweep's last lines: counts, then every failed run with its error."""
    print(
        f"{len(report.finished)} finished, {len(report.skipped)} skipped (already done), "
        f"{len(report.failed)} failed, of {total} run(s); results in {report.results_dir}"
    )
    for name, error in report.failed.items():
        print(f"  failed: {name}: {error}")
    if report.failed:
        print("  rerun the same command to retry the failed runs (finished runs are skipped)")
