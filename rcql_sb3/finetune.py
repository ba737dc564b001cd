"""Offline → online fine-tuning: ``finetune`` continues an offline-trained model in its env.

``finetune`` is SB3's ``OffPolicyAlgorithm.learn`` run on a
:class:`rcql_sb3.online_buffers.MixedReplayBuffer`: SB3's ``collect_rollouts`` steps the env
(timesteps are env steps again), stores the transitions in an online SB3 ``ReplayBuffer`` and calls
the callbacks after every env step; every gradient step trains on a batch mixed from the offline
dataset and the online buffer. ``learning_starts``, ``train_freq``, ``gradient_steps``, callbacks,
progress bar and ``reset_num_timesteps`` mean what they mean for SAC. ``save_replay_buffer`` /
``load_replay_buffer`` save and load the online buffer (a plain SB3 ``ReplayBuffer``), so a run
saved mid-way continues after ``load``.
"""

from __future__ import annotations

import functools
import io
import pathlib
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.base_class import maybe_make_env
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, TrainFreq
from stable_baselines3.common.vec_env import VecEnv, unwrap_vec_normalize

from rcql_sb3.allocator import retain_freed_memory
from rcql_sb3.buffers import StaticReplayBuffer
from rcql_sb3.callbacks import iter_callbacks
from rcql_sb3.online_buffers import MixedReplayBuffer, check_offline_fraction
from rcql_sb3.params import check_method_keywords

SelfFinetune = TypeVar("SelfFinetune", bound="FinetuneMixin")


def refuse_offline_checkpoints(callback: MaybeCallback) -> None:
    """
    :raises ValueError: for a :class:`~rcql_sb3.checkpoint.TrainingCheckpointCallback` in a fine-tuning's
        callbacks: its checkpoints resume offline training and keep no online buffer, so one written
        while fine-tuning could not resume it (its subclass ``FinetuneCheckpointCallback`` can)
    """
    from rcql_sb3.checkpoint import FinetuneCheckpointCallback, TrainingCheckpointCallback

    offline = [
        c
        for c in iter_callbacks(callback)
        if isinstance(c, TrainingCheckpointCallback) and not isinstance(c, FinetuneCheckpointCallback)
    ]
    if offline:
        raise ValueError(
            "TrainingCheckpointCallback checkpoints offline training (gradient steps, the dataset's stored "
            "Q) and keeps no online buffer, so its checkpoints could not resume a fine-tuning: use "
            "rcql_sb3.checkpoint.FinetuneCheckpointCallback (the same, with the online buffer and the "
            "env's state), or SB3's CheckpointCallback(save_freq, path, save_replay_buffer=True) and go "
            "on with load(..., dataset=...), load_replay_buffer(...) and finetune(..., "
            "reset_num_timesteps=False)."
        )


def train_freq_parts(train_freq: int | tuple | list | TrainFreq) -> tuple[Any, Any]:
    """:return: (frequency, unit) of a ``train_freq`` as SAC takes it: n, (n, unit), or SB3's TrainFreq."""
    if isinstance(train_freq, TrainFreq):  # the model's own (SB3 converts the tuple)
        return train_freq.frequency, train_freq.unit.value
    return tuple(train_freq) if isinstance(train_freq, (tuple, list)) else (train_freq, "step")


def name_unknown_keywords(method: Callable[..., Any]) -> Callable[..., Any]:
    """
    Wrap a method so that a keyword it does not take is refused with the name a typo meant
    (``learning_start`` -> ``learning_starts``), under the model's class name.
    """

    @functools.wraps(method)
    def checked(self: Any, *args: Any, **kwargs: Any) -> Any:
        check_method_keywords(f"{type(self).__name__}.{method.__name__}", method, kwargs)
        return method(self, *args, **kwargs)

    return checked


