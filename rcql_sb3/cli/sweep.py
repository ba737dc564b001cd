"""``python -m rcql_sb3.sweep`` / ``rcql-sweep``: grids of offline runs and Optuna searches, on Ray.

A grid YAML names datasets, algorithms, seeds and parameter lists; their cartesian product is a list
of runs, each submitted as one Ray task that calls :func:`rcql_sb3.cli.train.run_training` in the
worker. Without an address Ray starts on this machine's cores; with ``--ray-address`` (or
``RAY_ADDRESS``) the same command runs on an existing cluster (``ray start --head`` first)::

    rcql-sweep sweeps/example.yml                        # local Ray, all cores
    rcql-sweep sweeps/table1.yml --ray-address auto      # a running cluster
    rcql-sweep sweeps/example.yml --dry-run              # list the runs, run nothing

Each run writes ``<results>/<name>.json`` from the worker (a shared filesystem) and returns the same
record to the driver, which writes it into its own ``--results`` folder (no shared filesystem needed).
A failed or killed run is reported by name with its error and leaves ``<name>.failed.txt``; the other
runs go on. Rerunning the command skips the runs whose ``.json`` exists and retries the failed ones.

``--optimize`` searches hyperparameters the way rl-zoo does: an Optuna study (``--n-trials``,
``--storage sqlite:///study.db`` so that several workers join one study, ``--study-name``, a median
pruner on the evaluation score), each trial one offline run scored by the normalized return of its
final evaluation; the best parameters are printed as a ``zoo_configs`` YAML block. With ``--n-jobs``
> 1 or a Ray address the trials run in Ray workers.

Ray and Optuna are optional (``pip install "rcql-sb3[ray]"``, ``"rcql-sb3[optuna]"``): nothing
imports them until a command needs them.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import os
import platform
import re
import socket
import sys
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import yaml

from rcql_sb3.cli.common import CLIError, OneLineArgumentParser, run_cli
from rcql_sb3.experiment import (
    ALGOS,
    get_algo_class,
    parse_params,
    resolve_hyperparams,
    run_training,
    task_name,
)
from rcql_sb3.experiment.run import make_env, open_dataset

RAY_HINT = 'pip install "rcql-sb3[ray]"'
OPTUNA_HINT = 'pip install "rcql-sb3[optuna]"'

# Keys of a grid file; anything else is a typo worth an error rather than a silently ignored setting.
GRID_KEYS = {
    "datasets": "Minari dataset ids",
    "algos": "a list of rcql/cql/bc, or a mapping label -> {algo, hyperparams, grid, datasets}",
    "seeds": "list of ints",
    "n_timesteps": "gradient steps of every run",
    "eval_freq": "evaluate every N gradient steps",
    "n_evaluations": "evaluations per run (sets eval_freq = n_timesteps // n_evaluations)",
    "eval_episodes": "episodes per evaluation",
    "hyperparams": "overrides of zoo_configs for every run",
    "grid": "parameter lists, one run per combination",
    "search_space": "--optimize: parameters to sample (see SEARCH_SPACES)",
    "conf_file": "hyperparameter YAML (default zoo_configs/<algo>.yml)",
    "device": "torch device of the runs",
    "cpus_per_run": "CPUs Ray reserves per run",
    "gpus_per_run": "GPUs Ray reserves per run",
    "results": "results folder",
    "log_folder": "folder of the run folders",
}
ALGO_ENTRY_KEYS = ("algo", "hyperparams", "grid", "datasets")
# Ray colours the tracebacks it forwards; the .failed.txt files are for reading in an editor.
_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def import_ray() -> Any:
    """:return: the ``ray`` module, or a one-line :class:`CLIError` saying how to install it."""
    try:
        import ray
    except ImportError as e:
        raise CLIError(f"sweeps run on Ray, which is not installed: {RAY_HINT}") from e
    return ray


def import_optuna() -> Any:
    """:return: the ``optuna`` module, or a one-line :class:`CLIError` saying how to install it."""
    try:
        import optuna
    except ImportError as e:
        raise CLIError(f"--optimize needs Optuna, which is not installed: {OPTUNA_HINT}") from e
    return optuna


# ----------------------------------------------------------------------------------------------------
# Running named jobs as Ray tasks (shared by the grid, the Optuna workers and benchmarks/run_quality.py)
# ----------------------------------------------------------------------------------------------------


@dataclass
class RayRun:
    """
    One job of a sweep: ``fn(**kwargs)`` in a Ray worker, returning a JSON-serializable record.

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


def machine_info() -> dict[str, Any]:
    """:return: where a run ran, in the keys of ``benchmarks/run_quality.py`` (plus the host name)."""
    import torch as th

    return {
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "torch": th.__version__,
        "hostname": socket.gethostname(),
    }


def git_commit() -> str | None:
    """:return: the short commit of the working directory's checkout (None outside git)."""
    import subprocess

    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    except OSError:
        return None
    return out.stdout.strip() or None


def jsonable(value: Any) -> Any:
    """:return: ``value`` with everything JSON cannot hold (numpy scalars, classes, ...) as str/float."""
    if isinstance(value, Mapping):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, (bool, int, str, type(None))):
        return value
    if isinstance(value, float):
        return value
    if hasattr(value, "item") and callable(value.item):  # numpy / torch scalars
        try:
            return jsonable(value.item())
        except (TypeError, ValueError):
            pass
    return str(value)


def write_record(results_dir: str | Path, name: str, record: Mapping[str, Any]) -> Path:
    """
    Write ``<results_dir>/<name>.json`` atomically (temporary file, then rename), so that a reader,
    or a rerun deciding what to skip, never sees half a file, even with a worker and the driver
    writing the same file on a shared filesystem.

    :param results_dir: folder (created if missing)
    :param name: run name
    :param record: JSON-serializable record
    :return: the file's path
    """
    results_dir = Path(results_dir)
    results_dir.mkdir(parents=True, exist_ok=True)
    path = results_dir / f"{name}.json"
    tmp = results_dir / f".{name}.{socket.gethostname()}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(jsonable(record), indent=2))
    os.replace(tmp, path)
    return path


