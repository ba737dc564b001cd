"""The fine-tuning phase of ``rcql-train --finetune-steps N``: ``RCQL.finetune`` after the offline training,
with the config entry's ``finetune:`` block, written to ``<run>/finetune/`` (timesteps: env steps)."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from rcql_sb3.cli.common import CLIError


def resolve_finetune(algo: str, params: dict[str, Any], steps: int | None) -> tuple[int, dict[str, Any]]:
    """
    The fine-tuning of a run: its env steps and the arguments of ``RCQL.finetune`` (the config's
    ``finetune:`` block, whose ``n_timesteps`` applies when ``steps`` is None or < 0).

    :param algo: ``rcql``, ``cql`` or ``bc``
    :param params: the run's hyperparameters
    :param steps: ``--finetune-steps``
    :return: (env steps, 0 for none; keyword arguments of ``finetune``)
    """
    block = params.get("finetune") or {}
    if not isinstance(block, dict):
        raise CLIError(
            f"the config's finetune: entry must be a mapping of finetune() arguments, got {block!r}"
        )
    kwargs = {k: v for k, v in block.items() if k != "n_timesteps"}
    steps = int(steps if steps is not None and steps >= 0 else block.get("n_timesteps", 0))
    if steps > 0 and algo == "bc":
        raise CLIError(
            "BC has no critic to fine-tune online: use --algo rcql or --algo cql with --finetune-steps"
        )
    if steps > 0:
        from rcql_sb3.finetune import FinetuneMixin

        try:  # before the offline training, so a bad block costs nothing
            FinetuneMixin.check_finetune_settings(**kwargs)
        except (TypeError, ValueError) as e:
            raise CLIError(f"bad finetune: setting: {e}") from e
    return steps, kwargs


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
    :return: ``n_timesteps``, ``model_path``, ``best_model_path``, ``evaluations_path``, ``train_time_s``,
        ``last_mean_return``, ``last_normalized_score``, ``best_mean_return``, ``best_normalized_score``
    """
    from stable_baselines3.common.callbacks import CheckpointCallback
    from stable_baselines3.common.vec_env import DummyVecEnv

    from rcql_sb3.evaluation import NormalizedEvalCallback

    path.mkdir(parents=True, exist_ok=False)
    model.set_logger(make_logger(path))
    callbacks: list[Any] = []
    eval_callback = None
    if eval_freq > 0:
        eval_env = DummyVecEnv([make_eval_env])
        if seed is not None:
            eval_env.seed(seed)
        eval_callback = NormalizedEvalCallback(
            eval_env,
            n_eval_episodes=eval_episodes,
            eval_freq=eval_freq,
            log_path=str(path),
            best_model_save_path=str(path),
            verbose=verbose,
            evaluate_at_end=True,
        )
        callbacks.append(eval_callback)
    if save_freq > 0:
        callbacks.append(CheckpointCallback(save_freq, str(path), name_prefix="rl_model", verbose=verbose))
    if verbose >= 1:
        print(f"fine-tuning online for {n_steps} env steps: {path}")
    start = time.perf_counter()
    model.finetune(n_steps, callback=callbacks, progress_bar=progress, **finetune_kwargs)
    train_time = time.perf_counter() - start
    model_path = path / f"{task}.zip"
    model.save(model_path)
    result: dict[str, Any] = {
        "n_timesteps": n_steps,
        "model_path": str(model_path),
        "best_model_path": None,
        "evaluations_path": None,
        "train_time_s": train_time,
        "last_mean_return": None,
        "last_normalized_score": None,
        "best_mean_return": None,
        "best_normalized_score": None,
    }
    if eval_callback is not None and eval_callback.evaluations_timesteps:
        result.update(
            best_model_path=str(path / "best_model.zip"),
            evaluations_path=str(path / "evaluations.npz"),
            last_mean_return=eval_callback.last_mean_reward,
            best_mean_return=eval_callback.best_mean_reward,
        )
        if eval_callback.has_reference_scores:
            result.update(
                last_normalized_score=eval_callback.last_normalized_score,
                best_normalized_score=float(np.max(np.mean(eval_callback.evaluations_normalized, axis=1))),
            )
    if verbose >= 1:
        print(f"Fine-tuned {n_steps} env steps in {train_time:.0f} s. Saved model to {model_path}")
    return result
