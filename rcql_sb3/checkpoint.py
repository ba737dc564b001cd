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

A fine-tuning's checkpoint (:class:`FinetuneCheckpointCallback`, every ``save_freq`` env steps; the
runs of ``rcql-train --finetune-steps`` write theirs into ``<checkpoint_dir>/finetune/``) holds the
online part too: the filled rows of the online buffer (``online_buffer.npz``), SB3's rollout state (the
last observation, the episode counters and statistics), the action space's random state and each
training env's state (its MuJoCo integration state, time-limit count, ``Monitor`` record and random
state), so that a resumed fine-tuning goes on inside the episode it was stopped in. An env whose state
cannot be read (not MuJoCo, or not in a ``DummyVecEnv``) starts a new episode at the resume instead,
with a warning.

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

import copy
import csv
import io
import json
import os
import pickle
import random
import shutil
import time
import warnings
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
ONLINE_BUFFER_FILE = "online_buffer.npz"

# SB3's OffPolicyAlgorithm attributes that say where collect_rollouts is: its load() resets the first
_ROLLOUT_ATTRS = (
    "_last_obs",
    "_last_original_obs",
    "_last_episode_starts",
    "_episode_num",
    "ep_info_buffer",
    "ep_success_buffer",
)
# Monitor's record of the episode under way and of the finished ones; its clock (t_start) is kept as the
# time it has run, so that an episode's "t" counts the stretches' time, not the stop's
_MONITOR_ATTRS = (
    "rewards",
    "needs_reset",
    "episode_returns",
    "episode_lengths",
    "episode_times",
    "total_steps",
)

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


def training_env_state(vec_env: Any) -> list[dict[str, Any]] | None:
    """
    What a fine-tuning's env needs to go on inside its current episode, per sub-env: the MuJoCo
    integration state (positions, velocities, warm start, time), the env's random state, the
    ``TimeLimit`` step count and ``Monitor``'s episode record and clock.

    :param vec_env: the model's training env
    :return: one mapping per sub-env, or None where some state cannot be read: an env that is not a
        MuJoCo one, or a VecEnv whose sub-envs live in other processes
    """
    import gymnasium as gym
    from stable_baselines3.common.monitor import Monitor

    envs = getattr(vec_env, "envs", None)
    if not envs:
        return None
    states = []
    for env in envs:
        physics = _mujoco_state(env.unwrapped)
        if physics is None:
            return None
        state: dict[str, Any] = {"physics": physics, "np_random": env.unwrapped.np_random.bit_generator.state}
        layer = env
        while isinstance(layer, gym.Wrapper):
            if isinstance(layer, gym.wrappers.TimeLimit):
                state["elapsed_steps"] = layer._elapsed_steps
            elif isinstance(layer, Monitor):
                state["monitor"] = {key: copy.deepcopy(getattr(layer, key)) for key in _MONITOR_ATTRS}
                state["monitor_elapsed"] = time.time() - layer.t_start
            layer = layer.env
        states.append(state)
    return states


def _mujoco_state(env: Any) -> np.ndarray | None:
    model, data = getattr(env, "model", None), getattr(env, "data", None)
    try:
        import mujoco
    except ImportError:
        return None
    if not (isinstance(model, mujoco.MjModel) and isinstance(data, mujoco.MjData)):
        return None
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    return state


# the arrays of an SB3 ReplayBuffer (without optimize_memory_usage) that hold its transitions
_BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def save_online_buffer(buffer: Any, path: Path) -> None:
    """
    Write the filled rows of an SB3 ``ReplayBuffer`` and its write position: a pickle of the buffer
    would hold all of its capacity (1M rows, ~110 MB for Hopper, after any number of env steps).
    """
    n = buffer.buffer_size if buffer.full else buffer.pos
    arrays = {name: getattr(buffer, name)[:n] for name in _BUFFER_ARRAYS}
    with open(path, "wb") as f:
        np.savez(f, pos=buffer.pos, full=buffer.full, buffer_size=buffer.buffer_size, **arrays)