class RecordTrainMeans(BaseCallback):
    """
    While fine-tuning, record the means of the latest ``train()`` call under ``train/`` at the start of
    each rollout, right after that call: SAC's ``train()`` records its own values, so every dump (an
    ``EvalCallback``'s too) carries the latest losses. Offline they are reduced at the logging interval
    instead; online every env step fetches an action from the device anyway, so this adds no sync that
    matters.
    """

    def _on_rollout_start(self) -> None:
        for key, value in self.model.train_stats.reduce().items():
            self.logger.record(f"train/{key}", value)
        self.model.write_pending_train()

    def _on_step(self) -> bool:
        return True


class FinetuneMixin:
    """
    ``finetune`` for offline algorithms built on SB3's ``OffPolicyAlgorithm`` (RCQL).

    The class using it keeps its offline dataset in ``replay_buffer`` (a
    :class:`rcql_sb3.buffers.StaticReplayBuffer`) and trains with ``train(gradient_steps, batch_size)``
    on whatever ``replay_buffer.sample`` returns; it may provide ``_on_offline_training_start()`` (see
    :class:`rcql_sb3.offline.OfflineAlgorithmMixin`), which fine-tuning runs too, and the switches
    ``cql_alpha``, ``relaxation`` and ``optimality_weighting``, which ``finetune`` can set.

    ``online_buffer`` (None until the first ``finetune``) holds the env transitions; it is kept between
    calls, as SAC keeps its replay buffer, and never saved with the model (``save_replay_buffer``).
    """

    online_buffer: ReplayBuffer | None = None
    offline_fraction: float = 0.5
    _online_phase: bool = False

    @property
    def offline_buffer(self) -> StaticReplayBuffer | None:
        """The offline dataset, also while ``replay_buffer`` is the mixed buffer of fine-tuning."""
        buffer = self.replay_buffer
        return buffer.offline if isinstance(buffer, MixedReplayBuffer) else buffer

    @name_unknown_keywords
    def finetune(
        self: SelfFinetune,
        total_timesteps: int,
        env: GymEnv | str | None = None,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
        *,
        offline_fraction: float | None = None,
        cql_alpha: float | None = None,
        relaxation: bool | None = None,
        optimality_weighting: bool | None = None,
        learning_starts: int | None = None,
        train_freq: int | tuple[int, str] | None = None,
        gradient_steps: int | None = None,
        buffer_size: int = 1_000_000,
    ) -> SelfFinetune:
        """
        Continue training online: step ``env`` for ``total_timesteps`` env steps, as SAC's ``learn``
        does, and train on batches mixed from the offline dataset and the new online transitions.

        The settings below (but ``buffer_size``) become the model's, are saved with it, and None
        keeps the model's current value: a continued run (``reset_num_timesteps=False``, also after
        ``load``) keeps them unless they are given again. What fine-tuning does with RCQL's parts:

        - the conservative penalty (and RCQL's compensation) acts on every sample of the batch with
          weight ``cql_alpha``: keep it (None), scale it, or switch it off (0);
        - with ``relaxation`` on, k(s, a) keeps coming from the frozen behavior policy π_β' of the
          dataset, on offline and online samples alike;
        - with ``optimality_weighting`` on, offline samples keep their cluster-normalised weights and
          online samples weigh 1; the stored Q of the dataset is refreshed every ``behavior_refit_freq``
          timesteps (env steps now);
        - π_ψ (and so π_β' at each refit) keeps learning from the offline part of each batch only: it
          models the dataset's behavior. With both switches off (CQL) there is no behavior work.

        :param total_timesteps: Env steps to collect (per ``num_timesteps``, SB3's counter).
        :param env: The env to fine-tune in, or its id (default: the model's); its spaces must be the
            dataset's. Observations must be raw (no ``VecNormalize``): the policy normalises with the
            dataset's statistics.
        :param callback: SB3 callback(s) called after every env step (``EvalCallback``,
            ``CheckpointCallback`` with ``save_replay_buffer=True``, ...).
        :param log_interval: Dump the logger every this many episodes (SAC's meaning).
        :param tb_log_name: Name of the TensorBoard run (default: ``<run_label>_finetune``, e.g.
            ``CQL_finetune``).
        :param reset_num_timesteps: Reset ``num_timesteps`` (False continues counting, e.g. from the
            offline gradient steps or from a fine-tuning run saved mid-way).
        :param progress_bar: Show a progress bar (tqdm + rich).
        :param offline_fraction: Share of each batch drawn from the offline dataset, in [0, 1]
            (0.5, the default of a first call: RLPD's symmetric sampling; 0: online data only).
        :param cql_alpha: η of the online phase (None: the model's; 0 switches the penalty off).
        :param relaxation: Keep the relaxation factor k on (None: the model's setting).
        :param optimality_weighting: Keep the optimality weights on (None: the model's setting).
        :param learning_starts: Timesteps of random actions before training starts, compared with
            ``num_timesteps`` as in SAC (None: the model's, 0 for RCQL: the offline policy acts and
            learns from the first step).
        :param train_freq: Update every this many steps, or ``(n, "episode")`` (None: the model's, 1).
        :param gradient_steps: Gradient steps per update, -1 as many as env steps collected
            (None: the model's, 1).
        :param buffer_size: Capacity of the online buffer when it is created (first call; ignored
            once there is one).
        :return: the fine-tuned model.
        """
        cls_name = type(self).__name__
        if isinstance(env, BaseCallback) or (
            isinstance(env, (list, tuple)) and any(isinstance(e, BaseCallback) for e in env)
        ):
            # learn's second argument is the callback, finetune's the env: a learn call copied over
            raise TypeError(
                f"{cls_name}.finetune(total_timesteps, env=None, callback=None, ...) got a callback "
                f"({type(env).__name__}) as its env argument: pass it by keyword, "
                f"finetune({total_timesteps}, callback=...)"
            )
        self.check_finetune_settings(
            offline_fraction=offline_fraction,
            cql_alpha=cql_alpha,
            relaxation=relaxation,
            optimality_weighting=optimality_weighting,
            learning_starts=learning_starts,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            buffer_size=buffer_size,
            log_interval=log_interval,
        )
        if offline_fraction is None:  # the model's, e.g. set as an attribute: checked as if given
            check_offline_fraction(self.offline_fraction)
        refuse_offline_checkpoints(callback)
        made_here = isinstance(env, str)
        if made_here:  # an id, as the constructor takes it (SB3's own maker)
            env = maybe_make_env(env, self.verbose)
        try:
            self._check_finetune_env(env)
            self._check_finetune_model(env, optimality_weighting, relaxation, train_freq)
        except Exception:
            if made_here:  # the env this call made from an id is not left open
                env.close()
            raise
        # Everything is valid: from here on the settings are the model's.
        if env is not None:
            self.set_env(env)
        if learning_starts is not None:
            self.learning_starts = int(learning_starts)
        if train_freq is not None:
            # YAML gives [n, "episode"] where SB3 takes a tuple
            self.train_freq = tuple(train_freq) if isinstance(train_freq, list) else train_freq
            self._convert_train_freq()
        if gradient_steps is not None:
            self.gradient_steps = int(gradient_steps)
        if offline_fraction is not None:
            self.offline_fraction = float(offline_fraction)
        if cql_alpha is not None:
            self.cql_alpha = float(cql_alpha)
        if relaxation is not None:
            self.relaxation = bool(relaxation)
        if optimality_weighting is not None:
            self.optimality_weighting = bool(optimality_weighting)
        if self.online_buffer is None:
            self.online_buffer = self.new_online_buffer(buffer_size)

        retain_freed_memory()  # see rcql_sb3/allocator.py
        self._online_phase = True
        stats = self.train_stats
        offline_names = stats.algo, stats.step_unit
        # a NaN/inf online is reported at the env step (num_timesteps) whose update produced it
        stats.algo, stats.step_unit = f"{cls_name} fine-tuning", "env step"
        try:
            # SB3's own loop; _setup_learn (below) swaps the mixed buffer in once the logger exists.
            OffPolicyAlgorithm.learn(
                self,  # type: ignore[arg-type]
                total_timesteps,
                callback=callback,
                log_interval=log_interval,
                tb_log_name=tb_log_name or f"{self.run_label}_finetune",
                reset_num_timesteps=reset_num_timesteps,
                progress_bar=progress_bar,
            )
            stats.check()  # SB3's loop logs per episode: the last updates may not have been checked
        finally:
            stats.algo, stats.step_unit = offline_names
            self._online_phase = False
            if isinstance(self.replay_buffer, MixedReplayBuffer):
                self.replay_buffer = self.replay_buffer.offline
        return self

    def new_online_buffer(self, buffer_size: int) -> ReplayBuffer:
        """
        :param buffer_size: its capacity
        :return: an empty online buffer for this model: SB3's ``ReplayBuffer`` with next observations,
            truncations kept apart from terminations
        """
        return ReplayBuffer(
            buffer_size,
            self.observation_space,  # type: ignore[attr-defined]
            self.action_space,  # type: ignore[attr-defined]
            device=self.device,  # type: ignore[attr-defined]
            n_envs=self.n_envs,  # type: ignore[attr-defined]
            optimize_memory_usage=False,
            handle_timeout_termination=True,
        )

    def _check_finetune_model(
        self,
        env: GymEnv | None,
        optimality_weighting: bool | None,
        relaxation: bool | None,
        train_freq: int | tuple[int, str] | TrainFreq | None,
    ) -> None:
        """One clear error for a fine-tuning this model cannot do with these settings; nothing changes."""
        cls_name = type(self).__name__
        if self.offline_buffer is None:
            raise ValueError(
                f"{cls_name}.finetune mixes the offline dataset into the batches (and normalises with its "
                f"statistics): the model has none. Load it with {cls_name}.load(path, env=env, "
                "dataset=...) or call set_dataset(...)."
            )
        switched_on = [
            name
            for name, value in (("relaxation", relaxation), ("optimality_weighting", optimality_weighting))
            if value and not getattr(self, name)
        ]
        if switched_on and getattr(self.policy, "behavior", True) is None:
            raise ValueError(
                f"finetune({'=True, '.join(switched_on)}=True) needs the behavior networks π_ψ/π_β', and "
                f"this {cls_name} was trained in CQL mode (relaxation and optimality_weighting off), which "
                "builds none: fine-tune it with both off, or first load it with them on and dataset=... "
                "and learn offline (which pre-trains π_ψ)."
            )
        n_envs = self.n_envs if env is None else (env.num_envs if isinstance(env, VecEnv) else 1)
        if self.online_buffer is not None and self.online_buffer.n_envs != n_envs:
            raise ValueError(
                f"The online buffer holds {self.online_buffer.n_envs} env(s), the env has {n_envs}: "
                "fine-tune with as many envs as the buffer was collected with."
            )
        if (
            optimality_weighting
            and not self.optimality_weighting
            and getattr(self.offline_buffer, "cluster_size", 0) is None
        ):
            raise ValueError(
                f"finetune(optimality_weighting=True) normalises the weights over the dataset's state "
                f"clusters, and this {cls_name}'s dataset was loaded without them (optimality_weighting "
                f"was off): load the model with it on, {cls_name}.load(path, env=env, dataset=..., "
                "optimality_weighting=True), which clusters the dataset, then fine-tune."
            )
        frequency, unit = train_freq_parts(self.train_freq if train_freq is None else train_freq)
        if unit == "episode" and n_envs > 1:
            raise ValueError(
                f"train_freq=({frequency}, 'episode') trains per episode, which SB3 does with one env "
                f"only, and the env has {n_envs}: use train_freq=<n steps> with parallel envs, or one env."
            )

    @staticmethod
    def check_finetune_settings(
        offline_fraction: float | None = None,
        cql_alpha: float | None = None,
        relaxation: bool | None = None,
        optimality_weighting: bool | None = None,
        learning_starts: int | None = None,
        train_freq: int | tuple[int, str] | TrainFreq | None = None,
        gradient_steps: int | None = None,
        buffer_size: int = 1_000_000,
        log_interval: int | None = 4,
    ) -> None:
        """
        Check ``finetune``'s settings without a model (e.g. a config's ``finetune:`` block before the
        offline training). None is always valid (it keeps the model's value).

        :raises TypeError: for an argument ``finetune`` does not take (when called with ``**kwargs``)
        :raises ValueError: naming the bad setting and its valid range
        """
        if offline_fraction is not None:
            check_offline_fraction(offline_fraction)
        if cql_alpha is not None and not (isinstance(cql_alpha, (int, float)) and cql_alpha >= 0):
            raise ValueError(
                f"cql_alpha must be a number >= 0 (0 switches the penalty off), got {cql_alpha!r}."
            )
        for name, value in (("relaxation", relaxation), ("optimality_weighting", optimality_weighting)):
            if value is not None and not isinstance(value, bool):
                raise ValueError(f"{name} must be true or false, got {value!r}.")
        if learning_starts is not None and not (isinstance(learning_starts, int) and learning_starts >= 0):
            raise ValueError(f"learning_starts must be an integer >= 0, got {learning_starts!r}.")
        if train_freq is not None:
            frequency, unit = train_freq_parts(train_freq)
            if not (isinstance(frequency, int) and frequency >= 1 and unit in ("step", "episode")):
                raise ValueError(
                    f"train_freq must be an integer >= 1 or (n, 'step' | 'episode'), got {train_freq!r}."
                )
        if gradient_steps is not None and not (isinstance(gradient_steps, int) and gradient_steps >= -1):
            raise ValueError(
                "gradient_steps must be an integer >= 0, or -1 (as many as env steps collected), "
                f"got {gradient_steps!r}."
            )
        if not (isinstance(buffer_size, int) and buffer_size >= 1):
            raise ValueError(f"buffer_size must be an integer >= 1, got {buffer_size!r}.")
        if log_interval is not None and not (isinstance(log_interval, int) and log_interval >= 1):
            raise ValueError(
                f"log_interval must be an integer >= 1 (episodes) or None (no logs), got {log_interval!r}."
            )

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        total_timesteps, callback = super()._setup_learn(  # type: ignore[misc]
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        if not self._online_phase:
            return total_timesteps, callback
        # The offline start (behavior pre-training, first stored Q) needs the logger and samples the
        # dataset alone, so it runs here, before the mixed buffer replaces the dataset.
        internal: list[BaseCallback] = []
        if hasattr(self, "_on_offline_training_start"):
            internal = self._on_offline_training_start()
        self.replay_buffer = MixedReplayBuffer(self.offline_buffer, self.online_buffer, self.offline_fraction)
        recorder = RecordTrainMeans()
        recorder.init_callback(self)  # type: ignore[arg-type]
        # The algorithm's own callbacks (the means' recorder, behavior refits) run before the user's at
        # every env step. Both are initialised already (SB3's _setup_learn did the user's): initialising
        # the list would initialise the user's callbacks a second time, so it only gets its model.
        callback = CallbackList([recorder, *internal, callback])
        callback.model = self  # type: ignore[assignment]
        return total_timesteps, callback

    def _check_finetune_env(self, env: GymEnv | None) -> None:
        """One clear error for an env fine-tuning cannot use; nothing is changed before it."""
        cls_name = type(self).__name__
        if env is None and self.env is None:
            raise ValueError(
                f"{cls_name}.finetune needs an env to step: pass env=..., or load the model with "
                f"{cls_name}.load(path, env=env, dataset=...)."
            )
        candidate = self.env if env is None else env
        obs_space, act_space = candidate.observation_space, candidate.action_space
        if not isinstance(act_space, spaces.Box) or not isinstance(obs_space, spaces.Box):
            raise ValueError(
                f"{cls_name}.finetune needs an env with Box observation and action spaces (continuous "
                f"control, like the dataset's); got observations {obs_space} and actions {act_space}."
            )
        for kind, env_space, model_space in (
            ("observation", obs_space, self.observation_space),
            ("action", act_space, self.action_space),
        ):
            if env_space.shape != model_space.shape or not (
                (env_space.low == model_space.low).all() and (env_space.high == model_space.high).all()
            ):
                raise ValueError(
                    f"The env's {kind} space {env_space} does not match the model's {model_space} (the "
                    "dataset's): fine-tune in the env the dataset was collected in."
                )
        if env is not None:
            n_envs = env.num_envs if isinstance(env, VecEnv) else 1
            if n_envs != self.n_envs:
                raise ValueError(
                    f"The env has {n_envs} parallel envs, the model {self.n_envs}: pass a VecEnv with "
                    f"{self.n_envs}, or load the model with {cls_name}.load(path, env=env)."
                )
        if isinstance(candidate, VecEnv) and unwrap_vec_normalize(candidate) is not None:
            raise ValueError(
                f"{cls_name} normalises observations with the dataset's statistics: fine-tune in an env "
                "without VecNormalize (raw observations and rewards, as in the dataset)."
            )

    # ------------------------------------------------------------------------- buffers

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """
        Save the online buffer of fine-tuning (a plain SB3 ``ReplayBuffer``: ``rcql-collect
        --from-replay-buffer`` turns it into a Minari dataset); before any fine-tuning, the offline
        dataset's buffer.

        :param path: Path to the file where the replay buffer should be saved.
        """
        buffer = self.online_buffer if self.online_buffer is not None else self.offline_buffer
        if buffer is None:
            raise ValueError(f"{type(self).__name__} has no replay buffer to save.")
        save_to_pkl(path, buffer, self.verbose)

    def load_replay_buffer(
        self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True
    ) -> None:
        """
        Load a replay buffer saved by ``save_replay_buffer``: an SB3 ``ReplayBuffer`` becomes the online
        buffer that the next ``finetune`` continues from (SAC's saved buffers too); a
        ``StaticReplayBuffer`` becomes the offline dataset, as with ``set_dataset`` (checked against the
        model's spaces, standardising an untrained model's observations by it, stored Q values computed
        anew from the model's critics).

        :param path: Path to the pickled replay buffer.
        :param truncate_last_traj: Unused (SB3's HER buffers only).
        """
        buffer = load_from_pkl(path, self.verbose)
        if isinstance(buffer, StaticReplayBuffer):
            # as set_dataset: checked, and standardising an untrained model
            self.set_dataset(buffer)  # type: ignore[attr-defined]
            return
        if not isinstance(buffer, ReplayBuffer):
            raise TypeError(f"{path} holds a {type(buffer).__name__}, not an SB3 ReplayBuffer.")
        for kind in ("observation", "action"):
            if getattr(buffer, f"{kind}_space").shape != getattr(self, f"{kind}_space").shape:
                raise ValueError(
                    f"The replay buffer's {kind} space {getattr(buffer, f'{kind}_space')} does not match "
                    f"the model's {getattr(self, f'{kind}_space')}."
                )
        if buffer.optimize_memory_usage:
            raise ValueError(
                "Fine-tuning needs a replay buffer with next observations (optimize_memory_usage=False)."
            )
        if not hasattr(buffer, "handle_timeout_termination"):  # saved by SB3 < 1.1, as SB3 handles it
            buffer.handle_timeout_termination = False
            buffer.timeouts = np.zeros_like(buffer.dones)
        buffer.device = self.device
        self.online_buffer = buffer

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "online_buffer", "_online_phase"]  # type: ignore[misc]
