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
    :return: ``n_timesteps``, ``model_path``, ``replay_buffer_path`` (or None), ``best_model_path``,
        ``evaluations_path``, ``train_time_s``, ``last_mean_return``, ``last_normalized_score``,
        ``best_mean_return``, ``best_normalized_score``
    """
    from stable_baselines3.common.callbacks import CheckpointCallback

    path.mkdir(parents=True, exist_ok=False)
    model.set_logger(make_logger(path))
    callbacks: list[Any] = []
    eval_callback = None
    if eval_freq > 0:
        eval_callback = make_eval_callback(make_eval_env, path, eval_freq, eval_episodes, seed, verbose)
        callbacks.append(eval_callback)
    if save_freq > 0:
        callbacks.append(
            CheckpointCallback(
                save_freq,
                str(path),
                name_prefix="rl_model",
                save_replay_buffer=save_replay_buffer,
                verbose=verbose,
            )
        )
    if verbose >= 1:
        print(f"fine-tuning online for {n_steps} env steps: {path}")
    model_path = path / f"{task}.zip"
    buffer_path = path / "replay_buffer.pkl" if save_replay_buffer else None

    def save() -> None:
        model.save(model_path)
        if buffer_path is not None and model.online_buffer is not None:
            model.save_replay_buffer(buffer_path)

    start = time.perf_counter()
    try:
        model.finetune(n_steps, callback=callbacks, progress_bar=progress, **finetune_kwargs)
    except KeyboardInterrupt:
        save()  # the env steps trained so far, as a stopped offline phase keeps its model
        raise
    train_time = time.perf_counter() - start
    save()
    result: dict[str, Any] = {
        "n_timesteps": n_steps,
        "model_path": str(model_path),
        "replay_buffer_path": str(buffer_path) if buffer_path is not None else None,
        "train_time_s": train_time,
    }
    result.update(evaluation_summary(eval_callback, path))
    if verbose >= 1:
        print(f"Fine-tuned {n_steps} env steps in {train_time:.0f} s. Saved model to {model_path}")
    return result