def load_online_buffer(path: Path, model: Any) -> Any:
    """:return: the SB3 ``ReplayBuffer`` that :func:`save_online_buffer` wrote, on ``model``'s device."""
    with np.load(path) as saved:
        buffer = model.new_online_buffer(int(saved["buffer_size"]))
        for name in _BUFFER_ARRAYS:
            rows = saved[name]
            getattr(buffer, name)[: len(rows)] = rows
        buffer.pos, buffer.full = int(saved["pos"]), bool(saved["full"])
    return buffer


def set_training_env_state(vec_env: Any, states: list[dict[str, Any]]) -> None:
    """
    Put what :func:`training_env_state` read into a training env built like the saved one's (reset
    here first: the wrappers then allow a step, and a reset seed still pending is used up).
    """
    import gymnasium as gym
    import mujoco
    from stable_baselines3.common.monitor import Monitor

    envs = getattr(vec_env, "envs", None) or []
    if len(envs) != len(states):
        raise ValueError(f"the checkpoint has {len(states)} training envs, this run {len(envs)}")
    vec_env.reset()
    for env, state in zip(envs, states, strict=True):
        inner = env.unwrapped
        mujoco.mj_setState(inner.model, inner.data, state["physics"], mujoco.mjtState.mjSTATE_INTEGRATION)
        inner.np_random.bit_generator.state = state["np_random"]
        layer = env
        while isinstance(layer, gym.Wrapper):
            if isinstance(layer, gym.wrappers.TimeLimit) and "elapsed_steps" in state:
                layer._elapsed_steps = state["elapsed_steps"]
            elif isinstance(layer, Monitor) and "monitor" in state:
                for key, value in state["monitor"].items():
                    setattr(layer, key, copy.deepcopy(value))
                if "monitor_elapsed" in state:  # not in the checkpoints written before it was kept
                    layer.t_start = time.time() - state["monitor_elapsed"]
            layer = layer.env


