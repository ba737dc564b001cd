"""``python -m rcql_sb3.sweep`` / ``rcql-sweep``: grids of offline runs and Optuna searches, on Ray.

A grid YAML names datasets, algorithms, seeds and parameter lists; their cartesian product is a list
of runs, each one Ray Tune trial that calls :func:`rcql_sb3.experiment.run_training` in the worker
(:mod:`rcql_sb3.experiment.runner`). Without an address Ray starts on this machine's cores; with
``--ray-address`` (or ``RAY_ADDRESS``) the same command runs on an existing cluster (``ray start --head``
first)::

    rcql-sweep sweeps/example.yml                        # local Ray, all cores
    rcql-sweep sweeps/table1.yml --ray-address auto      # a running cluster
    rcql-sweep sweeps/example.yml --dry-run              # list the runs, run nothing

Each run writes ``<results>/<name>.json`` from the worker (a shared filesystem) and returns the same
record to the driver, which writes it into its own ``--results`` folder (no shared filesystem needed).
A failed or killed run is reported by name with its error and leaves ``<name>.failed.txt``; the other
runs go on. Rerunning the command skips the runs whose ``.json`` exists and retries the failed ones.

``--optimize`` searches hyperparameters the way rl-zoo does: an Optuna study (``--n-trials``,
``--storage sqlite:///study.db``, ``--study-name``), each trial one offline run scored by the normalized
return of its final evaluation; the best parameters are printed as a ``zoo_configs`` YAML block. With
one seed per trial it is a Ray Tune search (``OptunaSearch``, a median/ASHA scheduler on the evaluation
score, :mod:`rcql_sb3.experiment.tune_search`); with several seeds per trial it runs on Optuna's
storage itself (:mod:`rcql_sb3.experiment.study`), in Ray workers with ``--n-jobs`` > 1.

Ray and Optuna are optional (``pip install "rcql-sb3[ray]"``, ``"rcql-sb3[optuna]"``): nothing
imports them until a command needs them.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rcql_sb3.cli.common import CLIError, NoteRepeated, OneLineArgumentParser, run_cli, terminate_as_interrupt
from rcql_sb3.experiment.algos import ALGOS
from rcql_sb3.experiment.config import parse_params, resolve_run
from rcql_sb3.experiment.errors import USER_ERRORS, UserError
from rcql_sb3.experiment.grid import AlgoEntry, Grid, read_grid, run_grid_cell
from rcql_sb3.experiment.run import check_run_flags
from rcql_sb3.experiment.runner import (
    check_unique_names,
    import_ray,
    install_shipped_datasets,
    print_report,
    run_on_ray,
)
from rcql_sb3.experiment.search import import_optuna
from rcql_sb3.experiment.study import describe_study, optimize_grid, study_settings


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
        "-params", "--hyperparams", nargs="+", default=None, metavar="KEY:VALUE", action=NoteRepeated,
        help="overrides of every run (over the file's hyperparams), as rcql-train's -params",
    )  # fmt: skip
    parser.add_argument("--eval-freq", type=int, default=None, help="evaluate every N gradient steps")
    parser.add_argument(
        "--checkpoint-freq", type=int, default=None,
        help="gradient steps between a grid run's resumable checkpoints, in <results>/checkpoints/<run> "
        "(default: the file's, else 10000; 0: none): a stopped sweep's runs resume from them",
    )  # fmt: skip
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
    opt.add_argument(
        "--n-trials", type=int, default=None,
        help="trials to run (default: 20, or with --max-trials as many as the study lacks)",
    )  # fmt: skip
    opt.add_argument("--n-jobs", type=int, default=1, help="parallel trials, as Ray workers (default: 1)")
    opt.add_argument("--storage", default=None, help="Optuna storage, e.g. sqlite:///study.db (shared study)")
    opt.add_argument("--study-name", default=None, help="study name (default: <algo>-<task>)")
    opt.add_argument("--sampler", choices=["tpe", "random"], default="tpe", help="sampler (default: tpe)")
    opt.add_argument(
        "--pruner",
        choices=["median", "halving", "none"],
        default=None,
        help="(default: median; none with several seeds per trial, which are not pruned)",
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
            if grid.algos and not args.optimize:  # "only this label": a run the file lacks is no filter
                labels = ", ".join(e.label for e in grid.algos)
                raise CLIError(
                    f"grid {grid.name} has no algorithm label '{args.algo}': its labels are {labels}"
                )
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
    keys = (
        "eval_episodes",
        "device",
        "cpus_per_run",
        "gpus_per_run",
        "results",
        "log_folder",
        "checkpoint_freq",
    )
    for key in keys:
        if getattr(args, key) is not None:
            setattr(grid, key, getattr(args, key))
    return grid


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``rcql-sweep`` / ``python -m rcql_sb3.sweep``."""
    parser = build_parser()

    def run(args: argparse.Namespace) -> int:
        grid = _grid_from_args(args)
        if args.minari_path:
            os.environ["MINARI_DATASETS_PATH"] = str(Path(args.minari_path).resolve())
        if args.optimize:
            with terminate_as_interrupt():  # a killed study's trial is retried with its finished seeds
                return _run_optimize(args, grid)
        results = Path(grid.results or Path("sweeps") / "results" / grid.name)
        runs = grid.runs(grid.log_folder or Path("logs") / "sweeps" / grid.name, results / "checkpoints")
        check_runs(runs, dataset_env_ids(grid.datasets))  # --dry-run checks what the real run does
        local = args.ray_address is None  # the runs start on this machine: so must their datasets be here
        if args.dry_run:
            if local:
                check_local_datasets(grid.datasets, refuse=False)
            for r in runs:
                done = (results / f"{r.name}.json").is_file()
                print(f"{r.name}{'  (finished: skipped)' if done else ''}")
            print(f"{len(runs)} run(s) of {grid.n_timesteps} steps; results in {results.resolve()}")
            return 0
        import_ray()  # fail before anything is written when Ray is missing
        if local:
            check_local_datasets(grid.datasets)
        install_shipped_datasets(grid.datasets)
        with terminate_as_interrupt():  # as Ctrl-C: Ray is shut down, the finished runs' records kept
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
        drop_finished_checkpoints(runs, results)
        print_report(report, len(runs))
        return 1 if report.failed else 0

    return run_cli(parser, run, argv)