def _ray_task(
    fn: Callable[..., Mapping[str, Any]],
    name: str,
    kwargs: dict[str, Any],
    results_dir: str | None,
    env_vars: dict[str, str],
    num_threads: int,
    extra: dict[str, Any],
) -> dict[str, Any]:
    """The body of every Ray task: set up the worker process, run ``fn``, write and return its record."""
    # Ray reuses worker processes across tasks and does not forward the driver's environment: set the
    # variables here (the data layer reads MINARI_DATASETS_PATH at call time) rather than through a
    # runtime_env, which also works with the minimal `ray` install, without the runtime-env agent.
    os.environ.update(env_vars)
    import torch as th

    th.set_num_threads(num_threads)  # as many threads as CPUs reserved: no oversubscribed node
    start = time.time()
    record = dict(fn(**kwargs))
    record.setdefault("name", name)
    record.setdefault("wall_time_s", time.time() - start)
    record.setdefault("machine", machine_info())
    record.update(extra)
    record = jsonable(record)
    if results_dir is not None:
        try:
            write_record(results_dir, name, record)
        except OSError as e:  # no shared filesystem here: the driver writes the returned record
            record["worker_write_error"] = repr(e)
    return record


def describe_error(error: BaseException) -> str:
    """:return: one line naming a failed task's error (the worker's exception, not Ray's wrapper)."""
    cause = getattr(error, "cause", None)  # RayTaskError wraps the exception raised in the worker
    error = cause if isinstance(cause, BaseException) else error
    lines = [line for line in _ANSI.sub("", str(error)).strip().splitlines() if line.strip()]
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
    if ray.is_initialized():
        return False
    address = address or os.environ.get("RAY_ADDRESS") or None
    kwargs: dict[str, Any] = {"log_to_driver": verbose > 0, **init_kwargs}
    if address:
        ray.init(address=address, **kwargs)
    else:
        ray.init(num_cpus=num_cpus, **kwargs)
    return True


# The driver's variables that the jobs need, forwarded to the workers: the Minari root and the
# cluster cache (paths, made absolute), and the MuJoCo renderer.
FORWARDED_ENV = {"MINARI_DATASETS_PATH": True, "RCQL_SB3_CACHE_DIR": True, "MUJOCO_GL": False}


def default_env_vars() -> dict[str, str]:
    """:return: the variables of :data:`FORWARDED_ENV` that are set here (paths absolute)."""
    env: dict[str, str] = {}
    for name, is_path in FORWARDED_ENV.items():
        value = os.environ.get(name)
        if value:
            env[name] = str(Path(value).resolve()) if is_path else value
    return env


def _log(message: str, verbose: int) -> None:
    if verbose >= 1:
        print(f"[{time.strftime('%H:%M:%S')}] {message}", flush=True)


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
) -> SweepReport:
    """
    Run named jobs as Ray tasks, skipping those already finished, and collect their result files.

    Each job ``fn(**run.kwargs)`` runs in a worker and returns a record; the worker writes it to
    ``<results_dir>/<name>.json`` (shared filesystem) and returns it, and the driver writes it to its
    own ``results_dir`` as well, so results arrive with or without a shared filesystem. A job that
    raises or whose worker dies is reported (``<name>.failed.txt`` holds the traceback) while the
    others go on; the next call skips every job with a ``.json`` and retries the rest.

    :param fn: job function; importable in the workers (a module-level function: Ray pickles it)
    :param runs: the jobs, with unique names
    :param results_dir: the driver's results folder (made absolute: the workers get the same path)
    :param ray_address: cluster address (None: ``RAY_ADDRESS``, else start Ray locally)
    :param num_cpus: CPUs of a local Ray instance (None: all cores)
    :param cpus_per_run: CPUs Ray reserves per job (also the job's torch threads)
    :param gpus_per_run: GPUs Ray reserves per job
    :param max_retries: Ray resubmits a job whose worker died (killed, node lost) this many times;
        exceptions raised by ``fn`` are not retried (they would fail again the same way)
    :param worker_writes: also write the result file from the worker (False: only the driver writes)
    :param env_vars: environment of the jobs (default: the driver's :data:`FORWARDED_ENV` variables)
    :param extra: fields added to every record (e.g. the git commit)
    :param max_runs: submit at most this many unfinished jobs
    :param skip_finished: skip the jobs whose result file exists (False: run every job)
    :param verbose: 0 quiet, 1 one line per finished or failed job
    :param ray_init_kwargs: further ``ray.init`` arguments (when this call starts Ray)
    :return: the report
    """
    names = [run.name for run in runs]
    duplicates = sorted({name for name in names if names.count(name) > 1})
    if duplicates:
        raise CLIError(f"run names must be unique, repeated: {', '.join(duplicates)}")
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
    started = init_ray(ray_address, num_cpus, verbose=verbose, **dict(ray_init_kwargs or {}))
    env = dict(default_env_vars() if env_vars is None else env_vars)
    worker_dir = str(results_dir) if worker_writes else None
    task = ray.remote(
        num_cpus=cpus_per_run, num_gpus=gpus_per_run, max_retries=max_retries, retry_exceptions=False
    )(_ray_task)
    threads = max(1, math.floor(cpus_per_run))
    pending: dict[Any, RayRun] = {}
    try:
        for run in todo:
            ref = task.options(name=run.name).remote(
                fn, run.name, run.kwargs, worker_dir, env, threads, dict(extra or {})
            )
            pending[ref] = run
        _log(f"submitted {len(todo)} run(s) to Ray ({ray.cluster_resources().get('CPU', 0):g} CPUs)", verbose)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            for ref in ready:
                run = pending.pop(ref)
                failed_path = results_dir / f"{run.name}.failed.txt"
                try:
                    record = ray.get(ref)
                except Exception as e:  # the job raised, its worker died, or it was cancelled
                    report.failed[run.name] = describe_error(e)
                    failed_path.write_text(f"{run.name}\n{_ANSI.sub('', str(e))}\n")
                    _log(f"FAILED {run.name}: {report.failed[run.name]}", verbose)
                    continue
                write_record(results_dir, run.name, record)
                failed_path.unlink(missing_ok=True)
                report.finished.append(run.name)
                report.records[run.name] = record
                _log(f"done {run.name}{_summary(record)}", verbose)
    except KeyboardInterrupt:
        for ref, run in pending.items():
            ray.cancel(ref, force=True)
            report.failed[run.name] = "cancelled (interrupted)"
        _log(f"interrupted: {len(pending)} run(s) cancelled; run the same command again to resume", 1)
        raise
    finally:
        if started:
            ray.shutdown()
    return report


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


