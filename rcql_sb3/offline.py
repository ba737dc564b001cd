"""The offline ``learn`` loop shared by RCQL and BC.

SB3's ``OffPolicyAlgorithm.learn`` alternates env steps and gradient steps. Offline, one timestep is
one gradient step and the env is never stepped: it only supplies the spaces and is what evaluation
callbacks run on. Callbacks see one ``on_step`` per gradient step, so ``eval_freq``, ``save_freq``
and progress bars count gradient steps; each gradient step is also one "rollout" (``on_rollout_start``
before it, ``on_rollout_end`` after its ``on_step``), as online with ``train_freq=1``.
"""

from __future__ import annotations

import io
import json
import os
import pathlib
import sys
import time
import warnings
from collections.abc import Iterable, Mapping
from typing import Any, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.type_aliases import MaybeCallback
from stable_baselines3.common.utils import update_learning_rate

from rcql_sb3.allocator import retain_freed_memory
from rcql_sb3.buffers import StaticReplayBuffer
from rcql_sb3.callbacks import iter_callbacks
from rcql_sb3.data import DatasetError, DatasetInfo
from rcql_sb3.params import (
    HyperparameterError,
    check_env,
    check_hyperparams,
    check_keywords,
    check_load_keywords,
    check_policy,
    check_policy_kwargs,
    closest_or_all,
    env_spec,
    function_keyword_names,
)
from rcql_sb3.saved_zip import saved_policy_class
from rcql_sb3.stacklevel import user_stacklevel


def refuse_episode_callbacks(callback: MaybeCallback) -> None:
    """
    Fail at once for SB3's ``StopTrainingOnMaxEpisodes`` anywhere in ``callback`` (lists, an
    ``EvalCallback``'s children): it counts episodes from ``dones``, and offline training has none,
    so SB3 would assert at the first step, after the behavior pre-training.

    :raises ValueError: naming the callback and what to use instead.
    """
    from stable_baselines3.common.callbacks import StopTrainingOnMaxEpisodes

    if any(isinstance(c, StopTrainingOnMaxEpisodes) for c in iter_callbacks(callback)):
        raise ValueError(
            "StopTrainingOnMaxEpisodes counts episodes, and offline training has none (each gradient "
            "step is a rollout of one step, without dones): give the number of gradient steps to "
            "learn(total_timesteps), or stop with EvalCallback(callback_after_eval="
            "StopTrainingOnNoModelImprovement(...)); it works in model.finetune(...), which steps "
            "the env."
        )


SelfOffline = TypeVar("SelfOffline", bound="OfflineAlgorithmMixin")

# How each logged training statistic is reduced over a logging interval.
_REDUCE_MAX = {"weight_max"}

# Gradient steps between the NaN/inf checks of the learn loop when logging is rarer (or off): each check
# is one host synchronisation, so a non-finite loss stops training at most this many steps late.
FINITE_CHECK_INTERVAL = 1000


