"""The benchmark's equal-budget tuning of CQL and RCQL (issue 14): four Optuna studies, resumable.

One study per (algorithm, dataset) — RCQL and CQL on bench/hopper/medium-v0 and the D4RL-recipe
bench/hopper/random-v0 — each topped up to ``--trials`` trials (8) of two 10,000-step fp32 runs
(seeds 0 and 1) scored by the mean of their last three evaluations; the first trial of every study
runs the untuned defaults. The search spaces are ``sweeps/tune-rcql.yml`` and ``sweeps/tune-cql.yml``.

Every worker runs one trial at a time, always of the study that has the fewest trials on the first
dataset not yet done, so two workers (one per core) keep both algorithms level:

    nohup python benchmarks/run_tuning.py --minari-path ../shared/minari &   # one per core

The studies live in ``benchmarks/results/tuning/studies.db`` (sqlite, committed) and every run writes
``benchmarks/results/tuning/<study>/trial_<n>_s<seed>.json``. A worker killed mid-trial (a stopped
session) leaves a trial without heartbeat: the next worker marks it failed and reruns it with the same
parameters, reusing the seeds it had finished. ``python benchmarks/run_tuning.py --report`` prints
each study's trials and best values.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DATASETS = ["bench/hopper/medium-v0", "bench/hopper/random-v0"]
ALGOS = ["rcql", "cql"]


def study_name(algo: str, dataset: str) -> str:
    """``rcql`` + ``bench/hopper/medium-v0`` -> ``rcql-hopper-medium``."""
    return f"{algo}-{dataset.split('/', 1)[1].rsplit('-v', 1)[0].replace('/', '-')}"


def load_study(storage: str, name: str):
    import optuna

    try:
        return optuna.load_study(study_name=name, storage=storage)
    except KeyError:
        return None


def pick_study(storage: str, trials: int) -> tuple[str, str] | None:
    """:return: (algo, dataset) of the next trial to run, or None when every study is full."""
    from rcql_sb3.experiment.search import counted_trials

    for dataset in DATASETS:
        counts = {}
        for algo in ALGOS:
            study = load_study(storage, study_name(algo, dataset))
            counts[algo] = 0 if study is None else counted_trials(study)
        open_algos = [a for a in ALGOS if counts[a] < trials]
        if open_algos:
            algo = min(open_algos, key=lambda a: counts[a])
            return algo, dataset
    return None


def report(storage: str) -> None:
    """Print each study's trials (value, seed scores, parameters) and its best trial."""
    import optuna

    for dataset in DATASETS:
        for algo in ALGOS:
            name = study_name(algo, dataset)
            study = load_study(storage, name)
            if study is None:
                print(f"{name}: not started")
                continue
            print(f"{name}:")
            for t in study.get_trials(deepcopy=False):
                value = "" if t.value is None else f"{t.value:7.2f}"
                seeds = t.user_attrs.get("seed_scores", {})
                print(f"  #{t.number:<3} {t.state.name:<8} {value:>7}  seeds {seeds}  {t.params}")
            done = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
            if done:
                best = max(done, key=lambda t: t.value)
                values = sorted(t.value for t in done)
                print(
                    f"  best #{best.number} {best.value:.2f} of {len(done)} complete "
                    f"(range {values[0]:.2f} .. {values[-1]:.2f}): {best.params}"
                )


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--minari-path", default=None, help="folder holding bench/... (e.g. ../shared/minari)"
    )
    parser.add_argument("--results", default=str(HERE / "results" / "tuning"))
    parser.add_argument("--logs", default=str(ROOT / "logs" / "tuning"))
    parser.add_argument("--trials", type=int, default=8, help="trials per study (default: 8)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of this worker")
    parser.add_argument("--max-trials-here", type=int, default=None, help="stop this worker after N trials")
    parser.add_argument("--report", action="store_true", help="print the studies and exit")
    args = parser.parse_args()
    results = Path(args.results).resolve()
    results.mkdir(parents=True, exist_ok=True)
    storage = f"sqlite:///{results / 'studies.db'}"
    if args.report:
        report(storage)
        return 0
    import torch as th

    th.set_num_threads(args.threads)
    from rcql_sb3.experiment import USER_ERRORS
    from rcql_sb3.experiment.grid import read_grid
    from rcql_sb3.experiment.study import optimize_grid, study_settings

    if args.minari_path:
        os.environ["MINARI_DATASETS_PATH"] = str(Path(args.minari_path).resolve())
    ran = 0
    while args.max_trials_here is None or ran < args.max_trials_here:
        picked = pick_study(storage, args.trials)
        if picked is None:
            print("every study has its trials", flush=True)
            break
        algo, dataset = picked
        name = study_name(algo, dataset)
        # what `rcql-sweep sweeps/tune-<algo>.yml --optimize --dataset D --pruner none --score last3
        # --max-trials N --enqueue-defaults --results R/<study> -f LOGS/<study>` runs
        grid = read_grid(ROOT / "sweeps" / f"tune-{algo}.yml")
        grid.datasets = [dataset]
        grid.results = str(results / name)
        grid.log_folder = str(Path(args.logs).resolve() / name)
        print(f"{name}: one trial", flush=True)
        try:
            settings = study_settings(grid, study_name=name, storage=storage, pruner="none", score="last3")
            optimize_grid(settings, 1, max_trials=args.trials, enqueue_defaults=True)
        except USER_ERRORS as e:
            print(f"{name}: {' '.join(str(e).split())}", flush=True)
            return 2
        ran += 1
    return 0


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    # compile=True: inductor builds its kernels in a pool of one process per core by default, which
    # would take the other run's core for the length of the compile
    os.environ.setdefault("TORCHINDUCTOR_COMPILE_THREADS", "1")
    sys.exit(main())