# ----------------------------------------------------------------------------------------------------
# Grid files
# ----------------------------------------------------------------------------------------------------


@dataclass
class AlgoEntry:
    """
    One algorithm of a grid.

    :param label: name in run names and records (``rcql``, or e.g. ``rcql-relax-only``)
    :param algo: ``rcql``, ``cql`` or ``bc`` (the ``zoo_configs`` file and class)
    :param hyperparams: fixed overrides of this algorithm's runs
    :param grid: parameter lists of this algorithm only
    :param datasets: restrict this algorithm to these datasets (None: all of the grid's)
    """

    label: str
    algo: str
    hyperparams: dict[str, Any] = field(default_factory=dict)
    grid: dict[str, list[Any]] = field(default_factory=dict)
    datasets: list[str] | None = None


@dataclass
class Grid:
    """A grid file: datasets x algorithms x parameter combinations x seeds (see ``sweeps/*.yml``)."""

    name: str
    datasets: list[str]
    algos: list[AlgoEntry]
    seeds: list[int] = field(default_factory=lambda: [0])
    n_timesteps: int | None = None
    eval_freq: int | None = None
    n_evaluations: int | None = None
    eval_episodes: int = 10
    hyperparams: dict[str, Any] = field(default_factory=dict)
    grid: dict[str, list[Any]] = field(default_factory=dict)
    search_space: dict[str, Any] = field(default_factory=dict)
    # -params of the command line: over the file's hyperparams, also an algorithm's own (as in rl-zoo)
    cli_params: dict[str, Any] = field(default_factory=dict)
    conf_file: str | None = None
    device: str = "cpu"
    cpus_per_run: float = 1.0
    gpus_per_run: float = 0.0
    results: str | None = None
    log_folder: str | None = None

    def resolved_eval_freq(self) -> int:
        """:return: ``eval_freq``, from ``n_evaluations`` when given (every run evaluates at its end too)."""
        if self.n_evaluations:
            return max(1, int(self.n_timesteps or 0) // int(self.n_evaluations))
        return int(self.eval_freq) if self.eval_freq is not None else max(1, int(self.n_timesteps or 0) // 10)

    def runs(self, log_folder: str | Path) -> list[RayRun]:
        """
        :param log_folder: root of the run folders; each run gets ``<log_folder>/<name>/`` so that
            concurrent runs of one task never race for the same ``<task>_<N>`` folder
        :return: the grid's runs, seed-major (the first seed of every cell finishes first)
        """
        if not self.n_timesteps:
            raise CLIError(f"grid {self.name}: give n_timesteps (in the file or with -n)")
        log_root = Path(log_folder).resolve()
        conf = str(Path(self.conf_file).resolve()) if self.conf_file else None
        runs = []
        for seed in self.seeds:
            for dataset in self.datasets:
                for entry in self.algos:
                    if entry.datasets is not None and dataset not in entry.datasets:
                        continue
                    grid = {**self.grid, **entry.grid}
                    swept = sorted(set(grid) & set(self.cli_params))
                    if swept:
                        raise CLIError(f"-params {', '.join(swept)}: swept by the grid of {entry.label}")
                    for values in itertools.product(*grid.values()):
                        point = dict(zip(grid, values, strict=True))
                        name = run_name(entry.label, dataset, seed, point)
                        runs.append(
                            RayRun(
                                name,
                                {
                                    "label": entry.label,
                                    "algo": entry.algo,
                                    "dataset": dataset,
                                    "seed": int(seed),
                                    "n_timesteps": int(self.n_timesteps),
                                    "hyperparams": {
                                        **self.hyperparams,
                                        **entry.hyperparams,
                                        **self.cli_params,
                                        **point,
                                    },
                                    "eval_freq": self.resolved_eval_freq(),
                                    "eval_episodes": int(self.eval_episodes),
                                    "log_folder": str(log_root / name),
                                    "conf_file": conf,
                                    "device": self.device,
                                },
                            )
                        )
        return runs


def _value_slug(value: Any) -> str:
    text = re.sub(r"[^A-Za-z0-9.+-]+", "-", str(value)).strip("-")
    return text or "none"


def run_name(label: str, dataset: str, seed: int, point: Mapping[str, Any] | None = None) -> str:
    """
    :return: ``<label>__<task>[__<key>=<value>,...]__s<seed>``, e.g.
        ``rcql__bench-hopper-medium-v0__cql_alpha=1.0__s0`` (the run_quality.py naming plus the grid point)
    """
    parts = [label, task_name(dataset)]
    if point:
        parts.append(",".join(f"{key}={_value_slug(value)}" for key, value in point.items()))
    return "__".join([*parts, f"s{seed}"])


def _as_list(value: Any, what: str, path: str) -> list[Any]:
    if isinstance(value, (list, tuple)):
        return list(value)
    if value is None:
        raise CLIError(f"{path}: {what} is empty")
    return [value]


def _as_grid(value: Any, what: str, path: str) -> dict[str, list[Any]]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise CLIError(f"{path}: {what} must map parameter names to lists of values")
    grid = {str(k): _as_list(v, f"{what}.{k}", path) for k, v in value.items()}
    empty = [k for k, v in grid.items() if not v]
    if empty:
        raise CLIError(f"{path}: {what}.{empty[0]} has no values")
    return grid


def _as_mapping(value: Any, what: str, path: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise CLIError(f"{path}: {what} must be a mapping of parameter: value")
    return dict(value)


def _parse_algos(value: Any, path: str) -> list[AlgoEntry]:
    if isinstance(value, str):
        value = [value]
    entries = []
    items = (
        value.items() if isinstance(value, Mapping) else ((v, None) for v in _as_list(value, "algos", path))
    )
    for label, spec in items:
        label = str(label)
        spec = {} if spec is None else spec
        if not isinstance(spec, Mapping):
            raise CLIError(f"{path}: algos.{label} must be a mapping with keys {', '.join(ALGO_ENTRY_KEYS)}")
        unknown = set(spec) - set(ALGO_ENTRY_KEYS)
        if unknown:
            raise CLIError(
                f"{path}: unknown key(s) in algos.{label}: {', '.join(sorted(unknown))} "
                f"(known: {', '.join(ALGO_ENTRY_KEYS)})"
            )
        algo = str(spec.get("algo", label))
        if algo not in ALGOS:
            raise CLIError(
                f"{path}: algos.{label}: unknown algorithm '{algo}': use one of {', '.join(ALGOS)}"
            )
        datasets = spec.get("datasets")
        entries.append(
            AlgoEntry(
                label=label,
                algo=algo,
                hyperparams=_as_mapping(spec.get("hyperparams"), f"algos.{label}.hyperparams", path),
                grid=_as_grid(spec.get("grid"), f"algos.{label}.grid", path),
                datasets=None if datasets is None else [str(d) for d in _as_list(datasets, "datasets", path)],
            )
        )
    return entries


def read_grid(path: str | Path) -> Grid:
    """
    Read and check a grid file.

    :param path: YAML file with the keys of :data:`GRID_KEYS`
    :return: the grid
    """
    path = Path(path)
    if not path.is_file():
        raise CLIError(f"grid file {path} not found")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise CLIError(f"cannot parse {path}: {str(e).splitlines()[0]}") from e
    if not isinstance(data, Mapping):
        raise CLIError(f"{path}: a grid file is a mapping with keys {', '.join(GRID_KEYS)}")
    unknown = set(data) - set(GRID_KEYS)
    if unknown:
        raise CLIError(f"{path}: unknown key(s) {', '.join(sorted(unknown))} (known: {', '.join(GRID_KEYS)})")
    p = str(path)
    try:
        return Grid(
            name=path.stem,
            datasets=[str(d) for d in _as_list(data.get("datasets", []), "datasets", p)],
            algos=_parse_algos(data.get("algos", []), p),
            seeds=[int(s) for s in _as_list(data.get("seeds", [0]), "seeds", p)],
            n_timesteps=int(float(data["n_timesteps"])) if data.get("n_timesteps") else None,
            eval_freq=int(data["eval_freq"]) if data.get("eval_freq") is not None else None,
            n_evaluations=int(data["n_evaluations"]) if data.get("n_evaluations") else None,
            eval_episodes=int(data.get("eval_episodes", 10)),
            hyperparams=_as_mapping(data.get("hyperparams"), "hyperparams", p),
            grid=_as_grid(data.get("grid"), "grid", p),
            search_space=_as_mapping(data.get("search_space"), "search_space", p),
            conf_file=data.get("conf_file"),
            device=str(data.get("device", "cpu")),
            cpus_per_run=float(data.get("cpus_per_run", 1.0)),
            gpus_per_run=float(data.get("gpus_per_run", 0.0)),
            results=data.get("results"),
            log_folder=data.get("log_folder"),
        )
    except (TypeError, ValueError) as e:
        raise CLIError(f"{path}: {e}") from e


def run_grid_cell(
    label: str,
    algo: str,
    dataset: str,
    seed: int,
    n_timesteps: int,
    hyperparams: dict[str, Any],
    eval_freq: int,
    eval_episodes: int,
    log_folder: str,
    conf_file: str | None = None,
    device: str = "cpu",
    verbose: int = 0,
) -> dict[str, Any]:
    """
    One run of a grid (in a Ray worker): train, then summarise it in ``benchmarks/run_quality.py``'s
    record format, so that ``benchmarks/make_results.py --results DIR`` tabulates a sweep too.

    :param label: the grid's name of the algorithm (``record["algo"]``)
    :param algo: ``rcql``, ``cql`` or ``bc``
    :param dataset: Minari dataset id
    :param seed: random seed
    :param n_timesteps: gradient steps
    :param hyperparams: overrides of the ``zoo_configs`` entry
    :param eval_freq: evaluate every this many gradient steps (and at the end)
    :param eval_episodes: episodes per evaluation
    :param log_folder: this run's log folder
    :param conf_file: hyperparameter YAML (default ``zoo_configs/<algo>.yml``)
    :param device: torch device
    :param verbose: verbosity of the training run
    :return: the record (``final_score`` is the last evaluation's mean normalized score)
    """
    import numpy as np

    result = run_training(
        algo=algo,
        dataset=dataset,
        n_timesteps=n_timesteps,
        seed=seed,
        log_folder=log_folder,
        hyperparams=dict(hyperparams),
        conf_file=conf_file,
        eval_freq=eval_freq,
        eval_episodes=eval_episodes,
        device=device,
        verbose=verbose,
    )
    record: dict[str, Any] = {
        "algo": label,
        "config": algo,
        "overrides": hyperparams,
        "task": dataset,
        "env_id": result["env_id"],
        "seed": seed,
        "budget": result["n_timesteps"],
        "timesteps": [],
        "mean_returns": [],
        "normalized_scores": None,
        "final_score": None,
        "last3_score": None,
        "best_score": result["best_normalized_score"],
        "hyperparams": result["hyperparams"],
        "train_time_s": result["train_time_s"],
        "steps_per_second": result["steps_per_second"],
        "run_path": result["run_path"],
        "model_path": result["model_path"],
    }
    if result["evaluations_path"]:
        with np.load(result["evaluations_path"]) as evaluations:
            record["timesteps"] = evaluations["timesteps"].tolist()
            record["mean_returns"] = evaluations["results"].mean(axis=1).tolist()
            if "normalized_scores" in evaluations:
                scores = evaluations["normalized_scores"].mean(axis=1)
                record.update(
                    normalized_scores=scores.tolist(),
                    final_score=float(scores[-1]),
                    last3_score=float(np.mean(scores[-3:])),
                )
    return record


# ----------------------------------------------------------------------------------------------------
# Optuna
# ----------------------------------------------------------------------------------------------------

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
                raise CLIError(f"search_space.{name} needs low and high") from e
        else:
            raise CLIError(f"search_space.{name}: use a list of choices or {{type, low, high, log}}")
        if isinstance(spec, Mapping) and "when" in spec:
            if not isinstance(spec["when"], Mapping):
                raise CLIError(f"search_space.{name}.when: give {{parameter: value}}")
            out[name] = (*out[name], dict(spec["when"]))
    return out


def _condition(spec: tuple[Any, ...]) -> Mapping[str, Any] | None:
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
        condition = _condition(spec)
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


def _make_trial_callbacks(trial: Any, eval_env: Any, eval_freq: int, eval_episodes: int, verbose: int) -> Any:
    """The evaluation callback of a trial: reports each score to the trial, stops a pruned one."""
    from stable_baselines3.common.callbacks import BaseCallback

    from rcql_sb3.evaluation import NormalizedEvalCallback

    class ReportToTrial(BaseCallback):
        """Called after each evaluation (``callback_after_eval``): report, and stop if pruned."""

        def __init__(self) -> None:
            super().__init__()
            self.is_pruned = False

        def _on_step(self) -> bool:
            evaluation = self.parent
            trial.report(trial_score(evaluation), evaluation.num_timesteps)
            if trial.should_prune():
                self.is_pruned = True  # rl-zoo's way: stop training here, raise TrialPruned afterwards
                return False
            return True

    class TrialEvalCallback(NormalizedEvalCallback):
        """Writes ``evaluations.npz`` and ``best_model.zip`` into the trial's run folder."""

        def _init_callback(self) -> None:
            run_dir = self.model.logger.get_dir()  # run_training's logger writes into the run folder
            if run_dir:
                self.log_path = os.path.join(run_dir, "evaluations")
                self.best_model_save_path = run_dir
            super()._init_callback()

    return TrialEvalCallback(
        eval_env,
        callback_after_eval=ReportToTrial(),
        n_eval_episodes=eval_episodes,
        eval_freq=eval_freq,
        verbose=verbose,
        evaluate_at_end=True,
    )


def trial_score(evaluation: Any) -> float:
    """:return: the last evaluation's mean normalized score (its mean return without reference scores)."""
    if evaluation.has_reference_scores:
        return float(evaluation.last_normalized_score)
    return float(evaluation.last_mean_reward)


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

    def make_storage(self) -> Any:
        """
        :return: the Optuna storage: ``storage`` with heartbeats for a database URL, so that a trial
            whose process was killed (a stopped session) is marked failed by the next process that
            joins the study and retried with the same parameters (``RetryFailedTrialCallback``)
        """
        optuna = import_optuna()
        if self.storage is None or "://" not in self.storage:
            return self.storage
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            if hasattr(optuna.storages, "RetryHeartbeatStaleTrialCallback"):  # optuna >= 4.9
                retry = {"heartbeat_stale_trial_callback": retry_callback_class()(max_retry=3)}
            else:
                retry = {"failed_trial_callback": retry_callback_class()(max_retry=3)}
            return optuna.storages.RDBStorage(self.storage, heartbeat_interval=60, grace_period=180, **retry)

    def make_study(self, sampler_seed: int | None = None) -> Any:
        """
        :return: the study (created, or loaded from ``storage`` when it exists). A loaded study's
            sampler is seeded with ``seed`` + its number of trials: a process that joins a study to
            add trials would otherwise repeat the first proposals of the one before it
        """
        optuna = import_optuna()
        seed = self.seed if sampler_seed is None else sampler_seed

        def make_sampler(seed: int) -> Any:
            if self.sampler == "random":
                return optuna.samplers.RandomSampler(seed=seed)
            return optuna.samplers.TPESampler(n_startup_trials=self.n_startup_trials, seed=seed)

        if self.pruner == "median":
            # rl-zoo: no pruning before the first third of the budget (early scores say little)
            pruner = optuna.pruners.MedianPruner(
                n_startup_trials=self.n_startup_trials, n_warmup_steps=self.n_timesteps // 3
            )
        elif self.pruner == "halving":
            pruner = optuna.pruners.SuccessiveHalvingPruner(min_resource=1, reduction_factor=4)
        else:
            pruner = optuna.pruners.NopPruner()
        study = optuna.create_study(
            study_name=self.study_name,
            storage=self.make_storage(),
            sampler=make_sampler(seed),
            pruner=pruner,
            direction="maximize",
            load_if_exists=True,
        )
        n_existing = len(study.get_trials(deepcopy=False))
        if n_existing:
            study.sampler = make_sampler(seed + n_existing)
        return study

    def objective(self, trial: Any) -> float:
        """One trial: an offline run with sampled hyperparameters, scored by its final evaluation."""
        if self.seeds is not None:
            return self.multi_seed_objective(trial)
        optuna = import_optuna()
        from stable_baselines3.common.monitor import Monitor
        from stable_baselines3.common.vec_env import DummyVecEnv

        hyperparams = {**self.fixed, **sample_params(trial, self.space, self.fixed)}
        data = open_dataset(self.dataset)
        eval_env = DummyVecEnv([lambda: Monitor(make_env(data, self.env))])
        eval_env.seed(self.seed)
        callback = _make_trial_callbacks(trial, eval_env, self.eval_freq, self.eval_episodes, self.verbose)
        try:
            result = run_training(
                algo=self.algo,
                dataset=self.dataset,
                n_timesteps=self.n_timesteps,
                seed=self.seed,
                log_folder=Path(self.log_folder) / f"trial_{trial.number}",
                hyperparams=hyperparams,
                env=self.env,
                conf_file=self.conf_file,
                eval_freq=0,  # the trial's own evaluation callback evaluates (and prunes)
                device=self.device,
                callbacks=[callback],
                verbose=self.verbose,
            )
        except FloatingPointError as e:
            # sampled hyperparameters can make training diverge: a bad trial, not a broken study
            trial.set_user_attr("error", str(e))
            raise optuna.TrialPruned(f"diverged: {e}") from e
        finally:
            eval_env.close()
        trial.set_user_attr("hyperparams", jsonable(result["hyperparams"]))
        trial.set_user_attr("run_path", result["run_path"])
        if callback.callback.is_pruned:
            raise optuna.TrialPruned()
        return trial_score(callback)

    def multi_seed_objective(self, trial: Any) -> float:
        """
        One trial of several seeds: a run per seed with the sampled hyperparameters, each written as a
        benchmark record; the value is the mean of the runs' ``score``. A retried trial (its process
        was killed) reuses the seeds that its earlier attempts finished.
        """
        optuna = import_optuna()
        hyperparams = {**self.fixed, **sample_params(trial, self.space, self.fixed)}
        scores: dict[str, float] = {}
        trials = {t.number: t for t in trial.study.get_trials(deepcopy=False)}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            history = retry_callback_class().retry_history(trials[trial.number])
        for number in history:
            scores.update(trials[number].user_attrs.get("seed_scores", {}))
        trial.set_user_attr("seed_scores", scores)
        for seed in self.seeds:
            if str(seed) in scores:
                continue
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
                )
            except FloatingPointError as e:
                trial.set_user_attr("error", str(e))
                raise optuna.TrialPruned(f"diverged: {e}") from e
            value = record[f"{self.score}_score"]
            if value is None:
                raise CLIError(f"{self.dataset} has no reference scores: --seeds needs normalized scores")
            if self.records_dir is not None:
                record.update(
                    study=self.study_name,
                    trial=trial.number,
                    params=dict(trial.params),
                    machine=machine_info(),
                    commit=git_commit(),
                )
                write_record(self.records_dir, f"trial_{trial.number:03d}_s{seed}", record)
            scores[str(seed)] = float(value)
            trial.set_user_attr("seed_scores", scores)
            trial.set_user_attr("hyperparams", jsonable(record["hyperparams"]))
        return float(sum(scores[str(seed)] for seed in self.seeds) / len(self.seeds))

    def optimize(self, n_trials: int, sampler_seed: int | None = None, study: Any = None) -> int:
        """
        Run ``n_trials`` trials of the study in this process.

        :param n_trials: trials to run
        :param sampler_seed: seed of this process's sampler (default: ``seed``)
        :param study: the study, if this process has it already
        :return: the number of trials run
        """
        study = self.make_study(sampler_seed) if study is None else study
        fatal: list[BaseException] = []

        def objective(trial: Any) -> float:
            try:
                return self.objective(trial)
            except CLIError as e:  # a user mistake fails every trial the same way: stop the study
                fatal.append(e)
                raise

        def stop_on_fatal(study: Any, trial: Any) -> None:
            if fatal:
                study.stop()

        # other exceptions fail one trial (recorded in the study) and the study goes on
        study.optimize(objective, n_trials=n_trials, catch=(Exception,), callbacks=[stop_on_fatal])
        if fatal:
            raise fatal[0]
        return n_trials


def retry_callback_class() -> type:
    """:return: Optuna's callback that re-enqueues a trial whose heartbeat stopped (renamed in 4.9)."""
    optuna = import_optuna()
    return getattr(optuna.storages, "RetryHeartbeatStaleTrialCallback", None) or (
        optuna.storages.RetryFailedTrialCallback
    )


def counted_trials(study: Any) -> int:
    """
    :return: trials of the study that count towards ``--max-trials``: finished (complete or pruned)
        and running ones, after marking those whose process died as failed (they are retried)
    """
    optuna = import_optuna()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        optuna.storages.fail_stale_trials(study)
    states = (
        optuna.trial.TrialState.COMPLETE,
        optuna.trial.TrialState.PRUNED,
        optuna.trial.TrialState.RUNNING,
    )
    return len(study.get_trials(deepcopy=False, states=states))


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
        condition = _condition(spec)
        if condition and any(params.get(k, config.get(k)) != v for k, v in condition.items()):
            continue
        params[name] = config[name] if name in config else signature[name].default
    return params


def _optimize_task(settings: StudySettings, n_trials: int, worker_index: int) -> dict[str, Any]:
    """A Ray job of ``--optimize``: join the shared study and run this worker's share of the trials."""
    # distinct sampler seeds: workers with one seed would propose the same first trials
    settings.optimize(n_trials, sampler_seed=settings.seed + worker_index)
    return {"worker": worker_index, "n_trials": n_trials}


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
    counts = {}
    for t in study.trials:
        counts[t.state.name.lower()] = counts.get(t.state.name.lower(), 0) + 1
    header = (
        f"# zoo_configs/{algo}.yml entry: best of Optuna study '{study.study_name}', trial {trial.number}, "
        f"score {trial.value:.2f} ({', '.join(f'{n} {s}' for s, n in sorted(counts.items()))})\n"
        f"# sampled: {', '.join(f'{k}={v!r}' for k, v in trial.params.items()) or 'nothing'}\n"
    )
    return header + yaml.safe_dump({dataset: params}, sort_keys=False, default_flow_style=False)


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
    Run an Optuna study, in this process or (``n_jobs`` > 1, or a Ray address) in Ray workers that
    all join the study in ``settings.storage``; then print and save the best parameters.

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
    if use_ray and settings.storage is None:
        # workers are separate processes: they meet in a database, not in this process's memory
        settings = replace(settings, storage=f"sqlite:///{log_folder / (settings.study_name + '.db')}")
        print(f"study storage: {settings.storage} (pass --storage for a database all nodes can reach)")
    study = settings.make_study()  # the driver creates it first so that the workers only load it
    if enqueue_defaults:
        study.enqueue_trial(default_params(settings), skip_if_exists=True)
    if max_trials is not None:
        n_trials = min(n_trials, max(0, max_trials - counted_trials(study)))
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
    optuna = import_optuna()
    done = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE]
    if not done:
        failed = [t for t in study.trials if t.state == optuna.trial.TrialState.FAIL]
        raise CLIError(
            f"no trial of study '{settings.study_name}' completed ({len(study.trials)} trials, "
            f"{len(failed)} failed): see the warnings above"
        )
    block = best_params_block(study, settings.dataset, settings.algo)
    best_path = log_folder / f"{settings.study_name}_best.yml"
    best_path.write_text(block)
    print(f"Number of finished trials: {len(study.trials)}")
    print(f"Best trial: {study.best_trial.number}, value {study.best_value:.2f}; saved to {best_path}")
    print(block, end="")
    return study, block


# ----------------------------------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(
        prog="rcql-sweep",
        description="Run a grid of offline runs (or an Optuna search with --optimize) as Ray tasks.",
    )
    parser.add_argument("grid", nargs="?", default=None, help="grid YAML (see sweeps/*.yml)")
    parser.add_argument("--algo", default=None, help="only this algorithm label (--optimize: the algorithm)")
    parser.add_argument("--dataset", nargs="+", default=None, help="datasets instead of the file's")
    parser.add_argument("-n", "--n-timesteps", type=int, default=None, help="gradient steps of every run")
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="seeds instead of the file's")
    parser.add_argument(
        "-params", "--hyperparams", nargs="+", default=None, metavar="KEY:VALUE",
        help="overrides of every run (over the file's hyperparams), as rcql-train's -params",
    )  # fmt: skip
    parser.add_argument("--eval-freq", type=int, default=None, help="evaluate every N gradient steps")
    parser.add_argument(
        "--n-evaluations", type=int, default=None, help="evaluations per run (sets eval-freq)"
    )
    parser.add_argument("--eval-episodes", type=int, default=None, help="episodes per evaluation")
    parser.add_argument("--device", default=None, help="torch device of the runs (default: cpu)")
    parser.add_argument("--results", default=None, help="results folder (default: sweeps/results/<grid>)")
    parser.add_argument("-f", "--log-folder", default=None, help="run folders (default: logs/sweeps/<grid>)")
    parser.add_argument(
        "--minari-path", default=None, help="Minari root for the workers (MINARI_DATASETS_PATH)"
    )
    parser.add_argument(
        "--ray-address", default=None,
        help="join this Ray cluster ('auto' after `ray start --head`; default: RAY_ADDRESS, else local Ray)",
    )  # fmt: skip
    parser.add_argument(
        "--num-cpus", type=int, default=None, help="CPUs of a local Ray instance (default: all)"
    )
    parser.add_argument("--cpus-per-run", type=float, default=None, help="CPUs reserved per run (default: 1)")
    parser.add_argument("--gpus-per-run", type=float, default=None, help="GPUs reserved per run (default: 0)")
    parser.add_argument(
        "--max-retries", type=int, default=1, help="resubmit a run whose worker died (default: 1)"
    )
    parser.add_argument(
        "--no-worker-write", action="store_true", help="only the driver writes result files (no shared disk)"
    )
    parser.add_argument("--max-runs", type=int, default=None, help="submit at most this many new runs")
    parser.add_argument("--dry-run", action="store_true", help="list the runs and exit")
    opt = parser.add_argument_group("hyperparameter search (rl-zoo's -optimize)")
    opt.add_argument("-optimize", "--optimize", action="store_true", help="run an Optuna study")
    opt.add_argument("--n-trials", type=int, default=20, help="trials to run (default: 20)")
    opt.add_argument("--n-jobs", type=int, default=1, help="parallel trials, as Ray workers (default: 1)")
    opt.add_argument("--storage", default=None, help="Optuna storage, e.g. sqlite:///study.db (shared study)")
    opt.add_argument("--study-name", default=None, help="study name (default: <algo>-<task>)")
    opt.add_argument("--sampler", choices=["tpe", "random"], default="tpe", help="sampler (default: tpe)")
    opt.add_argument(
        "--pruner", choices=["median", "halving", "none"], default="median", help="(default: median)"
    )
    opt.add_argument("--n-startup-trials", type=int, default=5, help="trials before TPE and pruning start")
    opt.add_argument("--seed", type=int, default=0, help="seed of the trials and the sampler (default: 0)")
    opt.add_argument(
        "--score", choices=["final", "last3"], default="final",
        help="a run's score: its last evaluation, or the mean of its last three (default: final)",
    )  # fmt: skip
    opt.add_argument(
        "--max-trials", type=int, default=None,
        help="top the study up to this many trials (finished or running) instead of adding --n-trials",
    )  # fmt: skip
    opt.add_argument(
        "--enqueue-defaults", action="store_true",
        help="the first trial runs the untuned values (zoo config / constructor defaults)",
    )  # fmt: skip
    parser.add_argument("--verbose", type=int, default=1, help="0 quiet, 1 progress lines, 2 run output")
    return parser


