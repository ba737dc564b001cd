"""``python -m rcql_sb3.plot`` / ``rcql-plot``: learning curves from ``evaluations.npz`` files.

Plots the normalized score (the return where a run has no reference scores) against gradient
steps. Runs of the same algorithm on the same task (``<algo>/<task>_<N>`` folders, i.e. seeds) form
one line: their mean, with a band of ± one standard deviation over the runs.

Example::

    python -m rcql_sb3.plot logs/rcql logs/cql -o curves.png
"""

from __future__ import annotations

import argparse
import re
import sys
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rcql_sb3.cli.common import CLIError, OneLineArgumentParser, run_cli
from rcql_sb3.experiment.folder import run_failure, run_interruption

# where a run's online fine-tuning phase writes (rcql-train --finetune-steps): <run>/finetune/
FINETUNE_FOLDER = "finetune"


def find_evaluations(paths: Sequence[str | Path]) -> list[Path]:
    """
    :param paths: ``evaluations.npz`` files or folders to search recursively; a search leaves out the
        online phase of fine-tuned runs (``<run>/finetune/``, counted in env steps), unless the folder
        searched is such a phase or inside one
    :return: the files found, sorted
    """
    found: set[Path] = set()
    for path in map(Path, paths):
        if path.is_file():
            found.add(path)
        elif path.is_dir():
            found.update(f for f in path.rglob("evaluations.npz") if not is_finetune(f.relative_to(path)))
        else:
            raise CLIError(f"{path} does not exist")
    return sorted(found)


def is_finetune(path: Path) -> bool:
    """:return: whether an ``evaluations.npz`` path lies in a fine-tuning folder (``<run>/finetune/``)."""
    return any(part == FINETUNE_FOLDER or part.startswith(f"{FINETUNE_FOLDER}.") for part in path.parts[:-1])


def group_label(path: Path) -> str:
    """
    The curve a run belongs to: runs that differ only in their seed share it.

    - rl-zoo's layout, ``logs/rcql/bench-hopper-medium-v0_3/evaluations.npz``: ``rcql
      bench-hopper-medium-v0`` (the run number is the seed's place);
    - a sweep's grid run, ``<log folder>/<label>__<task>[__<point>]__s<seed>/rcql/<task>_1/...``: the run
      name without its seed, ``rcql__bench-hopper-medium-v0__cql_alpha=1.0`` (each grid point a curve);
    - a study's trial, ``<log folder>/trial_<n>/s<seed>/rcql/<task>_1/...`` (``trial_<n>/rcql/...`` in a
      single-seed study): ``trial_<n> rcql <task>``;
    - a run's fine-tuning phase, ``<run>/finetune/evaluations.npz``: the run's label and ``fine-tuning``.
    """
    run = path.parent
    if run.name == FINETUNE_FOLDER:  # seeds of one fine-tuned config share a curve too
        return f"{group_label(run.parent / path.name)} fine-tuning"
    task = re.sub(r"_\d+$", "", run.name)
    label = f"{run.parent.name} {task}" if run.parent.name else task
    above = run.parent.parent.name
    if re.fullmatch(r"s\d+", above):
        return f"{run.parent.parent.parent.name} {label}"
    if re.fullmatch(r"trial_\d+", above):  # a single-seed study's trial: its own curve
        return f"{above} {label}"
    if re.search(r"__s\d+$", above):
        return re.sub(r"__s\d+$", "", above)
    return label


def load_curve(path: Path, key: str) -> tuple[np.ndarray, np.ndarray]:
    """:return: (gradient steps, mean over evaluation episodes of ``key``) of one run."""
    with np.load(path) as data:
        if key not in data:
            raise KeyError(key)
        return np.asarray(data["timesteps"]), np.asarray(data[key], dtype=np.float64).mean(axis=1)


