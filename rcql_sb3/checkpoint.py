"""Resumable training checkpoints: everything a stopped offline run needs to go on as if never stopped.

SB3's ``CheckpointCallback`` saves the model (with its optimizers); continuing from it reseeds the
random generators, refits the stored Q from the current critics and restarts the evaluation history, so
the continued run differs from one that was never stopped. A :class:`TrainingCheckpoint` also holds the
rest of the training state:

- the model with all optimizers (``model.zip``: actor, critics and targets, π_ψ and π_β', the
  entropy coefficient, the step counters and, with ``relax_log_c="auto"``, the current log C);
- the buffer's stored Q values (the optimality weights are recomputed from them exactly);
- the torch, NumPy and Python random states, and those of the evaluation env;
- the evaluation callback's history (``evaluations.npz`` is rewritten from it) and its call count;
- the rows of ``progress.csv`` so far, and ``best_model.zip`` if there is one,

so a checkpoint is self-contained: a run resumes from it even where its run folder is gone (a fresh
checkout). :class:`TrainingCheckpointCallback` writes one every ``save_freq`` gradient steps into
``<checkpoint_dir>/step-<N>/`` (complete or absent: written beside, then renamed) and keeps only the
newest; :func:`latest_checkpoint` finds it; ``rcql-train --checkpoint-dir`` and the benchmark runners
resume from it.

A stop between two checkpoints loses the steps since the last one. To lose none, send
:data:`~rcql_sb3.stop_signal.STOP_SIGNAL` (``SIGUSR1``; batch schedulers send it ahead of a stop, e.g.
SLURM's ``--signal=USR1@60``) to a process inside
:func:`~rcql_sb3.stop_signal.stop_signal_checkpoints` (``rcql-train`` and the
benchmark runners are): a checkpointed training then writes a checkpoint at its next gradient step
(after that step's evaluation, if it has one) and stops with :class:`CheckpointStop`, a
``KeyboardInterrupt``; outside such a training (pre-training, setting up, after the last step) the
signal interrupts at once, as Ctrl-C does.
"""

from __future__ import annotations

import csv
import io
import json
import os
import pickle
import random
import shutil
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.logger import CSVOutputFormat, Logger

from rcql_sb3.checkpoint_errors import CheckpointError
from rcql_sb3.evaluation import save_evaluations
from rcql_sb3.stop_signal import StopRequests

MODEL_FILE = "model.zip"
STATE_FILE = "state.pt"
META_FILE = "meta.json"
BEST_MODEL_FILE = "best_model.zip"

# EvalCallback (and NormalizedEvalCallback) attributes that make up its history
_EVAL_ATTRS = (
    "evaluations_timesteps",
    "evaluations_results",
    "evaluations_length",
    "evaluations_successes",
    "evaluations_normalized",
    "evaluations_x_positions",
    "best_mean_reward",
    "last_mean_reward",
    "best_normalized_score",
    "last_normalized_score",
    "_last_eval_timestep",
    "n_calls",
)