def _grid_from_args(args: argparse.Namespace) -> Grid:
    if args.grid is not None:
        grid = read_grid(args.grid)
    elif args.optimize and args.algo and args.dataset:
        grid = Grid(name="optimize", datasets=[], algos=[])
    else:
        raise CLIError("give a grid file (see sweeps/*.yml), or --optimize --algo ALGO --dataset ID")
    if args.dataset:
        grid.datasets = list(args.dataset)
    if args.algo:
        entries = [e for e in grid.algos if e.label == args.algo]
        if not entries:
            if args.algo not in ALGOS:
                raise CLIError(f"unknown algorithm '{args.algo}': use one of {', '.join(ALGOS)}")
            entries = [AlgoEntry(label=args.algo, algo=args.algo)]
        grid.algos = entries
    if not grid.datasets or not grid.algos:
        raise CLIError(f"grid {grid.name}: give datasets and algos")
    if args.n_timesteps is not None:
        grid.n_timesteps = args.n_timesteps
    if args.seeds is not None:
        grid.seeds = list(args.seeds)
    grid.cli_params = parse_params(args.hyperparams)
    if args.eval_freq is not None:
        grid.eval_freq, grid.n_evaluations = args.eval_freq, None
    if args.n_evaluations is not None:
        grid.n_evaluations = args.n_evaluations
    for key in ("eval_episodes", "device", "cpus_per_run", "gpus_per_run", "results", "log_folder"):
        if getattr(args, key) is not None:
            setattr(grid, key, getattr(args, key))
    return grid