def aggregate(curves: Sequence[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """
    Mean and standard deviation over runs, on the steps all runs reached (interpolated where their
    evaluation steps differ).

    :param curves: (steps, values) per run
    :return: steps, mean, std
    """
    steps = curves[0][0]
    last = min(c[0][-1] for c in curves)
    if any(len(c[0]) != len(steps) or np.any(c[0] != steps) for c in curves[1:]):
        steps = steps[steps <= last]
    values = np.stack([np.interp(steps, s, v) for s, v in curves])
    return steps, values.mean(axis=0), values.std(axis=0)


def plot_learning_curves(
    paths: Sequence[str | Path],
    output: str | Path,
    group: bool = True,
    title: str | None = None,
) -> dict[str, Any]:
    """
    Write a PNG of learning curves.

    :param paths: ``evaluations.npz`` files or folders holding them
    :param output: PNG path
    :param group: one line per algorithm and task (mean ± std over runs); False: one line per run
    :param title: figure title
    :return: ``output``, ``metric`` (``normalized_scores`` or ``results``), ``unit`` (the x axis:
        ``gradient steps``, or ``env steps`` for fine-tuning phases only), ``lines``: label -> (steps,
        mean, std, number of runs), and ``skipped``: run folder -> error of the runs left out because
        they are marked FAILED (their curves stop where they broke off), ``interrupted``: run folder ->
        where the runs that are plotted although they were interrupted stopped
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files, skipped, interrupted = [], {}, {}
    for f in find_evaluations(paths):
        failure = run_failure(f.parent)
        if failure is None:
            files.append(f)
            if (stopped := run_interruption(f.parent)) is not None:
                interrupted[str(f.parent)] = stopped
        else:
            skipped[str(f.parent)] = failure
    if not files and skipped:
        raise CLIError(
            f"every run with evaluations under {', '.join(map(str, paths))} failed "
            f"({'; '.join(f'{run}: {why}' for run, why in skipped.items())}): see their FAILED files"
        )
    if not files:
        where = ", ".join(map(str, paths))
        if any(Path(path).is_dir() and any(Path(path).glob("*.json")) for path in paths):
            raise CLIError(
                f"no evaluations.npz under {where}, which holds result records (*.json): rcql-plot reads "
                "run folders, such as a sweep's log folder (logs/sweeps/<grid>)"
            )
        raise CLIError(f"no evaluations.npz under {where}: train with --eval-freq > 0")
    has_scores = []
    for f in files:
        try:
            with np.load(f) as data:
                has_scores.append("normalized_scores" in data)
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
            raise CLIError(
                f"cannot read {f} ({e}): is its run still writing it? Delete it or leave it out"
            ) from e
    key = "normalized_scores" if all(has_scores) else "results"
    groups: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    for f in files:
        label = group_label(f) if group else str(f.parent)
        groups.setdefault(label, []).append(load_curve(f, key))

    fig, ax = plt.subplots(figsize=(7, 4.5))
    lines = {}
    for label, curves in sorted(groups.items()):
        steps, mean, std = aggregate(curves)
        n = len(curves)
        lines[label] = (steps, mean, std, n)
        (line,) = ax.plot(steps, mean, label=f"{label} ({n} run{'s' if n > 1 else ''})")
        if n > 1:
            ax.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.2)
    # the online phase of fine-tuning counts env steps
    unit = "env steps" if all(is_finetune(f.resolve()) for f in files) else "gradient steps"
    ax.set_xlabel(unit)
    ax.set_ylabel("D4RL-normalized score" if key == "normalized_scores" else "episode return")
    ax.grid(alpha=0.3)
    ax.legend(fontsize="small")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output, dpi=120)
    plt.close(fig)
    return {
        "output": str(output),
        "metric": key,
        "unit": unit,
        "lines": lines,
        "skipped": skipped,
        "interrupted": interrupted,
    }


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineArgumentParser(
        prog="rcql-plot", description="Plot learning curves (normalized score vs gradient steps) to a PNG."
    )
    parser.add_argument("paths", nargs="*", help="evaluations.npz files or folders (default: the -f folder)")
    parser.add_argument("-f", "--log-folder", default="logs", help="searched when no paths are given")
    parser.add_argument(
        "-o", "--output", default=None, help="PNG path (default: <first folder>/learning_curves.png)"
    )
    parser.add_argument(
        "--no-group", action="store_true", help="one line per run instead of mean ± std over seeds"
    )
    parser.add_argument("--title", default=None)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``rcql-plot`` / ``python -m rcql_sb3.plot``."""

    def run(args: argparse.Namespace) -> int:
        paths = args.paths or [args.log_folder]
        first = Path(paths[0])
        output = args.output or (first if first.is_dir() else first.parent) / "learning_curves.png"
        result = plot_learning_curves(paths, output, group=not args.no_group, title=args.title)
        for run, failure in result["skipped"].items():
            print(f"skipping {run}: it failed ({failure})")
        for run, where in result["interrupted"].items():
            print(f"note: {run} was {where.split(';')[0]}: its curve stops there")
        for label, (steps, mean, std, n) in result["lines"].items():
            print(
                f"{label}: {n} run(s), last at {int(steps[-1])} {result['unit']}: "
                f"{mean[-1]:.1f} +/- {std[-1]:.1f}"
            )
        print(f"learning curves: {result['output']}")
        return 0

    return run_cli(build_parser(), run, argv)


if __name__ == "__main__":
    sys.exit(main())