def _dataset_buffer(model: Any) -> Any:
    """The model's offline dataset, whose stored Q a checkpoint keeps: while fine-tuning, replay_buffer is
    the mixed buffer around it."""
    offline = getattr(model, "offline_buffer", None)
    return offline if offline is not None else model.replay_buffer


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

    @property
    def is_finetune(self) -> bool:
        """Whether a fine-tuning wrote it (:class:`FinetuneCheckpointCallback`; its steps are env steps)."""
        return self.meta.get("phase") == "finetune"

    def check(self) -> None:
        """
        :raises CheckpointError: where ``model.zip`` or ``state.pt`` is missing, cut or corrupt (both are
            zip archives, checked member by member), naming the folder and what to delete
        """
        names = (MODEL_FILE, STATE_FILE, ONLINE_BUFFER_FILE) if self.is_finetune else (MODEL_FILE, STATE_FILE)
        for name in names:  # an .npz is a zip archive too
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
        buffer = _dataset_buffer(model)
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
        if state.get("online") is not None:
            self._restore_online(model, state["online"])
        set_rng_state(state["rng"])

    def _restore_online(self, model: Any, online: dict[str, Any]) -> None:
        """The online buffer, the action space's random state, and the env inside its episode if it can be."""
        model.online_buffer = load_online_buffer(self.path / ONLINE_BUFFER_FILE, model)
        model.action_space.np_random.bit_generator.state = online["action_space"]
        rollout = dict(online["rollout"])
        if online["env"] is not None and model.env is not None:
            set_training_env_state(model.env, online["env"])
        else:  # SB3 resets the env when the fine-tuning goes on: a new episode, from the run's seed
            warnings.warn(
                f"The checkpoint {self.path} holds no state of the fine-tuning's env (it is not a MuJoCo env "
                "in a DummyVecEnv): the resumed fine-tuning starts a new episode where the stopped one was "
                "inside one, so it does not repeat the uninterrupted run exactly.",
                UserWarning,
                stacklevel=2,
            )
            for key in ("_last_obs", "_last_original_obs", "_last_episode_starts"):
                rollout.pop(key)
        for key, value in rollout.items():
            setattr(model, key, value)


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
            self._save_and_maybe_stop()
        return True

    def _save_and_maybe_stop(self) -> None:
        """Write a checkpoint; after a stop request, end the training at it with :class:`CheckpointStop`."""
        checkpoint = self.save()
        if self.stop_requested:
            StopRequests.stopping = True
            self._on_training_end()
            raise CheckpointStop(checkpoint)

    def save(self) -> TrainingCheckpoint:
        """Write a checkpoint of the current state now; :return: it."""
        model = self.model
        step = int(model.num_timesteps)
        final = self.checkpoint_dir / f"step-{step}"
        tmp = self.checkpoint_dir / f".step-{step}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        model.save(tmp / MODEL_FILE)
        buffer = _dataset_buffer(model)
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
        state.update(self._extra_state(tmp))
        th.save(state, tmp / STATE_FILE)
        train_time = self.prior_train_time + time.perf_counter() - self._start
        # the writer's pid: what a stop waits for (benchmarks/campaign.py --stop) before killing it
        meta = {**self.meta, **self.phase, "step": step, "train_time_s": train_time, "pid": os.getpid()}
        (tmp / META_FILE).write_text(json.dumps(meta, indent=2))
        shutil.rmtree(final, ignore_errors=True)
        os.replace(tmp, final)
        # the older checkpoints, and the half-written ones of a run killed while writing (any step)
        for old in [*self.checkpoint_dir.glob("step-*"), *self.checkpoint_dir.glob(".step-*.tmp")]:
            if old != final:
                shutil.rmtree(old, ignore_errors=True)
        if self.verbose >= 1:
            print(f"Saved a resumable checkpoint at {self.step_unit} {step} to {final}")
        return TrainingCheckpoint(final, step, meta)

    #: what the checkpoints' meta says of the phase (none: offline training), and what a step is
    phase: dict[str, str] = {}
    step_unit = "step"

    def _extra_state(self, folder: Path) -> dict[str, Any]:
        """More of the state to keep, written into (or beside, in) the checkpoint's ``folder``."""
        return {}


class FinetuneCheckpointCallback(TrainingCheckpointCallback):
    """
    :class:`TrainingCheckpointCallback` for a fine-tuning (``finetune``): every ``save_freq`` env steps
    (``num_timesteps`` counts them), a checkpoint that holds the online part as well (the module's
    docstring says what), taken at the start of the rollout after that step, once SB3 has stored the
    step and trained on it; the stop signal stops there too. Resume it with
    :meth:`TrainingCheckpoint.restore` on the model loaded from it, with its env, then
    ``finetune(steps left, reset_num_timesteps=False)``.
    """

    phase = {"phase": "finetune"}
    step_unit = "env step"

    def _on_training_start(self) -> None:
        super()._on_training_start()
        self._saved_block = self.model.num_timesteps // self.save_freq

    def _on_step(self) -> bool:
        # After an env step SB3 calls the callbacks before it stores that step and trains on it: the state
        # is whole only at the next rollout's start, where the checkpoint (and a stop) is taken.
        return True

    def _on_rollout_start(self) -> None:
        # a multiple of save_freq passed, not only hit: with n envs num_timesteps moves n at a time
        block = self.model.num_timesteps // self.save_freq
        if block > self._saved_block or self.stop_requested:
            self._saved_block = block
            self._save_and_maybe_stop()

    def _extra_state(self, folder: Path) -> dict[str, Any]:
        model = self.model
        save_online_buffer(model.online_buffer, folder / ONLINE_BUFFER_FILE)
        env_state = training_env_state(model.env)
        return {
            "online": {
                "env": env_state,
                "rollout": {key: copy.deepcopy(getattr(model, key, None)) for key in _ROLLOUT_ATTRS},
                "action_space": model.action_space.np_random.bit_generator.state,
            }
        }