def check_runs(runs: Sequence[Any], env_ids: dict[str, str | None] | None = None) -> None:
    """
    Refuse, before Ray starts, a run that every worker would reject: repeated run names, flags that
    cannot work (``device``, ``eval_episodes``), and hyperparameters as the worker resolves them, the
    config entry (``conf_file``) under the grid's values.

    :param runs: the grid's runs
    :param env_ids: each dataset's env id where it is known here (the config's second lookup key, as
        the worker finds it; :func:`dataset_env_ids`)
    """
    check_unique_names(runs)
    env_ids = env_ids or {}
    for run in runs:
        k = run.kwargs
        check_resolves(
            f"run {run.name}",
            k["algo"],
            k["dataset"],
            env_ids.get(k["dataset"]),
            k["seed"],
            k.get("conf_file"),
            k["hyperparams"],
            k["n_timesteps"],
            k["eval_freq"],
            k["eval_episodes"],
            k.get("device", "cpu"),
        )


def check_resolves(
    label: str,
    algo: str,
    dataset: str,
    env_id: str | None,
    seed: int | None,
    conf_file: str | None,
    hyperparams: dict[str, Any],
    n_timesteps: int,
    eval_freq: int,
    eval_episodes: int,
    device: str,
) -> None:
    """
    Refuse one run's flags and hyperparameters as its worker resolves them (the config entry under
    ``hyperparams``), before Ray starts: what :func:`check_runs` does for each run of a grid and
    :func:`check_study` for every trial of a study.

    :param label: what the error names first (``run <name>``, ``study <name>``)
    :param algo: ``rcql``, ``cql`` or ``bc``
    :param dataset: the dataset's id
    :param env_id: its env's id where known here (the config's second lookup key), else None
    :param seed: the run's seed
    :param conf_file: the config file (None: ``zoo_configs/<algo>.yml``)
    :param hyperparams: the values set over the config entry
    :param n_timesteps: gradient steps
    :param eval_freq: gradient steps between evaluations
    :param eval_episodes: episodes per evaluation
    :param device: torch device
    :raises UserError: ``<label>: <what is wrong>``
    """
    try:
        check_run_flags(algo, eval_freq, eval_episodes, device, None)
        resolve_run(algo, dataset, env_id, seed, conf_file, dict(hyperparams), n_timesteps)
    except USER_ERRORS as e:
        raise UserError(f"{label}: {e}") from e