def rng_state() -> dict[str, Any]:
    """:return: the torch (CPU and CUDA), NumPy and Python global random states."""
    state = {"torch": th.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if th.cuda.is_available() and th.cuda.is_initialized():
        state["cuda"] = th.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    """Restore what :func:`rng_state` returned."""
    th.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and th.cuda.is_available():
        th.cuda.set_rng_state_all(state["cuda"])


def _env_states(eval_env: Any) -> dict[str, Any]:
    """The random state of each sub-env of a VecEnv (episode starts), and its pending reset seeds."""
    envs = getattr(eval_env, "envs", None) or []
    return {
        "np_random": [env.unwrapped.np_random.bit_generator.state for env in envs],
        "seeds": list(getattr(eval_env, "_seeds", [])),
    }


def _set_env_states(eval_env: Any, state: dict[str, Any]) -> None:
    envs = getattr(eval_env, "envs", None) or []
    if len(envs) != len(state["np_random"]):
        raise ValueError(
            f"the checkpoint has {len(state['np_random'])} evaluation envs, this run {len(envs)}: "
            "resume with the same evaluation settings"
        )
    for env, bit_state in zip(envs, state["np_random"], strict=True):
        env.unwrapped.np_random.bit_generator.state = bit_state
    if hasattr(eval_env, "_seeds"):
        eval_env._seeds = list(state["seeds"])


def _csv_format(logger: Logger) -> CSVOutputFormat | None:
    return next((f for f in logger.output_formats if isinstance(f, CSVOutputFormat)), None)


def _progress_rows(logger: Logger) -> list[list[str]]:
    """The rows (header first) that the logger's ``progress.csv`` holds now."""
    fmt = _csv_format(logger)
    if fmt is None:
        return []
    fmt.file.flush()
    with open(fmt.file.name, newline="") as f:
        return [row for row in csv.reader(f)]


def _restore_progress(logger: Logger, rows: list[list[str]]) -> None:
    """Write ``rows`` back into the logger's fresh ``progress.csv`` and make its writer continue them."""
    fmt = _csv_format(logger)
    if fmt is None or not rows:
        return
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerows(rows)
    fmt.file.seek(0)
    fmt.file.truncate()
    fmt.file.write(buffer.getvalue())
    fmt.file.flush()
    # SB3's writer rewrites the header (and pads old rows) when new keys appear: start from these keys
    fmt.keys = list(rows[0])


def damaged(path: Path, problem: str) -> CheckpointError:
    """:return: the error for the checkpoint folder ``path``, whose ``problem`` is said in a few words."""
    return CheckpointError(
        f"the checkpoint {path} is damaged ({problem}): delete that folder to resume from the checkpoint "
        f"before it, if any, or the whole {path.parent} to start over"
    )


def _sound_zip(path: Path) -> str | None:
    """:return: what is wrong with the zip archive ``path`` (model.zip; torch's state.pt is one), or None."""
    if not path.is_file():
        return f"no {path.name}"
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()  # reads every member and checks its CRC
    except (zipfile.BadZipFile, OSError, EOFError) as e:
        return f"{path.name} is not a readable zip archive: {e}"
    return f"{path.name} has a corrupt member {bad!r}" if bad is not None else None


@dataclass
class TrainingCheckpoint:
    """
    One checkpoint folder (``<checkpoint_dir>/step-<N>/``).

    :param path: the folder
    :param step: the gradient step it was taken at (``model.num_timesteps``)
    :param meta: what :class:`TrainingCheckpointCallback` recorded about the run (``run_name``, ...)
    """

    path: Path
    step: int
    meta: dict[str, Any]

    @property
    def model_path(self) -> Path:
        return self.path / MODEL_FILE

    def check(self) -> None:
        """
        :raises CheckpointError: where ``model.zip`` or ``state.pt`` is missing, cut or corrupt (both are
            zip archives, checked member by member), naming the folder and what to delete
        """
        for name in (MODEL_FILE, STATE_FILE):
            problem = _sound_zip(self.path / name)
            if problem is not None:
                raise damaged(self.path, problem)

    def restore(self, model: Any, eval_callback: EvalCallback | None = None) -> None:
        """
        Put the saved training state into a model loaded from :attr:`model_path` (``Algo.load(...,
        dataset=...)``) and its new evaluation callback, after the logger is set and right before
        ``learn(..., reset_num_timesteps=False)``: the random states are restored last, so nothing done
        while setting up the resumed run draws from them.

        :param model: the loaded model, with its dataset and logger
        :param eval_callback: the run's evaluation callback (its env must be built like the first one's)
        :raises ValueError: before anything is changed, where the model has no logger yet
        :raises CheckpointError: before anything is changed, where ``state.pt`` cannot be read or is of
            another step than ``model.zip``
        """
        if getattr(model, "_logger", None) is None:  # SB3 sets it in learn(); the progress rows go into it
            raise ValueError(
                "TrainingCheckpoint.restore puts the checkpoint's progress.csv rows into the model's logger, "
                "and the model has none yet: call model.set_logger(stable_baselines3.common.logger."
                "configure(folder, ['csv', ...])) first, then restore, then learn(..., "
                "reset_num_timesteps=False)."
            )
        try:
            state = th.load(self.path / STATE_FILE, weights_only=False)
        except (OSError, EOFError, RuntimeError, pickle.UnpicklingError) as e:
            raise damaged(self.path, f"{STATE_FILE} cannot be read: {e}") from e
        if state["num_timesteps"] != model.num_timesteps:
            raise damaged(
                self.path, f"model.zip is at step {model.num_timesteps}, state.pt at {state['num_timesteps']}"
            )
        buffer = model.replay_buffer
        if state.get("stored_q") is not None:
            buffer.set_stored_q(
                state["stored_q"], temperature=state["weight_temperature"], clip=state["weight_clip"]
            )
        _restore_progress(model.logger, state["progress"])
        if eval_callback is not None and state.get("eval") is not None:
            for key, value in state["eval"].items():
                setattr(eval_callback, key, value)
            _set_env_states(eval_callback.eval_env, state["eval_env"])
            save_evaluations(eval_callback)  # evaluations.npz as it was at the checkpoint
            best = self.path / BEST_MODEL_FILE
            if best.is_file() and eval_callback.best_model_save_path is not None:
                os.makedirs(eval_callback.best_model_save_path, exist_ok=True)
                shutil.copyfile(best, Path(eval_callback.best_model_save_path) / BEST_MODEL_FILE)
        set_rng_state(state["rng"])


def latest_checkpoint(checkpoint_dir: str | Path, check: bool = True) -> TrainingCheckpoint | None:
    """
    :param checkpoint_dir: a folder written by :class:`TrainingCheckpointCallback`
    :param check: check the newest one's model and state (:meth:`TrainingCheckpoint.check`); False for
        a reader of its meta alone (a progress report)
    :return: its newest complete checkpoint, or None (no folder, or nothing complete in it)
    :raises CheckpointError: for a checkpoint whose ``meta.json`` cannot be read, or a newest one whose
        model or state is missing or corrupt: e.g. a partial copy
    """
    root = Path(checkpoint_dir)
    if not root.is_dir():
        return None
    found = []
    for path in root.glob("step-*"):
        meta_path = path / META_FILE  # written last: a folder without it is incomplete
        if path.is_dir() and meta_path.is_file():
            try:
                meta = json.loads(meta_path.read_text())
                step = int(meta["step"])
            except (OSError, ValueError, KeyError, TypeError) as e:
                raise damaged(path, f"{META_FILE} cannot be read: {type(e).__name__}: {e}") from e
            found.append(TrainingCheckpoint(path, step, meta))
    if not found:
        return None
    newest = max(found, key=lambda c: c.step)
    if check:
        newest.check()
    return newest


class CheckpointStop(KeyboardInterrupt):
    """
    A checkpointed training stopped by :data:`STOP_SIGNAL`, right after writing the checkpoint of the
    step it stopped at (a ``KeyboardInterrupt``, so that whatever handles Ctrl-C handles it).

    :param checkpoint: the checkpoint written at the stop; resuming from it loses no step
    """

    def __init__(self, checkpoint: TrainingCheckpoint) -> None:
        super().__init__(f"stopped by a signal at step {checkpoint.step}, checkpoint {checkpoint.path}")
        self.checkpoint = checkpoint


class TrainingCheckpointCallback(BaseCallback):
    """
    Every ``save_freq`` gradient steps, write a :class:`TrainingCheckpoint` and delete the older ones.

    Add it after the evaluation callback, so that a checkpoint taken at an evaluation step holds that
    evaluation. Inside :func:`stop_signal_checkpoints`, :data:`STOP_SIGNAL` makes it write one at the
    next step and stop the training with :class:`CheckpointStop`.

    :param checkpoint_dir: folder of the checkpoints (created)
    :param save_freq: gradient steps between checkpoints (counted by ``model.num_timesteps``, so a
        resumed run keeps the schedule)
    :param eval_callback: the run's evaluation callback, whose history and env state are saved
    :param meta: extra JSON-serialisable facts to keep with each checkpoint (e.g. the run folder's name)
    :param prior_train_time: seconds of ``learn`` before this stretch (a resumed run's earlier ones);
        each checkpoint records the total as ``train_time_s``
    :param verbose: 1: print a line per checkpoint
    """

    def __init__(
        self,
        checkpoint_dir: str | Path,
        save_freq: int,
        eval_callback: EvalCallback | None = None,
        meta: dict[str, Any] | None = None,
        prior_train_time: float = 0.0,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        self.stop_requested = False
        self.prior_train_time = prior_train_time
        self._start = time.perf_counter()
        if save_freq < 1:
            raise ValueError(f"save_freq must be >= 1, got {save_freq}")
        self.checkpoint_dir = Path(checkpoint_dir)
        self.save_freq = save_freq
        self.eval_callback = eval_callback
        self.meta = dict(meta or {})

    def _init_callback(self) -> None:
        # learn() sets the callbacks up before any pre-training of the behavior policy: the clock starts
        # here, so that a stretch's train_time_s counts that pre-training as run_training's does
        self._start = time.perf_counter()
        # a new learn(): nothing of one that raised, or of a stop, is left
        StopRequests.end_training()
        StopRequests.stopping = False

    def _on_training_start(self) -> None:
        self.stop_requested = False
        StopRequests.training = self

    def _on_training_end(self) -> None:
        if StopRequests.training is self:
            StopRequests.end_training()

    def _on_step(self) -> bool:
        if self.model.num_timesteps % self.save_freq == 0 or self.stop_requested:
            checkpoint = self.save()
            if self.stop_requested:
                StopRequests.stopping = True
                self._on_training_end()
                raise CheckpointStop(checkpoint)
        return True

    def save(self) -> TrainingCheckpoint:
        """Write a checkpoint of the current state now; :return: it."""
        model = self.model
        step = int(model.num_timesteps)
        final = self.checkpoint_dir / f"step-{step}"
        tmp = self.checkpoint_dir / f".step-{step}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        model.save(tmp / MODEL_FILE)
        buffer = model.replay_buffer
        state: dict[str, Any] = {
            "num_timesteps": step,
            "rng": rng_state(),
            "progress": _progress_rows(model.logger),
            "stored_q": buffer.stored_q.copy() if getattr(buffer, "has_stored_q", False) else None,
            "weight_temperature": getattr(buffer, "weight_temperature", None),
            "weight_clip": getattr(buffer, "weight_clip", None),
            "eval": None,
        }
        callback = self.eval_callback
        if callback is not None:
            state["eval"] = {key: getattr(callback, key) for key in _EVAL_ATTRS if hasattr(callback, key)}
            state["eval_env"] = _env_states(callback.eval_env)
            best = Path(callback.best_model_save_path or "") / BEST_MODEL_FILE
            if callback.best_model_save_path is not None and best.is_file():
                shutil.copyfile(best, tmp / BEST_MODEL_FILE)
        th.save(state, tmp / STATE_FILE)
        train_time = self.prior_train_time + time.perf_counter() - self._start
        # the writer's pid: what a stop waits for (benchmarks/campaign.py --stop) before killing it
        meta = {**self.meta, "step": step, "train_time_s": train_time, "pid": os.getpid()}
        (tmp / META_FILE).write_text(json.dumps(meta, indent=2))
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        # the older checkpoints, and the half-written ones of a run killed while writing (any step)
        for old in [*self.checkpoint_dir.glob("step-*"), *self.checkpoint_dir.glob(".step-*.tmp")]:
            if old != final:
                shutil.rmtree(old, ignore_errors=True)
        if self.verbose >= 1:
            print(f"Saved a resumable checkpoint at step {step} to {final}")
        return TrainingCheckpoint(final, step, meta)