class TrainStats:
    """
    Per-step training statistics, kept on the device until they are checked and reduced.

    :meth:`add` stacks one step's scalars into one tensor and synchronises nothing (but every
    ``FINITE_CHECK_INTERVAL``-th row, which checks). :meth:`check` fetches
    everything added since the last check in one transfer, stops training on the first NaN/inf (naming the
    term and the step, see :func:`check_finite`) and folds the values into the interval's sums.
    :meth:`reduce` checks and returns the interval's means. So a GPU stream synchronises once per check,
    not once per step or per statistic.

    :param algo: Name of the algorithm (or phase) for the error message.
    :param step_unit: What the steps passed to :meth:`add` count, for the message (``"env step"`` while
        fine-tuning online).
    """

    def __init__(self, algo: str = "training", step_unit: str = "gradient step") -> None:
        self.algo = algo
        self.step_unit = step_unit
        self._pending: dict[tuple[str, ...], tuple[list[th.Tensor], list[int]]] = {}
        self._n_pending = 0
        self._sums: dict[str, float] = {}
        self._counts: dict[str, int] = {}
        self._maxima: dict[str, float] = {}

    def add(self, stats: dict[str, th.Tensor], step: int) -> None:
        """
        :param stats: name -> scalar tensor of one gradient step.
        :param step: The gradient step the values belong to (named in the error on a non-finite value).
        """
        keys = tuple(stats)
        # A copy, not a view: outputs of a CUDA-graph replay are overwritten by the next replay.
        row = th.stack([value.detach().float().reshape(()) for value in stats.values()])
        rows, steps = self._pending.setdefault(keys, ([], []))
        rows.append(row)
        steps.append(step)
        self._n_pending += 1
        if self._n_pending >= FINITE_CHECK_INTERVAL:
            # a loop that logs rarely (SB3's online loop logs per episode) still stops on a NaN within
            # this many steps, and the pending rows stay bounded
            self.check()

    def check(self) -> None:
        """
        Fetch the values added since the last check and stop on the first non-finite one.

        :raises FloatingPointError: naming the term(s), the first step with a non-finite value and the steps
            checked.
        """
        for keys, (rows, steps) in self._pending.items():
            values = th.stack(rows).cpu().numpy().astype(np.float64)
            values_of = dict(zip(keys, values.T, strict=True))
            check_finite(values_of, np.asarray(steps), self.algo, self.step_unit)
            for key, column in zip(keys, values.T, strict=True):
                self._sums[key] = self._sums.get(key, 0.0) + float(column.sum())
                self._counts[key] = self._counts.get(key, 0) + len(column)
                self._maxima[key] = max(self._maxima.get(key, -np.inf), float(column.max()))
        self._pending.clear()
        self._n_pending = 0

    def reduce(self) -> dict[str, float]:
        """:return: name -> mean (max for ``*_max``) over the steps since the last call; then clears."""
        self.check()
        out = {
            key: self._maxima[key] if key in _REDUCE_MAX else self._sums[key] / self._counts[key]
            for key in self._sums
        }
        self._sums.clear()
        self._counts.clear()
        self._maxima.clear()
        return out


def check_finite(
    values: dict[str, np.ndarray], steps: np.ndarray, algo: str, step_unit: str = "gradient step"
) -> None:
    """
    Stop training on the first NaN/inf of values already fetched from the device, naming the term and step.

    :param values: name -> (n,) values of one term at the steps ``steps``.
    :param steps: (n,) the steps of the values (``num_timesteps`` of each update).
    :param algo: Algorithm name for the message.
    :param step_unit: What ``steps`` count (``"gradient step"``, ``"env step"``).
    :raises FloatingPointError: when a value is not finite.
    """
    finite = {name: np.isfinite(column) for name, column in values.items()}
    if all(ok.all() for ok in finite.values()):
        return
    first = min(int(np.argmin(ok)) for ok in finite.values() if not ok.all())
    bad = [name for name, ok in finite.items() if not ok[first]]
    checked = f"step {steps[0]}" if len(steps) == 1 else f"steps {steps[0]}-{steps[-1]}"
    raise FloatingPointError(
        f"{algo}: non-finite value in {', '.join(bad)} at {step_unit} {steps[first]} (found when "
        f"checking {checked}). Check the dataset for extreme rewards/observations, lower the learning "
        "rates, or use precision='fp32' if bf16 was on."
    )


class NoBuffer:
    """Placeholder that keeps SB3's ``_setup_model`` from allocating a 1M-transition online buffer."""


#: ``StaticReplayBuffer.from_dataset``'s arguments that a model sets itself, and from what
MODEL_SET_DATASET_ARGUMENTS = {
    "observation_space": "the env's observation space",
    "action_space": "the env's action space",
    "device": "the model's device= argument",
    "cluster_size": "the model's cluster_size= argument",
    "rewards_required": "the algorithm (BC trains without rewards or episode ends, RCQL does not)",
}