def check_study(settings: Any) -> None:
    """
    Refuse, before a study is made or Ray starts, what every trial would reject: the flags, and the fixed
    hyperparameters (``-params``, the grid file's) as a trial resolves them under the config entry. The
    sampled ones were checked against the hyperparameter table with the search space.

    :param settings: the study's :class:`~rcql_sb3.experiment.study.StudySettings`
    """
    check_resolves(
        f"study {settings.study_name}",
        settings.algo,
        settings.dataset,
        settings.env or dataset_env_ids([settings.dataset])[settings.dataset],
        settings.seed,
        settings.conf_file,
        settings.fixed,
        settings.n_timesteps,
        settings.eval_freq,
        settings.eval_episodes,
        settings.device,
    )


def dataset_env_ids(datasets: Sequence[str]) -> dict[str, str | None]:
    """
    :param datasets: the grid's dataset ids (or folders)
    :return: the id of the env each was collected in where its metadata is on this machine
        (:func:`rcql_sb3.data.dataset_env_id`), else None
    """
    from rcql_sb3.data import dataset_env_id

    return {dataset: dataset_env_id(dataset) for dataset in datasets}


def drop_finished_checkpoints(runs: Sequence[Any], results: Path) -> None:
    """Remove the checkpoints of the runs whose record is written (a stopped run resumes from its own)."""
    for run in runs:
        folder = run.kwargs.get("checkpoint_dir")
        if folder and (results / f"{run.name}.json").is_file():
            shutil.rmtree(folder, ignore_errors=True)


def check_local_datasets(datasets: Sequence[str], refuse: bool = True) -> None:
    """
    Refuse, before Ray starts, a dataset that is neither in the local Minari root nor shipped.

    :param datasets: the grid's datasets
    :param refuse: False (``--dry-run``, which needs no datasets): a note per missing dataset instead
    """
    from rcql_sb3.data.minari_io import is_local, shipped_dataset_path

    for dataset in datasets:
        if not (is_local(dataset) or shipped_dataset_path(dataset) is not None or Path(dataset).is_dir()):
            where = f"dataset {dataset} is not in the local Minari root (MINARI_DATASETS_PATH)"
            if refuse:
                raise UserError(f"{where}: `minari download {dataset}` first, or pass --minari-path")
            print(
                f"note: {where}: its runs would be refused here (not with --ray-address on a cluster "
                "that has it)"
            )


def _run_optimize(args: argparse.Namespace, grid: Grid) -> int:
    if not args.dry_run:
        import_optuna()
    if args.ray_address is None:  # trials start on this machine: before a study is made or Ray starts
        check_local_datasets(grid.datasets, refuse=not args.dry_run)
    settings = study_settings(
        grid,
        study_name=args.study_name,
        storage=args.storage,
        sampler=args.sampler,
        pruner=args.pruner,
        n_startup_trials=args.n_startup_trials,
        seed=args.seed,
        score=args.score,
        verbose=max(0, args.verbose - 1),
    )
    check_study(settings)
    if settings.seeds and settings.records_dir is None:
        print(
            "note: no --results: the trials' runs keep no records or checkpoints (a stopped trial restarts)"
        )
    if settings.storage is None:
        print("note: no --storage: the study lives in memory and ends with this process")
    if args.dry_run:
        describe_study(settings)
        return 0
    n_trials = args.n_trials
    if n_trials is None:  # --max-trials alone: the study's shortfall (optimize_grid caps by it)
        n_trials = 20 if args.max_trials is None else args.max_trials
    optimize_grid(
        settings,
        n_trials,
        n_jobs=args.n_jobs,
        ray_address=args.ray_address,
        max_trials=args.max_trials,
        enqueue_defaults=args.enqueue_defaults,
        num_cpus=args.num_cpus,
        cpus_per_run=grid.cpus_per_run,
        gpus_per_run=grid.gpus_per_run,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
