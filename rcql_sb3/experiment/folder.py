"""The rl-zoo-style run folder ``<log_folder>/<algo>/<task>_<N>/``: making it, its config files, its
``FAILED`` and ``INTERRUPTED`` markers, and finding a run's model in it again."""

from __future__ import annotations

import contextlib
import re
import traceback
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import yaml

from rcql_sb3.experiment.config import RunSpec, task_name
from rcql_sb3.experiment.errors import TrainingInterrupted, UserError, interruption_summary

# Written into a run folder when its training raised or was interrupted: the error's first line, then
# the traceback. rcql-evaluate, rcql-plot and the benchmark runner skip such runs.
FAILED_FILE = "FAILED"
# Written instead when the run was stopped (Ctrl-C, SIGTERM) and saved its model so far, as rl_zoo3 does:
# its first line says at which step. Such a run is usable (rcql-evaluate, rcql-plot take it, with a note).
INTERRUPTED_FILE = "INTERRUPTED"


def _first_line(path: Path, empty: str) -> str | None:
    if not path.is_file():
        return None
    lines = path.read_text(errors="replace").splitlines()
    return lines[0].strip() if lines and lines[0].strip() else empty


def run_failure(run_path: str | Path) -> str | None:
    """
    :param run_path: a run folder
    :return: the first line of its ``FAILED`` marker (the error), or None when it has none
    """
    return _first_line(Path(run_path) / FAILED_FILE, "failed")


def run_interruption(run_path: str | Path) -> str | None:
    """
    :param run_path: a run folder
    :return: the first line of its ``INTERRUPTED`` marker (where it stopped), or None when it has none
    """
    return _first_line(Path(run_path) / INTERRUPTED_FILE, "interrupted")


@contextlib.contextmanager
def marks_failure(run_path: str | Path) -> Iterator[None]:
    """
    Write ``run_path/FAILED`` (the error and its traceback) when the block raises or is interrupted,
    then re-raise, so that a half-written run folder is never taken for a finished one; a
    :class:`TrainingInterrupted` (the model so far saved) writes ``run_path/INTERRUPTED`` instead.

    :param run_path: the run folder, already created
    """
    try:
        yield
    except TrainingInterrupted as e:
        with contextlib.suppress(OSError):
            (Path(run_path) / INTERRUPTED_FILE).write_text(f"{' '.join(str(e).split())}\n")
        raise
    except BaseException as e:
        if isinstance(e, KeyboardInterrupt):
            summary = interruption_summary(e, "interrupted (KeyboardInterrupt)")
        else:
            summary = f"{type(e).__name__}: {' '.join(str(e).split())}".rstrip(": ")
        with contextlib.suppress(OSError):  # the original error matters more than the marker
            details = "".join(traceback.format_exception(type(e), e, e.__traceback__))
            (Path(run_path) / FAILED_FILE).write_text(f"{summary}\n\n{details}")
        raise


def get_latest_run_id(log_path: Path, task: str) -> int:
    """:return: the largest ``N`` of the ``<task>_<N>`` folders in ``log_path`` (0 when none), as rl-zoo."""
    run_ids = [0]
    for path in log_path.glob(f"{task}_*"):
        suffix = path.name[len(task) + 1 :]
        if suffix.isdigit():
            run_ids.append(int(suffix))
    return max(run_ids)


def make_run_folder(log_folder: str | Path, spec: RunSpec, resumed_name: str | None = None) -> Path:
    """
    Create the run folder (the next ``<task>_<N>``, or the resumed run's own) and clear a ``FAILED``
    marker a resumed run left.

    :param log_folder: root of the run folders
    :param spec: the run
    :param resumed_name: the folder name of the run a checkpoint resumes (made again if it is gone)
    :return: the run folder
    """
    log_path = Path(log_folder) / spec.algo
    if resumed_name is not None:
        run_path = log_path / resumed_name
    else:
        run_path = log_path / f"{spec.task}_{get_latest_run_id(log_path, spec.task) + 1}"
    try:
        (run_path / spec.task).mkdir(parents=True, exist_ok=resumed_name is not None)
        for marker in (FAILED_FILE, INTERRUPTED_FILE):  # a resumed run is no longer the stopped one
            (run_path / marker).unlink(missing_ok=True)
    except OSError as e:
        raise UserError(
            f"cannot create the run folder {run_path}: {e.strerror or e} (pick another -f)"
        ) from e
    return run_path


