"""Grid files (``sweeps/*.yml``): datasets x algorithms x parameter combinations x seeds, as named runs."""

from __future__ import annotations

import itertools
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from rcql_sb3.experiment.algos import ALGOS
from rcql_sb3.experiment.config import task_name
from rcql_sb3.experiment.errors import UserError, yaml_error
from rcql_sb3.experiment.records import run_record
from rcql_sb3.experiment.run import run_training
from rcql_sb3.experiment.runner import RayRun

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
    "checkpoint_freq": "gradient steps between a run's resumable checkpoints (0: none; default 10000)",
    "cpus_per_run": "CPUs Ray reserves per run",
    "gpus_per_run": "GPUs Ray reserves per run",
    "results": "results folder",
    "log_folder": "folder of the run folders",
}
ALGO_ENTRY_KEYS = ("algo", "hyperparams", "grid", "datasets")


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
    #: a stopped sweep's unfinished runs resume from their last checkpoint (``<results>/checkpoints/<run>``)
    checkpoint_freq: int = 10_000
    cpus_per_run: float = 1.0
    gpus_per_run: float = 0.0
    results: str | None = None
    log_folder: str | None = None

    def resolved_eval_freq(self) -> int:
        """:return: ``eval_freq``, from ``n_evaluations`` when given (every run evaluates at its end too)."""
        if self.n_evaluations:
            return max(1, int(self.n_timesteps or 0) // int(self.n_evaluations))
        return int(self.eval_freq) if self.eval_freq is not None else max(1, int(self.n_timesteps or 0) // 10)

    def runs(self, log_folder: str | Path, checkpoints: str | Path | None = None) -> list[RayRun]:
        """
        :param log_folder: root of the run folders; each run gets ``<log_folder>/<name>/`` so that
            concurrent runs of one task never race for the same ``<task>_<N>`` folder
        :param checkpoints: root of the runs' resumable checkpoints, ``<checkpoints>/<name>/`` every
            ``checkpoint_freq`` steps (None, or ``checkpoint_freq`` 0: none)
        :return: the grid's runs, seed-major (the first seed of every cell finishes first)
        """
        if not self.n_timesteps:
            raise UserError(f"grid {self.name}: give n_timesteps (in the file or with -n)")
        if self.n_timesteps < 0:  # rl-zoo's -n -1 ("the config's") would leave eval_freq without a base
            raise UserError(f"grid {self.name}: n_timesteps must be > 0, got {self.n_timesteps}")
        log_root = Path(log_folder).resolve()
        conf = str(Path(self.conf_file).resolve()) if self.conf_file else None

        def checkpointing(name: str) -> dict[str, Any]:
            if checkpoints is None or self.checkpoint_freq <= 0:
                return {}
            folder = Path(checkpoints).resolve() / name
            return {"checkpoint_dir": str(folder), "checkpoint_freq": int(self.checkpoint_freq)}

        runs = []
        for seed in self.seeds:
            for dataset in self.datasets:
                for entry in self.algos:
                    if entry.datasets is not None and dataset not in entry.datasets:
                        continue
                    grid = {**self.grid, **entry.grid}
                    swept = sorted(set(grid) & set(self.cli_params))
                    if swept:
                        raise UserError(f"-params {', '.join(swept)}: swept by the grid of {entry.label}")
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
                                    **checkpointing(name),
                                },
                            )
                        )
        return runs


def _value_slug(value: Any) -> str:
    # a leading minus is the value's sign: -2.0 and 2.0 are two runs
    text = re.sub(r"[^A-Za-z0-9.+-]+", "-", str(value))
    sign = "-" if text.startswith("-") and len(text) > 1 and (text[1].isdigit() or text[1] == ".") else ""
    text = sign + text[len(sign) :].strip("-")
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
        raise UserError(f"{path}: {what} is empty")
    return [value]