def check_dataset_kwargs(dataset_kwargs: Mapping[str, Any] | None) -> None:
    """
    Refuse ``dataset_kwargs`` that ``StaticReplayBuffer.from_dataset`` (and ``cluster_states``, for its
    ``cluster_kwargs``) would not take, before anything is loaded: with the name a typo meant, or where
    the model's own argument sets the value.

    :param dataset_kwargs: the model's ``dataset_kwargs`` (None: none)
    :raises HyperparameterError: for the first key that cannot be used
    """
    from rcql_sb3.clustering import cluster_states

    if not dataset_kwargs:
        return
    accepted = [
        n
        for n in function_keyword_names(StaticReplayBuffer.from_dataset)  # bound: no cls
        if n not in ("dataset", *MODEL_SET_DATASET_ARGUMENTS)
    ]
    refuse_keys("dataset_kwargs", dataset_kwargs, accepted, MODEL_SET_DATASET_ARGUMENTS)
    # from_dataset passes the states, cluster_size and cache_dir to cluster_states itself
    set_by_from_dataset = {
        "cluster_size": "the model's cluster_size= argument",
        "cache_dir": "dataset_kwargs' cache_dir",
    }
    taken = [
        n for n in function_keyword_names(cluster_states) if n != "states" and n not in set_by_from_dataset
    ]
    refuse_keys(
        "dataset_kwargs' cluster_kwargs",
        dataset_kwargs.get("cluster_kwargs") or {},
        taken,
        set_by_from_dataset,
    )


def refuse_keys(
    what: str, keys: Iterable[str], accepted: list[str], set_elsewhere: Mapping[str, str]
) -> None:
    """
    :param what: the mapping, as the message names it (``"dataset_kwargs"``)
    :param keys: its keys
    :param accepted: the keys it may have
    :param set_elsewhere: keys that something else sets -> what sets them
    :raises HyperparameterError: for the first key that is set elsewhere or not accepted (with the
        closest accepted name)
    """
    for name in keys:
        if name in set_elsewhere:
            raise HyperparameterError(
                f"{what} sets {name!r}, which {set_elsewhere[name]} sets: leave it out of {what} "
                f"(it takes {', '.join(accepted)})"
            )
        if name not in accepted:
            raise HyperparameterError(f"{what} has an unknown key {name!r}: {closest_or_all(name, accepted)}")


def build_static_buffer(
    dataset: Any,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    device: th.device,
    cluster_size: int | None,
    dataset_kwargs: dict[str, Any] | None,
    rewards_required: bool = True,
) -> StaticReplayBuffer:
    """
    A :class:`StaticReplayBuffer` from any accepted dataset form, on ``device``.

    :param dataset: Minari id, ``MinariDataset``, D4RL-style mapping, ``TransitionData`` or a buffer.
    :param observation_space: The env's observation space (the dataset must match it).
    :param action_space: The env's action space (the dataset must match it).
    :param device: Torch device of the sampled tensors.
    :param cluster_size: Maximum members per state cluster (None: no clusters, the weights stay 1).
    :param dataset_kwargs: Extra arguments of ``StaticReplayBuffer.from_dataset`` (``download``, ...).
    :param rewards_required: Refuse a dataset (or buffer) without rewards or episode ends; False for BC.
    :return: a new buffer; from a buffer, :meth:`StaticReplayBuffer.for_model` (its transitions and
        clusters, its own stored Q and weights)
    """
    if isinstance(dataset, StaticReplayBuffer):
        if rewards_required and not dataset.has_rewards:
            raise DatasetError(
                "This StaticReplayBuffer was built from a dataset without rewards (zeros stand in for them: "
                "has_rewards=False, as a BC model builds one), and offline RL learns from rewards: pass a "
                "dataset that has them."
            )
        if rewards_required and not dataset.has_episodes:
            raise DatasetError(
                "This StaticReplayBuffer was built from a dataset that does not say where its episodes end "
                "(has_episodes=False, as a BC model builds one from observations and actions alone), and "
                "offline RL bootstraps through them: pass a dataset with 'terminals' and 'timeouts' (or "
                "'next_observations')."
            )
        if cluster_size is not None and dataset.cluster_size is None:  # its weights would all be 1
            raise DatasetError(
                "This StaticReplayBuffer was built without state clusters (cluster_size=None, as BC and "
                "CQL mode build theirs), and optimality_weighting normalises the weights over them: pass "
                "the dataset itself, or a buffer from StaticReplayBuffer.from_dataset(..., "
                f"cluster_size={cluster_size})."
            )
        if cluster_size is not None and dataset.cluster_size != cluster_size:
            # The clusters are the buffer's (computed when it was built); the model's own setting
            # cannot apply without clustering again, which a buffer is given to avoid.
            warnings.warn(
                f"This StaticReplayBuffer's state clusters have at most {dataset.cluster_size} members and "
                f"the model's cluster_size is {cluster_size}: the buffer's clusters are used. Pass the "
                "dataset itself, or a buffer from StaticReplayBuffer.from_dataset(..., "
                f"cluster_size={cluster_size}), to weight over clusters of {cluster_size}.",
                UserWarning,
                stacklevel=user_stacklevel(),
            )
        return dataset.for_model(observation_space, action_space, device)
    check_dataset_kwargs(dataset_kwargs)
    return StaticReplayBuffer.from_dataset(
        dataset,
        observation_space=observation_space,
        action_space=action_space,
        device=device,
        cluster_size=cluster_size,
        rewards_required=rewards_required,
        **(dataset_kwargs or {}),
    )


