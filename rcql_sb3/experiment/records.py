"""The benchmark's JSON record of a run (``benchmarks/run_quality.py``'s format, which
``benchmarks/make_results.py`` tabulates), and how records are written."""

from __future__ import annotations

import json
import os
import platform
import socket
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from rcql_sb3.hardware import cpu_model


def machine_info() -> dict[str, Any]:
    """
    :return: where a run ran: platform, CPU count, torch, host name and the CPU model (steps/s
        differ between machines of one kind: the VMs of this project have been 2.0 and 2.6 GHz Xeons).
    """
    import torch as th

    return {
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "cpu": cpu_model(),
        "torch": th.__version__,
        "hostname": socket.gethostname(),
    }


def git_commit(package: str | Path | None = None) -> str | None:
    """
    The commit of the code that runs: the git checkout holding this ``rcql_sb3`` package, not the
    working directory's (a long run started from one checkout with the package of a frozen worktree on
    ``PYTHONPATH`` records the worktree's commit). ``-dirty`` is appended when the package's tracked
    files differ from that commit.

    :param package: the ``rcql_sb3`` folder to ask about (default: this one), e.g. the one a child
        process imported
    :return: the short commit, or None when the package is not in a git checkout (a pip install).
    """
    import subprocess

    package = Path(__file__).resolve().parents[1] if package is None else Path(package).resolve()
    git = ["git", "-C", str(package.parent)]
    try:
        out = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
        if out.returncode != 0 or not out.stdout.strip():
            return None
        status = [*git, "status", "--porcelain", "--untracked-files=no", "--", package.name]
        changed = subprocess.run(status, capture_output=True, text=True)
    except OSError:
        return None
    return out.stdout.strip() + ("-dirty" if changed.stdout.strip() else "")


def json_values(params: Mapping[str, Any]) -> dict[str, Any]:
    """:return: ``params``, flat, with every value JSON cannot hold as its text (``str``)."""
    return {k: v if isinstance(v, (int, float, str, bool, type(None))) else str(v) for k, v in params.items()}


def episode_ends(evaluations: Mapping[str, Any]) -> dict[str, list[float]]:
    """
    :param evaluations: an ``evaluations.npz`` (as ``np.load`` opens it)
    :return: per evaluation, the mean episode length and, where the env reported it (MuJoCo's
        locomotion envs), the mean ``x_position`` the episodes ended at: how far the body got
    """
    ends = {"mean_episode_lengths": evaluations["ep_lengths"].mean(axis=1).tolist()}
    if "x_positions" in evaluations:
        ends["mean_x_positions"] = evaluations["x_positions"].mean(axis=1).tolist()
    return ends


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


def run_record(
    result: Mapping[str, Any], label: str, algo: str, overrides: Mapping[str, Any]
) -> dict[str, Any]:
    """
    The benchmark record of a finished run.

    :param result: what :func:`rcql_sb3.experiment.run.run_training` returned
    :param label: the algorithm's name in the grid (``record["algo"]``)
    :param algo: ``rcql``, ``cql`` or ``bc`` (``record["config"]``)
    :param overrides: the run's hyperparameter overrides
    :return: the record (``final_score`` is the last evaluation's mean normalized score, ``last3_score``
        the mean of the last three, both None without reference scores)
    """
    record: dict[str, Any] = {
        "algo": label,
        "config": algo,
        "overrides": dict(overrides),
        "task": result["dataset"],
        "env_id": result["env_id"],
        "seed": result["seed"],
        "budget": result["n_timesteps"],
        "timesteps": [],
        "mean_returns": [],
        "mean_episode_lengths": [],
        "normalized_scores": None,
        "final_score": None,
        "last3_score": None,
        "best_score": result["best_normalized_score"],
        "hyperparams": result["hyperparams"],
        "resolved_hyperparams": result.get("resolved_hyperparams"),
        "train_time_s": result["train_time_s"],
        "steps_per_second": result["steps_per_second"],
        "resumed_from": result.get("resumed_from"),
        "stretches": result.get("stretches"),
        "run_path": result["run_path"],
        "model_path": result["model_path"],
    }
    if result["evaluations_path"]:
        with np.load(result["evaluations_path"]) as evaluations:
            record["timesteps"] = evaluations["timesteps"].tolist()
            record["mean_returns"] = evaluations["results"].mean(axis=1).tolist()
            record.update(episode_ends(evaluations))
            if "normalized_scores" in evaluations:
                scores = evaluations["normalized_scores"].mean(axis=1)
                record.update(
                    normalized_scores=scores.tolist(),
                    final_score=float(scores[-1]),
                    last3_score=float(np.mean(scores[-3:])),
                )
    return record


def write_timing_record(
    path: str | Path, results: list[dict], started: float, load_at_start: tuple[float, ...], **settings: Any
) -> dict[str, Any]:
    """
    Write a timing benchmark's JSON (``benchmarks/bench_*.py``): its settings, where it ran, how long.

    :param path: the JSON file
    :param results: the benchmark's rows
    :param started: ``time.perf_counter()`` at the benchmark's start
    :param load_at_start: ``os.getloadavg()`` at the start (timings beside other runs are noisier)
    :param settings: the benchmark's own settings (steps, rounds, task, ...)
    :return: the record written
    """
    record = {
        **settings,
        "commit": git_commit(),  # the checkout of the rcql_sb3 that runs
        "cpu": cpu_model(),
        "cpus": os.cpu_count(),
        "load_average_at_start": list(load_at_start),
        "wall_s": time.perf_counter() - started,
        "results": results,
    }
    Path(path).write_text(json.dumps(record, indent=2))
    return record
