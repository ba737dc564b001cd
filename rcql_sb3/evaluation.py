"""D4RL-normalized scores and an ``EvalCallback`` that logs them.

The normalized score of a return ``R`` is D4RL's ``100 * (R - ref_min) / (ref_max - ref_min)``, where
``ref_min``/``ref_max`` are the returns of a random and an expert policy. Minari datasets record them in
their metadata (``ref_min_score``, ``ref_max_score``); the data layer carries them in a
:class:`~rcql_sb3.data.DatasetInfo` (``TransitionData.info``), and a trained model in ``model.dataset_info``.
The formula itself is :func:`rcql_sb3.data.normalized_score`, the one place it is computed.
"""

from __future__ import annotations

import warnings
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import VecEnv

# the scores and returns that need neither torch nor SB3 live in the data layer; re-exported here
from rcql_sb3.data.info import (
    D4RL_REF_SCORES,
    DatasetInfo,
    d4rl_reference_scores,
    dataset_episode_returns,
    episode_returns,
    normalized_score,
)
from rcql_sb3.stacklevel import user_stacklevel

__all__ = [
    "D4RL_REF_SCORES",
    "NormalizedEvalCallback",
    "d4rl_reference_scores",
    "dataset_episode_returns",
    "episode_returns",
    "evaluate_model",
    "model_dataset_info",
    "normalized_score",
    "save_evaluations",
]


def model_dataset_info(model: Any) -> DatasetInfo:
    """
    :param model: an RCQL / BC model (``model.dataset_info``), or any other SB3 model
    :return: the description of the dataset it was trained on (empty for models without one)
    """
    info = getattr(model, "dataset_info", None)
    return info if isinstance(info, DatasetInfo) else DatasetInfo()


def evaluate_model(
    model: BaseAlgorithm,
    env: gym.Env | VecEnv,
    n_eval_episodes: int = 10,
    deterministic: bool = True,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
) -> dict[str, Any]:
    """
    Run ``n_eval_episodes`` episodes and summarise returns and normalized scores.

    :param model: a trained model (anything with SB3's ``predict``)
    :param env: the evaluation env (wrapped in a ``Monitor`` here if it is a plain env)
    :param n_eval_episodes: number of episodes
    :param deterministic: use the policy's mean action (D4RL's protocol) instead of sampling
    :param ref_min_score: random-policy return; default from ``model.dataset_info``
    :param ref_max_score: expert-policy return; default from ``model.dataset_info``
    :return: dict with ``returns``, ``lengths``, ``mean_return``, ``std_return`` and, when reference
        scores are known, ``normalized_scores``, ``mean_normalized_score``, ``std_normalized_score``
    """
    info = model_dataset_info(model)
    ref_min_score = info.ref_min_score if ref_min_score is None else ref_min_score
    ref_max_score = info.ref_max_score if ref_max_score is None else ref_max_score
    if not isinstance(env, VecEnv) and not _has_monitor(env):
        env = Monitor(env)
    returns, lengths = evaluate_policy(
        model, env, n_eval_episodes=n_eval_episodes, deterministic=deterministic, return_episode_rewards=True
    )
    result: dict[str, Any] = {
        "returns": np.asarray(returns, dtype=np.float64),
        "lengths": np.asarray(lengths, dtype=np.int64),
        "mean_return": float(np.mean(returns)),
        "std_return": float(np.std(returns)),
        "ref_min_score": ref_min_score,
        "ref_max_score": ref_max_score,
    }
    if ref_min_score is not None and ref_max_score is not None:
        scores = normalized_score(result["returns"], ref_min_score, ref_max_score)
        result.update(
            normalized_scores=scores,
            mean_normalized_score=float(np.mean(scores)),
            std_normalized_score=float(np.std(scores)),
        )
    return result


def _has_monitor(env: gym.Env) -> bool:
    while isinstance(env, gym.Wrapper):
        if isinstance(env, Monitor):
            return True
        env = env.env
    return False


