"""The fine-tuning phase of a run (``rcql-train --finetune-steps N``): ``RCQL.finetune`` after the
offline training, with the config entry's ``finetune:`` block, written to ``<run>/finetune/`` (timesteps:
env steps)."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from rcql_sb3.experiment.callbacks import evaluation_summary, make_eval_callback


def run_finetune(
    model: Any,
    n_steps: int,
    finetune_kwargs: dict[str, Any],
    path: Path,
    task: str,
    make_eval_env: Callable[[], Any],
    make_logger: Callable[[Path], Any],
    seed: int | None = 0,
    eval_freq: int = 5000,
    eval_episodes: int = 10,
    save_freq: int = -1,
    progress: bool = False,
    verbose: int = 1,
    save_replay_buffer: bool = False,
    checkpoint_dir: Path | None = None,
    checkpoint_freq: int = 10_000,
    resume: Any = None,
    meta: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """
    Fine-tune an offline-trained model online for ``n_steps`` env steps and write ``path/<task>.zip``,
    ``evaluations.npz``, ``best_model.zip``, ``progress.csv`` and checkpoints (timesteps: env steps).

    :param model: the trained RCQL / CQL model (its env is stepped)
    :param n_steps: env steps
    :param finetune_kwargs: further arguments of ``finetune`` (the config's ``finetune:`` block)
    :param path: the folder of the fine-tuning phase
    :param task: the run's task name (the model file's name)
    :param make_eval_env: returns a fresh evaluation env
    :param make_logger: returns the SB3 logger writing into a folder
    :param seed: seed of the evaluation env
    :param eval_freq: evaluate every this many env steps (<= 0: never)
    :param eval_episodes: episodes per evaluation
    :param save_freq: checkpoint every this many env steps (<= 0: never)
    :param progress: show a progress bar
    :param verbose: 0 silent, 1 info
    :param save_replay_buffer: also write the online buffer as ``path/replay_buffer.pkl`` (at the end, on
        an interrupt, and with each ``save_freq`` checkpoint, as rl-zoo's ``--save-replay-buffer``):
        ``load_replay_buffer`` continues from it, ``rcql-collect --from-replay-buffer`` makes it a dataset
    :param checkpoint_dir: write a resumable checkpoint of the fine-tuning here every ``checkpoint_freq``
        env steps (:class:`~rcql_sb3.checkpoint.FinetuneCheckpointCallback`; None: none)
    :param checkpoint_freq: env steps between resumable checkpoints
    :param resume: a fine-tuning checkpoint (:class:`~rcql_sb3.checkpoint.TrainingCheckpoint`) to go on
        from; ``model`` must be the one loaded from it, with the run's env. ``path`` is then the stopped
        fine-tuning's folder (made again if it is gone)
    :param meta: facts to keep in each checkpoint's ``meta.json`` (the run's, as its offline ones keep)
    :return: ``n_timesteps``, ``model_path``, ``replay_buffer_path`` (or None), ``best_model_path``,
        ``evaluations_path``, ``train_time_s`` (a resumed fine-tuning's includes its earlier stretches,
        up to the checkpoint), ``resumed_from`` (the checkpoint's env step, or None),
        ``last_mean_return``, ``last_normalized_score``, ``best_mean_return``, ``best_normalized_score``
    """
    from stable_baselines3.common.callbacks import CheckpointCallback

    from rcql_sb3.checkpoint import FinetuneCheckpointCallback

    path.mkdir(parents=True, exist_ok=resume is not None)
    model.set_logger(make_logger(path))
    callbacks: list[Any] = []
    eval_callback = None
    if eval_freq > 0:
        eval_callback = make_eval_callback(make_eval_env, path, eval_freq, eval_episodes, seed, verbose)
        callbacks.append(eval_callback)
    if save_freq > 0:
        saves = CheckpointCallback(
            save_freq,
            str(path),
            name_prefix="rl_model",
            save_replay_buffer=save_replay_buffer,
            verbose=verbose,
        )
        saves.n_calls = resume.step if resume is not None else 0  # one call per env step: keep the grid
        callbacks.append(saves)
    prior_time = resume.meta.get("train_time_s", 0.0) if resume is not None else 0.0
    if checkpoint_dir is not None:  # after the evaluation: a checkpoint holds its step's evaluation
        callbacks.append(
            FinetuneCheckpointCallback(
                checkpoint_dir, checkpoint_freq, eval_callback, meta, prior_time, verbose
            )
        )
    done = 0
    if resume is not None:
        resume.restore(model, eval_callback)  # last before finetune: it restores the random states
        done = resume.step
    if verbose >= 1:
        again = f", from the checkpoint at env step {done}" if resume is not None else ""
        print(f"fine-tuning online for {n_steps} env steps{again}: {path}")
    model_path = path / f"{task}.zip"
    buffer_path = path / "replay_buffer.pkl" if save_replay_buffer else None

    def save() -> None:
        model.save(model_path)
        if buffer_path is not None and model.online_buffer is not None:
            model.save_replay_buffer(buffer_path)

    start = time.perf_counter()
    try:
        try:
            model.finetune(
                n_steps - done,
                callback=callbacks,
                progress_bar=progress,
                reset_num_timesteps=resume is None,
                **finetune_kwargs,
            )
        finally:  # SB3 ends its callbacks only when learn ends normally: the stop signal is free again
            if checkpoint_dir is not None:
                from rcql_sb3.stop_signal import StopRequests

                StopRequests.end_training()
    except KeyboardInterrupt:
        save()  # the env steps trained so far, as a stopped offline phase keeps its model
        raise
    train_time = time.perf_counter() - start + prior_time
    save()
    result: dict[str, Any] = {
        "n_timesteps": n_steps,
        "model_path": str(model_path),
        "replay_buffer_path": str(buffer_path) if buffer_path is not None else None,
        "train_time_s": train_time,
        "resumed_from": resume.step if resume is not None else None,
    }
    result.update(evaluation_summary(eval_callback, path))
    if verbose >= 1:
        print(f"Fine-tuned {n_steps} env steps in {train_time:.0f} s. Saved model to {model_path}")
    return result
