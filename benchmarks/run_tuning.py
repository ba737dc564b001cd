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

Once a study has its trials, ``python benchmarks/run_tuning.py --write-zoo`` writes its best trial's
values into ``zoo_configs/<algo>.yml`` under the study's dataset and the HalfCheetah dataset of the same
tier (``ZOO_TARGETS``), with a comment naming the study, the trial and its score: the entries the 100k
comparison (``run_quality.py --algos cql rcql``) then runs. Studies short of ``--trials`` complete
trials (a diverged trial counts as one) are left out, and say so.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DATASETS = ["bench/hopper/medium-v0", "bench/hopper/random-v0"]
ALGOS = ["rcql", "cql"]
# Where --write-zoo puts a study's best values: its own dataset, and HalfCheetah's of the same tier. The
# comparison tunes on the two Hopper tiers only (issue 14); HalfCheetah takes the same tier's values, as
# the thesis picks C per kind of data.
ZOO_TARGETS = {
    "bench/hopper/medium-v0": ["bench/hopper/medium-v0", "bench/halfcheetah/medium-v0"],
    "bench/hopper/random-v0": ["bench/hopper/random-v0", "bench/halfcheetah/random-v0"],
}
TUNED_MARK = "# tuned:"


def study_name(algo: str, dataset: str) -> str:
    """``rcql`` + ``bench/hopper/medium-v0`` -> ``rcql-hopper-medium``."""
    return f"{algo}-{dataset.split('/', 1)[1].rsplit('-v', 1)[0].replace('/', '-')}"


def load_study(storage: str, name: str):
    import optuna

    try:
        return optuna.load_study(study_name=name, storage=storage)
    except KeyError:
        return None


def pick_study(storage: str, trials: int, settle: bool = True) -> tuple[str, str] | None:
    """
    :param settle: fail (and so retry) the trials whose worker died before counting; False only reads
    :return: (algo, dataset) of the next trial to run, or None when every study is full
    """
    from rcql_sb3.experiment.search import counted_trials

    for dataset in DATASETS:
        counts = {}
        for algo in ALGOS:
            study = load_study(storage, study_name(algo, dataset))
            counts[algo] = 0 if study is None else counted_trials(study, owned=True, settle=settle)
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
                seeds = {k: round(v, 2) for k, v in t.user_attrs.get("seed_scores", {}).items()}
                line = f"  #{t.number:<3} {t.state.name:<8} {value:>7}  seeds {seeds}  {t.params}"
                if "failed_trial" in t.system_attrs:  # Optuna reruns a dead trial under a new number
                    line += f"  (retry of #{t.system_attrs['failed_trial']})"
                if "fail_note" in t.user_attrs:
                    line += f"  [{t.user_attrs['fail_note']}]"
                print(line)
            done = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
            if done:
                best = max(done, key=lambda t: t.value)
                values = [t.value for t in done]
                print(
                    f"  best #{best.number} {best.value:.2f} of {len(done)} complete (median "
                    f"{statistics.median(values):.2f}, range {min(values):.2f} .. {max(values):.2f}): "
                    f"{best.params}"
                )


def yaml_value(value) -> str:
    """A search value as YAML: floats to four significant digits (the search's resolution is coarser)."""
    import yaml

    if isinstance(value, float):
        value = float(f"{value:.4g}")
    return yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()


def entry_span(lines: list[str], key: str) -> tuple[int, int] | None:
    """:return: (first, end) of the top-level entry ``key`` in a zoo config's lines (end exclusive)."""
    start = next((i for i, line in enumerate(lines) if line.rstrip() == f"{key}:"), None)
    if start is None:
        return None
    end = start + 1
    while end < len(lines) and lines[end].startswith(" "):
        end += 1
    return start, end