def _as_grid(value: Any, what: str, path: str) -> dict[str, list[Any]]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise UserError(f"{path}: {what} must map parameter names to lists of values")
    grid = {str(k): _as_list(v, f"{what}.{k}", path) for k, v in value.items()}
    empty = [k for k, v in grid.items() if not v]
    if empty:
        raise UserError(f"{path}: {what}.{empty[0]} has no values")
    return grid


def _as_mapping(value: Any, what: str, path: str) -> dict[str, Any]:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise UserError(f"{path}: {what} must be a mapping of parameter: value")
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
            raise UserError(f"{path}: algos.{label} must be a mapping with keys {', '.join(ALGO_ENTRY_KEYS)}")
        unknown = set(spec) - set(ALGO_ENTRY_KEYS)
        if unknown:
            raise UserError(
                f"{path}: unknown key(s) in algos.{label}: {', '.join(sorted(unknown))} "
                f"(known: {', '.join(ALGO_ENTRY_KEYS)})"
            )
        algo = str(spec.get("algo", label))
        if algo not in ALGOS:
            raise UserError(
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
        raise UserError(f"grid file {path} not found")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        raise yaml_error(path, e) from e
    if not isinstance(data, Mapping):
        raise UserError(f"{path}: a grid file is a mapping with keys {', '.join(GRID_KEYS)}")
    unknown = set(data) - set(GRID_KEYS)
    if unknown:
        known = ", ".join(GRID_KEYS)
        raise UserError(f"{path}: unknown key(s) {', '.join(sorted(unknown))} (known: {known})")
    if data.get("eval_freq") is not None and data.get("n_evaluations"):
        # one would silently win over the other
        raise UserError(f"{path}: give eval_freq or n_evaluations, not both")
    p = str(path)

    def number(key: str, convert: Callable[[Any], Any], value: Any) -> Any:
        # Python's own message ("could not convert string to float: 'one'") names no key
        try:
            return convert(value)
        except (TypeError, ValueError):
            raise UserError(f"{path}: {key} must be a number, got {value!r}") from None

    def whole(value: Any) -> int:
        return int(float(value))

    try:
        return Grid(
            name=path.stem,
            datasets=[str(d) for d in _as_list(data.get("datasets", []), "datasets", p)],
            algos=_parse_algos(data.get("algos", []), p),
            seeds=[number("seeds", int, s) for s in _as_list(data.get("seeds", [0]), "seeds", p)],
            n_timesteps=number("n_timesteps", whole, data["n_timesteps"])
            if data.get("n_timesteps")
            else None,
            eval_freq=number("eval_freq", int, data["eval_freq"])
            if data.get("eval_freq") is not None
            else None,
            n_evaluations=number("n_evaluations", int, data["n_evaluations"])
            if data.get("n_evaluations")
            else None,
            eval_episodes=number("eval_episodes", int, data.get("eval_episodes", 10)),
            hyperparams=_as_mapping(data.get("hyperparams"), "hyperparams", p),
            grid=_as_grid(data.get("grid"), "grid", p),
            search_space=_as_mapping(data.get("search_space"), "search_space", p),
            conf_file=data.get("conf_file"),
            device=str(data.get("device", "cpu")),
            checkpoint_freq=number("checkpoint_freq", whole, data.get("checkpoint_freq", 10_000)),
            cpus_per_run=number("cpus_per_run", float, data.get("cpus_per_run", 1.0)),
            gpus_per_run=number("gpus_per_run", float, data.get("gpus_per_run", 0.0)),
            results=data.get("results"),
            log_folder=data.get("log_folder"),
        )
    except (TypeError, ValueError) as e:
        raise UserError(f"{path}: {e}") from e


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
    checkpoint_dir: str | Path | None = None,
    checkpoint_freq: int = 10_000,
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
    :param checkpoint_dir: resumable checkpoints of the run (resumed from when it holds one)
    :param checkpoint_freq: gradient steps between them
    :return: the record (``final_score`` is the last evaluation's mean normalized score)
    """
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
        checkpoint_dir=checkpoint_dir,
        checkpoint_freq=checkpoint_freq,
    )
    return run_record(result, label, algo, hyperparams)