def warn_if_other_env(env: Any, info: DatasetInfo) -> None:
    """
    Warn when ``env`` is not the env the dataset was collected in, as far as their specs tell (id and
    ``gym.make`` keyword arguments): its spaces may match while its dynamics or rewards differ, and
    the evaluation, which uses the dataset's env by default, would then differ from the training env.

    :param env: the model's env (a VecEnv, a gymnasium env, or None)
    :param info: the dataset's description (its ``env_spec``)
    """
    from gymnasium.envs.registration import EnvSpec

    spec = env_spec(env)
    if spec is None or info.env_spec is None:
        return
    try:
        collected = EnvSpec.from_json(info.env_spec)
    except Exception:  # an env_spec this gymnasium cannot read: nothing to compare with
        return

    def made_as(s: EnvSpec) -> str:
        # how it renders changes nothing the dataset is about
        kwargs = {k: v for k, v in (s.kwargs or {}).items() if k != "render_mode"}
        return f"{s.id}({json.dumps(kwargs, sort_keys=True, default=str)})"

    if made_as(spec) != made_as(collected):
        warnings.warn(
            f"The dataset {info.dataset_id!r} was collected in {made_as(collected)}, and this env is "
            f"{made_as(spec)}: their spaces match, their dynamics or rewards may not. Train with the "
            "dataset's env (rcql_sb3.data.recover_env) unless that is what you mean.",
            UserWarning,
            stacklevel=user_stacklevel(),
        )


# The policies of this package and of SB3's off-policy algorithms, by the class that loads them.
_POLICY_OWNERS = {
    "RCQLPolicy": "rcql_sb3.RCQL.load",
    "BCPolicy": "rcql_sb3.BC.load",
    "SACPolicy": "stable_baselines3.SAC.load",
    "TD3Policy": "stable_baselines3.TD3.load (or DDPG.load)",
    "TQCPolicy": "sb3_contrib.TQC.load",
}


