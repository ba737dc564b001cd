"""What a run writes while it trains: its logger, its evaluation callback, the summary of its evaluations."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from rcql_sb3.experiment.errors import UserError
from rcql_sb3.params import tensorboard_installed


def check_tensorboard(tensorboard_log: str | None) -> None:
    """Fail in one line, before a run folder is made, when TensorBoard logging is asked for without it."""
    if tensorboard_log is not None and not tensorboard_installed():
        raise UserError("--tensorboard-log needs tensorboard: pip install tensorboard")


def make_logger(run_path: Path, tensorboard_log: str | None, tb_name: str, verbose: int) -> Any:
    """
    :param run_path: the folder of ``progress.csv``
    :param tensorboard_log: TensorBoard root folder (None: off)
    :param tb_name: the TensorBoard run's name
    :param verbose: 1: also print the statistics
    :return: SB3's logger writing there
    """
    from stable_baselines3.common.logger import Logger, make_output_format

    formats = [make_output_format("csv", str(run_path))]
    if verbose >= 1:
        formats.append(make_output_format("stdout", str(run_path)))
    if tensorboard_log is not None:  # run_training checked it is installed (check_tensorboard)
        tb_path = Path(tensorboard_log) / tb_name
        formats.append(make_output_format("tensorboard", str(tb_path)))
    return Logger(str(run_path), formats)


def make_eval_callback(
    make_eval_env: Callable[[], Any],
    path: Path,
    eval_freq: int,
    eval_episodes: int,
    seed: int | None,
    verbose: int,
    callback_after_eval: Any = None,
) -> Any:
    """
    The evaluation of a run: ``evaluations.npz`` and ``best_model.zip`` in ``path``, every ``eval_freq``
    steps and at the end.

    :param make_eval_env: returns a fresh evaluation env (Monitor-wrapped)
    :param path: the run (or fine-tuning) folder
    :param eval_freq: evaluate every this many steps
    :param eval_episodes: episodes per evaluation
    :param seed: seed of the evaluation env (None: unseeded)
    :param verbose: 1: print each evaluation
    :param callback_after_eval: an SB3 callback called after every evaluation (e.g. a search's reporter)
    :return: the :class:`rcql_sb3.evaluation.NormalizedEvalCallback`
    """
    from stable_baselines3.common.vec_env import DummyVecEnv

    from rcql_sb3.evaluation import NormalizedEvalCallback

    eval_env = DummyVecEnv([make_eval_env])
    if seed is not None:
        eval_env.seed(seed)
    return NormalizedEvalCallback(
        eval_env,
        callback_after_eval=callback_after_eval,
        n_eval_episodes=eval_episodes,
        eval_freq=eval_freq,
        log_path=str(path),
        best_model_save_path=str(path),
        verbose=verbose,
        evaluate_at_end=True,
    )


def evaluation_summary(eval_callback: Any, path: Path) -> dict[str, Any]:
    """
    :param eval_callback: the run's evaluation callback, or None (no evaluation)
    :param path: the folder it wrote into
    :return: ``best_model_path``, ``evaluations_path``, ``last_mean_return``, ``last_normalized_score``,
        ``best_mean_return``, ``best_normalized_score`` (None where there was no evaluation or no
        reference scores)
    """
    summary: dict[str, Any] = dict.fromkeys(
        ("best_model_path", "evaluations_path", "last_mean_return", "last_normalized_score"), None
    )
    summary.update(best_mean_return=None, best_normalized_score=None)
    if eval_callback is None or not eval_callback.evaluations_timesteps:
        return summary
    summary.update(
        best_model_path=str(path / "best_model.zip"),
        evaluations_path=str(path / "evaluations.npz"),
        last_mean_return=eval_callback.last_mean_reward,
        best_mean_return=eval_callback.best_mean_reward,
    )
    if eval_callback.has_reference_scores:
        summary.update(
            last_normalized_score=eval_callback.last_normalized_score,
            best_normalized_score=float(np.max(np.mean(eval_callback.evaluations_normalized, axis=1))),
        )
    return summary