def replace_entry(
    text: str, key: str, anchor: str, comment: str, params: dict, searched: tuple[str, ...] = ()
) -> str:
    """
    ``text`` (a zoo config) with the top-level entry ``key`` set to ``<<: *anchor`` plus ``params``.

    The entry's other overrides are kept, its previous tuned values (any of ``searched``) and comment
    replaced; an entry that is missing is appended.

    :param text: the YAML file's text
    :param key: the entry (a dataset id)
    :param anchor: the YAML anchor of the file's default entry (``rcql-default``)
    :param comment: one line saying where the values come from
    :param params: the tuned hyperparameters
    :param searched: every hyperparameter the study searched (a value of an earlier best is dropped)
    :return: the new text
    """
    lines = text.splitlines()
    head = f"{key}:"
    span = entry_span(lines, key)
    if span is None:
        kept, start, end = [], len(lines), len(lines)
    else:
        start, end = span
        kept = [
            line
            for line in lines[start + 1 : end]
            if not line.strip().startswith(TUNED_MARK)
            and line.strip() != f"<<: *{anchor}"
            and line.strip().split(":", 1)[0] not in {*params, *searched}
        ]
    block = [head, f"  {TUNED_MARK} {comment}", f"  <<: *{anchor}"]
    block += [f"  {name}: {yaml_value(value)}" for name, value in params.items()] + kept
    return "\n".join(lines[:start] + block + lines[end:]) + "\n"


def write_zoo(storage: str, trials: int, zoo: Path, write: bool = True) -> list[str]:
    """
    Write every full study's best values into ``zoo/<algo>.yml`` (see ``ZOO_TARGETS``).

    :param storage: the studies' Optuna storage URL
    :param trials: complete trials a study needs before its values are written
    :param zoo: the folder of the zoo configs
    :param write: False: only say what would be written
    :return: one line per study saying what was written, or why not
    """
    import optuna
    import yaml

    said = []
    for dataset in DATASETS:
        for algo in ALGOS:
            name = study_name(algo, dataset)
            study = load_study(storage, name)
            every = [] if study is None else study.get_trials(deepcopy=False)
            done = [t for t in every if t.state == optuna.trial.TrialState.COMPLETE]
            # a trial that diverged (pruned) is one of the study's trials, with no value to pick
            pruned = [t for t in every if t.state == optuna.trial.TrialState.PRUNED]
            if len(done) + len(pruned) < trials or not done:
                diverged = f" (+{len(pruned)} diverged)" if pruned else ""
                said.append(f"{name}: {len(done)}{diverged} of {trials} trials complete, nothing written")
                continue
            best = max(done, key=lambda t: t.value)
            values = [t.value for t in done]
            comment = (
                f"Optuna study {name} (benchmarks/results/tuning/studies.db), trial #{best.number}, the "
                f"best last-3 score of {len(done)} trials: {best.value:.1f} "
                f"(all: {min(values):.1f} to {max(values):.1f})"
            )
            path = zoo / f"{algo}.yml"
            text = path.read_text()
            searched = tuple(sorted({p for t in every for p in t.params}))
            for key in ZOO_TARGETS[dataset]:
                text = replace_entry(text, key, f"{algo}-default", comment, best.params, searched)
            yaml.safe_load(text)  # a file that no longer parses is not written
            if write:
                partial = path.with_suffix(".yml.partial")
                partial.write_text(text)
                partial.replace(path)
            targets = ", ".join(ZOO_TARGETS[dataset])
            said.append(
                f"{name}: trial #{best.number} ({best.value:.1f}) -> {path} [{targets}]: {best.params}"
            )
    return said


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
    parser.add_argument(
        "--write-zoo",
        action="store_true",
        help="write each full study's best values into zoo_configs/ and exit",
    )
    parser.add_argument(
        "--zoo", default=str(ROOT / "zoo_configs"), help="the zoo configs' folder (--write-zoo)"
    )
    args = parser.parse_args()
    results = Path(args.results).resolve()
    results.mkdir(parents=True, exist_ok=True)
    storage = f"sqlite:///{results / 'studies.db'}"
    if args.report:
        report(storage)
        return 0
    if args.write_zoo:
        print("\n".join(write_zoo(storage, args.trials, Path(args.zoo))))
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
    from rcql_sb3.stop_signal import run_stoppable

    # SIGUSR1 (campaign.py --stop): the trial's run checkpoints its next step and stops (retried later)
    sys.exit(run_stoppable(main))