class OfflineAlgorithmMixin:
    """
    ``learn`` for offline algorithms built on SB3's ``OffPolicyAlgorithm``.

    The class using it provides ``replay_buffer`` (a static buffer), ``train(gradient_steps,
    batch_size)`` and, optionally, ``_on_offline_training_start()`` for work done once before the
    first gradient step (pre-training), returning internal callbacks that run before the user's
    callbacks at every step (already initialised, never shown to the user).
    """

    train_stats: TrainStats
    dataset_info: DatasetInfo
    #: the ``train/`` values of the latest logger dump (means over its interval); empty before the first
    last_train_stats: dict[str, float] = {}  # replaced at every dump, never mutated
    #: seconds the latest ``learn`` spent before its first gradient step (RCQL's behavior pre-training
    #: and first stored Q; next to nothing without them); not saved
    pretrain_time_s: float = 0.0
    #: True while ``learn`` runs its gradient steps (not while fine-tuning online, :meth:`dump_logs`)
    _learning_offline: bool = False
    #: the :mod:`rcql_sb3.params` table that checks this class's hyperparameters ("rcql", "bc")
    hyperparameter_table: str
    #: whether the algorithm learns from rewards (BC does not: its dataset may leave them out)
    learns_from_rewards: bool = True

    def __new__(cls, *args: Any, **kwargs: Any) -> Any:
        # Runs before __init__ binds its arguments: an unknown keyword gets a message that says where it
        # belongs (a SAC online setting: finetune; a typo: the closest name), not Python's bare TypeError.
        check_keywords(cls, kwargs)
        policy_class = check_policy(cls, args[0] if args else kwargs.get("policy"))
        check_policy_kwargs(cls, kwargs.get("policy_kwargs"), policy_class)
        return super().__new__(cls)

    def record_train(self, key: str, value: Any, exclude: str | tuple[str, ...] | None = None) -> None:
        """
        Record ``train/<key>`` with the next write of the losses (offline: :meth:`dump_logs`; while
        fine-tuning: each rollout), not into the logger at once: there it would land in whatever dumps
        first, such as an ``EvalCallback``'s row, which has no losses, and the row with the losses would
        then lack it. So every row either has all of the ``train/`` values or none.

        :param key: the name under ``train/``
        :param value: the value (the latest of an interval is written)
        :param exclude: output formats to leave it out of, as for ``logger.record``
        """
        self.__dict__.setdefault("_pending_train", {})[f"train/{key}"] = (value, exclude)

    def write_pending_train(self) -> None:
        """Record into the logger what :meth:`record_train` holds (the next dump writes it)."""
        for key, (value, exclude) in self.__dict__.pop("_pending_train", {}).items():
            self.logger.record(key, value, exclude=exclude)

    def _update_learning_rate(self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer) -> None:
        # SB3's, with the rate logged beside the losses (record_train) instead of into the next dump
        learning_rate = self.lr_schedule(self._current_progress_remaining)  # type: ignore[attr-defined]
        self.record_train("learning_rate", learning_rate)
        for optimizer in optimizers if isinstance(optimizers, list) else [optimizers]:
            update_learning_rate(optimizer, learning_rate)

    def _excluded_save_params(self) -> list[str]:
        # what one learn() measured, has yet to log or is doing: not part of the model
        return [*super()._excluded_save_params(), "pretrain_time_s", "_pending_train", "_learning_offline"]  # type: ignore[misc]

    @property
    def run_label(self) -> str:
        """What the runs of this model are called by default (TensorBoard): the class name."""
        return type(self).__name__

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfOffline],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: Any = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfOffline:
        """
        SB3's ``load``. The keyword arguments that replace saved hyperparameters are checked first, as
        the constructor checks its own (``custom_objects`` is not: it replaces what cannot be unpickled,
        with whatever the caller needs, e.g. ``learning_rate=0.0``), and a near miss of an argument's
        name (``datset=``) is refused with the name it meant.

        :param path: The saved model (``.zip``).
        :param env: The env of the loaded model (its spaces must be the saved ones), or its id (made
            here, as the constructor makes one); None: none.
        :param device: Torch device.
        :param custom_objects: Objects to use instead of the saved ones, by name.
        :param print_system_info: Print the system info of the saving and the loading machine.
        :param force_reset: Reset the env before the next ``learn``.
        :param kwargs: Attributes to set on the model before it is built (``dataset=...``, hyperparameters).
        :return: the model.
        """
        check_load_keywords(cls, kwargs)
        # the device too: torch would refuse an unknown name mid-load with its list of backends
        check_hyperparams(cls.hyperparameter_table, {**kwargs, "device": device})
        saved = saved_policy_class(path)
        expected = cls.policy_aliases["MlpPolicy"].__name__  # type: ignore[attr-defined]
        if saved is not None and saved[1] in _POLICY_OWNERS and saved[1] != expected:
            # before unpickling: an rl-zoo zip's objects need the old gym, and would fail on that instead
            raise ValueError(
                f"{path} holds a model with policy {saved[1]} ({saved[0]}), which {cls.__name__} cannot "
                f"load: load it with {_POLICY_OWNERS[saved[1]]}"
            )
        if isinstance(env, str):  # SB3's load takes only env objects; the constructors take ids too
            env = check_env(env, cls.__name__)
        try:
            return super().load(  # type: ignore[misc]
                path,
                env=env,
                device=device,
                custom_objects=custom_objects,
                print_system_info=print_system_info,
                force_reset=force_reset,
                **kwargs,
            )
        except (KeyError, AttributeError, TypeError, ImportError) as error:
            # what SB3 raises for another algorithm's zip (a missing optimizer, a policy method, the old
            # gym of rl-zoo's zips), and the constructor's refusal of a policy not this algorithm's
            if saved is None or saved[1] == expected:
                raise
            module, name = saved
            owner = _POLICY_OWNERS.get(name, f"the algorithm of {module}")
            raise ValueError(
                f"{path} holds a model with policy {name} ({module}), which {cls.__name__} cannot load "
                f"({type(error).__name__}: {error}): load it with {owner}"
            ) from error

    def _setup_model(self) -> None:
        """SB3's setup with the static buffer built from ``self.dataset`` (kept out of the saved model)."""
        if isinstance(self.dataset_info, dict):  # loaded from a zip: a mapping (DatasetInfo.to_dict)
            self.dataset_info = DatasetInfo.from_dict(self.dataset_info)
        buffer = self._build_buffer(self.dataset) if self.dataset is not None else None
        self.replay_buffer = buffer if buffer is not None else NoBuffer()  # type: ignore[assignment]
        super()._setup_model()  # type: ignore[misc]
        self.replay_buffer = buffer
        self.dataset = None  # the buffer holds it; a model never saves its dataset
        if buffer is not None:
            self._attach_buffer(buffer, standardise=True)

    def _build_buffer(self, dataset: Any) -> StaticReplayBuffer:
        """:return: the static buffer of ``dataset`` for this model's spaces, device and clusters."""
        return build_static_buffer(
            dataset,
            self.observation_space,
            self.action_space,
            self.device,
            self._buffer_cluster_size(),
            self.dataset_kwargs,
            rewards_required=self.learns_from_rewards,
        )

    def set_env(self, env: Any, force_reset: bool = True) -> None:
        """
        SB3's ``set_env``, with the constructor's checks of the env: an id is made, other spaces than
        Box are refused, and a ``VecNormalize(norm_obs=True)`` wrapper is warned of (the policy
        standardises observations itself).

        :param env: The new env (its spaces must be the model's), or its id.
        :param force_reset: Reset the env before the next ``learn``.
        """
        env = check_env(env, type(self).__name__, self.verbose)  # type: ignore[attr-defined]
        super().set_env(env, force_reset)  # type: ignore[misc]

    def set_dataset(self, dataset: Any) -> None:
        """
        Attach a dataset (e.g. after ``load`` without one) so that ``learn`` can continue.

        A model that has not trained yet standardises observations by this dataset's statistics, as
        one given ``dataset=`` in the constructor does. A trained one keeps the statistics its networks
        were trained with (new ones would change what every network computes), also when the dataset
        is another one.

        :param dataset: Any form accepted by the constructor's ``dataset``.
        """
        # RCQL's behavior pre-training trains before the first gradient step counts
        untrained = self.num_timesteps == 0 and not getattr(self, "_behavior_pretrained", False)
        self._attach_buffer(self._build_buffer(dataset), standardise=untrained)

    def _attach_buffer(self, buffer: StaticReplayBuffer, standardise: bool) -> None:
        """
        Make ``buffer`` the model's dataset: its description, a warning if its env is not the
        model's, and with ``standardise`` the policy's observation statistics from it.
        """
        self.replay_buffer = buffer
        if standardise:
            self.policy.set_obs_normalization(buffer.obs_mean, buffer.obs_std)
        self.dataset_info = buffer.dataset_info
        warn_if_other_env(self.env, self.dataset_info)
        if self.batch_size > buffer.size():
            # SB3's sampling is with replacement, so this trains, but every batch repeats transitions
            warnings.warn(
                f"batch_size {self.batch_size} is larger than the dataset ({buffer.size()} transitions): "
                "every batch repeats transitions. Use a batch_size of at most the dataset's size, or more "
                "data.",
                UserWarning,
                stacklevel=user_stacklevel(),
            )

    def _buffer_cluster_size(self) -> int | None:
        """Cluster size of the buffer's state clusters; None (the default) builds none: only the optimality
        weights use them."""
        return None

    def save(
        self,
        path: str | pathlib.Path | io.BufferedIOBase,
        exclude: Iterable[str] | None = None,
        include: Iterable[str] | None = None,
    ) -> None:
        """
        SB3's ``save``, all or nothing: a path is written to a temporary file beside it and moved into
        place, so that an interrupted save (Ctrl-C while ``EvalCallback`` writes ``best_model.zip``) leaves
        the previous file, never a truncated zip. The zip keeps ``dataset_info`` as a plain mapping
        (readable by any version).

        :param path: Path of the zip (SB3 adds ``.zip`` when it has no suffix), or a file object.
        :param exclude: Attributes not to save (SB3).
        :param include: Attributes to save although SB3 excludes them by default.
        """
        info = self.dataset_info
        self.dataset_info = info.to_dict()  # type: ignore[assignment]
        try:
            if isinstance(path, (str, os.PathLike)):
                final = pathlib.Path(path)
                final = final.with_suffix(".zip") if final.suffix == "" else final  # as SB3's open_path
                if final.is_dir():  # as SB3's open_path too
                    warnings.warn(
                        f"Path '{final}' is a folder. Will save instead to {final}_2",
                        UserWarning,
                        stacklevel=user_stacklevel(),
                    )
                    final = pathlib.Path(f"{final}_2")
                temporary = final.with_name(f".{final.name}.{os.getpid()}.partial")
                try:
                    super().save(temporary, exclude, include)  # type: ignore[misc]
                    os.replace(temporary, final)
                finally:
                    temporary.unlink(missing_ok=True)
            else:
                super().save(path, exclude, include)  # type: ignore[misc]
        finally:
            self.dataset_info = info

    def _on_offline_training_start(self, progress_bar: bool = False) -> list[BaseCallback]:
        """
        Work done once before the first gradient step; returns the algorithm's own callbacks.

        :param progress_bar: ``learn``'s ``progress_bar`` (a pre-training phase shows its own bar).
        """
        return []

    def learn(
        self: SelfOffline,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1000,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfOffline:
        """
        Train on the offline dataset for ``total_timesteps`` gradient steps.

        :param total_timesteps: Number of gradient steps (0: none, but a first ``learn`` still runs the
            pre-training, so ``learn(0)`` is "pre-train only").
        :param callback: SB3 callback(s) called after every gradient step, each step one rollout (there
            are no episodes: a callback that reads ``dones`` or ``infos`` fails).
        :param log_interval: Dump the logger every this many gradient steps (not episodes, as online).
        :param tb_log_name: Name of the TensorBoard run (default: :attr:`run_label`, the class name;
            ``CQL`` for RCQL in CQL mode).
        :param reset_num_timesteps: Reset the step counter (False continues a previous run).
        :param progress_bar: Show a progress bar (tqdm + rich).
        :return: the trained model.
        """
        if self.replay_buffer is None:
            raise ValueError(
                f"{type(self).__name__} has no dataset to learn from: pass dataset=... to the constructor, "
                f"or to {type(self).__name__}.load(path, env=env, dataset=...) to continue training, or "
                "call model.set_dataset(dataset)."
            )
        if self.env is None:  # SB3's _setup_learn would assert, without saying what to pass
            env_id = getattr(self.dataset_info, "env_id", None)
            given, name = (f"env={env_id!r}" if env_id else "env=..."), type(self).__name__
            raise ValueError(
                f"{name} has no env: pass {given} to {name}.load(path, {given}, dataset=...), or call "
                "model.set_env(env), before learn (offline training never steps it: it gives the spaces "
                "and the env of evaluation callbacks)."
            )
        refuse_episode_callbacks(callback)  # before _setup_learn resets anything, and the pre-training
        total_timesteps, callback = self._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name or self.run_label, progress_bar
        )
        retain_freed_memory()  # every step reuses the last one's pages (rcql_sb3/allocator.py)
        # Pre-training first: it shows its own progress bar, and rich shows one live bar at a time.
        pretrain_start = time.perf_counter()
        internal_callbacks = self._on_offline_training_start(progress_bar)
        self.pretrain_time_s = time.perf_counter() - pretrain_start
        # SB3's time/fps and time/time_elapsed count from here: gradient steps per second, without the
        # pre-training's minutes (its own time is pretrain/time_elapsed)
        self.start_time = time.time_ns()
        callback.on_training_start(locals(), globals())
        self._learning_offline = True
        try:
            self.policy.set_training_mode(True)
            while self.num_timesteps < total_timesteps:
                # Each gradient step is one "rollout" of one step, as online with SAC's train_freq=1.
                callback.on_rollout_start()
                self._update_current_progress_remaining(self.num_timesteps, total_timesteps)
                self.train(gradient_steps=1, batch_size=self.batch_size)
                self.num_timesteps += 1
                if self.num_timesteps % FINITE_CHECK_INTERVAL == 0:
                    # Before the callbacks use the networks (refit, evaluation): stop on a NaN/inf loss here.
                    self.train_stats.check()
                for internal in internal_callbacks:
                    internal.on_step()
                # Statistics are written before the user's callbacks run, so that a checkpoint or an
                # evaluation at this step sees the log complete up to it.
                if log_interval is not None and log_interval > 0 and self.num_timesteps % log_interval == 0:
                    self.dump_logs()
                callback.update_locals(locals())
                if not callback.on_step():
                    break  # without on_rollout_end, as SAC's collect_rollouts stops
                callback.on_rollout_end()
            self.train_stats.check()
            if log_interval is not None and log_interval > 0 and self.num_timesteps % log_interval != 0:
                self.dump_logs()
        finally:
            self._learning_offline = False
        callback.on_training_end()
        return self

    def dump_logs(self) -> None:
        """
        Record the reduced training statistics under ``train/`` and write the logger. Every ``train/``
        value written (the losses and also what was recorded directly: learning rates, refits' C and
        stored Q) stays in ``last_train_stats`` (the logger forgets them at the dump, before callbacks run).
        """
        for key, value in self.train_stats.reduce().items():
            self.logger.record(f"train/{key}", value)
        self.write_pending_train()
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.last_train_stats = {
            key: value for key, value in self.logger.name_to_value.items() if key.startswith("train/")
        }
        if not self._learning_offline:
            super().dump_logs()  # type: ignore[misc]
            return
        # SB3's dump_logs without its episode keys: offline there are no episodes, and its
        # "time/episodes 0" in every row reads as a run that never stepped its env
        elapsed = max((time.time_ns() - self.start_time) / 1e9, sys.float_info.epsilon)
        self.logger.record("time/fps", int((self.num_timesteps - self._num_timesteps_at_start) / elapsed))
        self.logger.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(step=self.num_timesteps)