def save_evaluations(callback: EvalCallback) -> None:
    """
    Write an evaluation callback's history to its ``evaluations.npz``: SB3's arrays, ``successes`` when
    recorded, and ``normalized_scores`` and ``x_positions`` when it has them (a
    :class:`NormalizedEvalCallback`).

    :param callback: the callback (nothing is written without a ``log_path`` or an evaluation)
    """
    if callback.log_path is None or not callback.evaluations_timesteps:
        return
    kwargs: dict[str, Any] = {}
    if getattr(callback, "evaluations_normalized", None):
        kwargs["normalized_scores"] = callback.evaluations_normalized
    if callback.evaluations_successes:
        kwargs["successes"] = callback.evaluations_successes
    x_positions = getattr(callback, "evaluations_x_positions", None)
    # one row per evaluation or none (a run resumed from a checkpoint older than this key has fewer)
    if x_positions and len(x_positions) == len(callback.evaluations_timesteps):
        kwargs["x_positions"] = x_positions
    np.savez(
        callback.log_path,
        timesteps=callback.evaluations_timesteps,
        results=callback.evaluations_results,
        ep_lengths=callback.evaluations_length,
        **kwargs,
    )


class NormalizedEvalCallback(EvalCallback):
    """
    SB3's ``EvalCallback`` that also reports the D4RL-normalized score.

    Same semantics as ``EvalCallback`` (``eval_freq`` counts callback calls, i.e. gradient steps for
    offline algorithms; ``best_model.zip`` is kept by mean return; ``evaluations.npz`` holds
    ``timesteps``, ``results``, ``ep_lengths`` and ``successes`` when present), plus:

    - ``eval/normalized_score`` in the logger (and TensorBoard), in the same row as ``eval/mean_reward``,
    - ``normalized_scores`` in ``evaluations.npz``, shaped like ``results``, when reference scores are known.
    - ``x_positions`` in ``evaluations.npz`` (shaped like ``results``) and ``eval/mean_x_position`` in the
      logger, when the env's step info has ``x_position`` (MuJoCo's locomotion envs): where each
      episode ended, i.e. how far the body moved from its start (up to the reset noise). On Hopper a
      policy that balances in place for a whole episode scores ~31 normalized with x ≈ 0; this tells
      it from one that hops forward.

    It extends ``EvalCallback`` through its hooks: the per-step callback that ``evaluate_policy`` calls
    (``_log_success_callback``) sees each episode end, so the score is recorded once the last episode
    ends, before ``EvalCallback`` writes its logger row; ``evaluations.npz`` is written again with the
    scores after each evaluation.

    :param eval_env: the environment used for evaluation
    :param ref_min_score: random-policy return; default: ``model.dataset_info.ref_min_score``
    :param ref_max_score: expert-policy return; default: ``model.dataset_info.ref_max_score``
    :param callback_on_new_best: callback to trigger when there is a new best model (by mean return)
    :param callback_after_eval: callback to trigger after every evaluation
    :param n_eval_episodes: number of episodes per evaluation
    :param eval_freq: evaluate every ``eval_freq`` calls of the callback
    :param log_path: folder for ``evaluations.npz``
    :param best_model_save_path: folder for ``best_model.zip``
    :param deterministic: evaluate with deterministic actions
    :param render: render the env during evaluation
    :param verbose: 0 silent, 1 print each evaluation
    :param warn: passed to ``evaluate_policy``
    :param evaluate_at_end: also evaluate when training ends, unless the last evaluation was at
        that step (so the learning curve and ``last_normalized_score`` reach the final model)
    """

    def __init__(
        self,
        eval_env: gym.Env | VecEnv,
        ref_min_score: float | None = None,
        ref_max_score: float | None = None,
        callback_on_new_best: BaseCallback | None = None,
        callback_after_eval: BaseCallback | None = None,
        n_eval_episodes: int = 10,
        eval_freq: int = 5000,
        log_path: str | None = None,
        best_model_save_path: str | None = None,
        deterministic: bool = True,
        render: bool = False,
        verbose: int = 1,
        warn: bool = True,
        evaluate_at_end: bool = False,
    ):
        if not isinstance(eval_env, VecEnv) and not _has_monitor(eval_env):
            # Monitor keeps true episode returns even if other wrappers (time limits, ...) are added
            eval_env = Monitor(eval_env)
        super().__init__(
            eval_env,
            callback_on_new_best=callback_on_new_best,
            callback_after_eval=callback_after_eval,
            n_eval_episodes=n_eval_episodes,
            eval_freq=eval_freq,
            log_path=log_path,
            best_model_save_path=best_model_save_path,
            deterministic=deterministic,
            render=render,
            verbose=verbose,
            warn=warn,
        )
        self.ref_min_score = ref_min_score
        self.ref_max_score = ref_max_score
        self.evaluate_at_end = evaluate_at_end
        self._last_eval_timestep: int | None = None
        self._episode_returns: list[float] = []
        self._episode_x_positions: list[float] = []
        self.evaluations_normalized: list[list[float]] = []
        self.evaluations_x_positions: list[list[float]] = []
        self.last_normalized_score = float("nan")
        self.best_normalized_score = -np.inf

    @property
    def has_reference_scores(self) -> bool:
        return self.ref_min_score is not None and self.ref_max_score is not None

    def _init_callback(self) -> None:
        super()._init_callback()
        info = model_dataset_info(self.model)
        self.ref_min_score = info.ref_min_score if self.ref_min_score is None else self.ref_min_score
        self.ref_max_score = info.ref_max_score if self.ref_max_score is None else self.ref_max_score
        if self.has_reference_scores and self.ref_min_score == self.ref_max_score:
            raise ValueError(
                f"ref_min_score = ref_max_score = {self.ref_min_score}: no normalized score can come of it"
            )
        if not self.has_reference_scores:
            # before training, not a surprise in evaluations.npz after it
            warnings.warn(
                f"NormalizedEvalCallback: no reference scores for dataset {info.dataset_id!r} "
                f"(ref_min_score={self.ref_min_score}, ref_max_score={self.ref_max_score}), so no "
                "eval/normalized_score: pass ref_min_score= and ref_max_score= (rcql-train: --ref-min-score "
                "and --ref-max-score), or add them to the dataset's metadata.",
                stacklevel=user_stacklevel(),
            )

    def _log_success_callback(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
        super()._log_success_callback(locals_, globals_)
        if not locals_["done"]:
            return
        info = locals_["info"]
        # the return evaluate_policy counts for this episode (Monitor's, when the env has one)
        if locals_["is_monitor_wrapped"]:
            if "episode" not in info:
                return  # an inner reset (e.g. Atari lives) that evaluate_policy does not count either
            episode_return = float(info["episode"]["r"])
        else:
            episode_return = float(locals_["current_rewards"][locals_["i"]])
        self._episode_returns.append(episode_return)
        if "x_position" in info:
            self._episode_x_positions.append(float(info["x_position"]))
        if len(self._episode_returns) < self.n_eval_episodes:
            return
        # the last episode: EvalCallback's logger row follows
        if len(self._episode_x_positions) == self.n_eval_episodes:
            self.logger.record("eval/mean_x_position", float(np.mean(self._episode_x_positions)))
            if self.log_path is not None:
                self.evaluations_x_positions.append(list(self._episode_x_positions))
        if self.has_reference_scores:
            scores = normalized_score(self._episode_returns, self.ref_min_score, self.ref_max_score)
            self.last_normalized_score = float(np.mean(scores))
            self.logger.record("eval/normalized_score", self.last_normalized_score)
            if self.log_path is not None:
                self.evaluations_normalized.append(list(map(float, scores)))

    def _on_step(self) -> bool:
        if not (self.eval_freq > 0 and self.n_calls % self.eval_freq == 0):
            return True
        self._episode_returns, self._episode_x_positions = [], []
        best_before = self.best_mean_reward
        continue_training = super()._on_step()
        self._last_eval_timestep = self.num_timesteps
        if self.has_reference_scores:
            if self.best_mean_reward != best_before:
                self.best_normalized_score = self.last_normalized_score
            if self.verbose >= 1:
                print(f"Normalized score: {self.last_normalized_score:.1f}")
        if self.has_reference_scores or self.evaluations_x_positions:
            save_evaluations(self)
        return continue_training

    def _on_training_end(self) -> None:
        if self.evaluate_at_end and self._last_eval_timestep != self.num_timesteps:
            # EvalCallback evaluates when n_calls is a multiple of eval_freq: every call is, for this one
            eval_freq, self.eval_freq = self.eval_freq, 1
            try:
                self._on_step()
            finally:
                self.eval_freq = eval_freq