def write_run_config(run_path: Path, spec: RunSpec, cli_args: dict[str, Any] | None = None) -> Path:
    """
    Write ``<run>/<task>/config.yml`` (the resolved hyperparameters) and, when given, ``args.yml``.

    :return: the path of ``config.yml``
    """
    config_path = run_path / spec.task / "config.yml"
    with open(config_path, "w") as f:
        yaml.safe_dump(spec.saved_config(), f, sort_keys=False)
    if cli_args is not None:
        with open(run_path / spec.task / "args.yml", "w") as f:
            yaml.safe_dump(cli_args, f, sort_keys=False)
    return config_path


def find_model(
    log_folder: str | Path,
    algo: str,
    dataset: str,
    exp_id: int = 0,
    load_best: bool = False,
    load_checkpoint: int | None = None,
    load_last_checkpoint: bool = False,
) -> Path:
    """
    The model zip of an rl-zoo-style run folder ``<log_folder>/<algo>/<task>_<exp_id>``.

    :param log_folder: root log folder
    :param algo: ``rcql``, ``cql`` or ``bc``
    :param dataset: dataset id of the run
    :param exp_id: run number (0: the latest)
    :param load_best: the best model of the evaluations instead of the final one
    :param load_checkpoint: the checkpoint saved at this many gradient steps
    :param load_last_checkpoint: the checkpoint of the most gradient steps (rl-zoo's
        ``--load-last-checkpoint``; without checkpoints it says so)
    :return: the zip's path. The latest run skips runs marked FAILED, and says so; an interrupted run
        (``INTERRUPTED``: its model is the one trained until the interruption) is taken, with a note.
    """
    task = task_name(dataset)
    log_path = Path(log_folder) / algo
    runs = sorted(
        (int(p.name[len(task) + 1 :]), p)
        for p in log_path.glob(f"{task}_*")
        if p.is_dir() and p.name[len(task) + 1 :].isdigit()
    )
    if not runs:
        raise UserError(f"no run of {algo} on {dataset} in {log_path}: train one, or pass --model PATH.zip")
    if exp_id > 0:
        numbers = [i for i, _ in runs]
        runs = [(i, p) for i, p in runs if i == exp_id]
        if not runs:
            raise UserError(
                f"no run {exp_id} of {algo} on {dataset} in {log_path}: its runs are {numbers} "
                "(--exp-id 0: the latest)"
            )
    if exp_id > 0 and run_failure(runs[0][1]) is not None:
        raise UserError(
            f"run {runs[0][1]} failed ({run_failure(runs[0][1])}; see its FAILED file): "
            "pick another with --exp-id, or train again"
        )
    finished = [p for _, p in runs if run_failure(p) is None]
    for _, p in runs[::-1]:
        if finished and p == finished[-1]:
            break
        print(f"skipping {p}: it failed ({run_failure(p)})")
    if not finished:
        raise UserError(f"every run of {algo} on {dataset} in {log_path} failed (see their FAILED files)")
    run_path = finished[-1]
    if (stopped := run_interruption(run_path)) is not None:
        print(f"note: {run_path} was {stopped}")
    if load_best:
        path, why = run_path / "best_model.zip", "runs save best_model.zip only with evaluation on"
    elif load_checkpoint is not None or load_last_checkpoint:
        named = (re.fullmatch(r"rl_model_(\d+)_steps\.zip", p.name) for p in run_path.iterdir())
        steps = sorted(int(m[1]) for m in named if m)
        if load_last_checkpoint and steps:
            load_checkpoint = steps[-1]
        path = run_path / f"rl_model_{load_checkpoint}_steps.zip"
        why = (
            f"checkpoints there: {', '.join(f'rl_model_{n}_steps.zip' for n in steps)}"
            if steps
            else "runs save checkpoints only with --save-freq"
        )
        if not steps and load_last_checkpoint:
            path = run_path / "rl_model_<steps>_steps.zip"
    else:
        path, why = run_path / f"{task}.zip", "the run has not finished: still training, or it was killed"
    if not path.is_file():
        raise UserError(f"{path} not found ({why})")
    return path