def _install_shipped_datasets(datasets: Sequence[str]) -> None:
    # Copy the package's own datasets into the Minari root once, here: runs starting together in
    # several workers of one machine would otherwise all copy the same dataset at the same moment.
    from rcql_sb3.datasets import ensure_dataset

    for dataset in datasets:
        ensure_dataset(dataset)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``rcql-sweep`` / ``python -m rcql_sb3.sweep``."""
    parser = build_parser()

    def run(args: argparse.Namespace) -> int:
        grid = _grid_from_args(args)
        if args.minari_path:
            os.environ["MINARI_DATASETS_PATH"] = str(Path(args.minari_path).resolve())
        if args.optimize:
            return _run_optimize(args, grid)
        runs = grid.runs(grid.log_folder or Path("logs") / "sweeps" / grid.name)
        results = Path(grid.results or Path("sweeps") / "results" / grid.name)
        if args.dry_run:
            for r in runs:
                done = (results / f"{r.name}.json").is_file()
                print(f"{r.name}{'  (finished: skipped)' if done else ''}")
            print(f"{len(runs)} run(s); results in {results.resolve()}")
            return 0
        import_ray()  # fail before anything is written when Ray is missing
        _install_shipped_datasets(grid.datasets)
        report = run_on_ray(
            run_grid_cell,
            runs,
            results,
            ray_address=args.ray_address,
            num_cpus=args.num_cpus,
            cpus_per_run=grid.cpus_per_run,
            gpus_per_run=grid.gpus_per_run,
            max_retries=args.max_retries,
            worker_writes=not args.no_worker_write,
            max_runs=args.max_runs,
            verbose=args.verbose,
        )
        print_report(report, len(runs))
        return 1 if report.failed else 0

    return run_cli(parser, run, argv)


def _run_optimize(args: argparse.Namespace, grid: Grid) -> int:
    if not args.dry_run:
        import_optuna()
    if len(grid.datasets) != 1 or len(grid.algos) != 1:
        raise CLIError("--optimize tunes one algorithm on one dataset: pick them with --algo and --dataset")
    if not grid.n_timesteps:
        raise CLIError("--optimize: give the gradient steps of a trial with -n/--n-timesteps")
    use_ray = args.n_jobs > 1 or bool(args.ray_address or os.environ.get("RAY_ADDRESS"))
    if use_ray:
        import_ray()
    entry, dataset = grid.algos[0], grid.datasets[0]
    space: dict[str, Any] = dict(SEARCH_SPACES[entry.algo])
    space.update(parse_search_space(grid.search_space))
    space = {name: spec for name, spec in space.items() if spec is not None}
    study_name = args.study_name or f"{entry.label}-{task_name(dataset)}"
    settings = StudySettings(
        algo=entry.algo,
        dataset=dataset,
        n_timesteps=int(grid.n_timesteps),
        eval_freq=grid.resolved_eval_freq(),
        eval_episodes=int(grid.eval_episodes),
        fixed={**grid.hyperparams, **entry.hyperparams, **grid.cli_params},
        space=space,
        log_folder=str(grid.log_folder or Path("logs") / "optimize" / study_name),
        study_name=study_name,
        storage=args.storage,
        sampler=args.sampler,
        pruner=args.pruner,
        n_startup_trials=args.n_startup_trials,
        seed=args.seed,
        conf_file=str(Path(grid.conf_file).resolve()) if grid.conf_file else None,
        device=grid.device,
        verbose=max(0, args.verbose - 1),
        # several seeds (file or --seeds): every trial runs each, its value is their mean
        seeds=list(grid.seeds) if len(grid.seeds) > 1 else None,
        score=args.score,
        records_dir=str(Path(grid.results)) if grid.results else None,
    )
    if args.dry_run:
        print(f"study '{study_name}': {entry.algo} on {dataset}, {settings.n_timesteps} steps per trial")
        print(f"fixed: {settings.fixed or 'nothing'}")
        if settings.seeds:
            print(f"seeds per trial: {settings.seeds} (value: mean {settings.score} score)")
        for name, spec in space.items():
            print(f"sampled: {name} {'(fixed)' if name in settings.fixed else spec}")
        return 0
    _install_shipped_datasets([dataset])
    run_optimize(
        settings,
        args.n_trials,
        n_jobs=args.n_jobs,
        ray_address=args.ray_address,
        num_cpus=args.num_cpus,
        cpus_per_run=grid.cpus_per_run,
        gpus_per_run=grid.gpus_per_run,
        max_trials=args.max_trials,
        enqueue_defaults=args.enqueue_defaults,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
