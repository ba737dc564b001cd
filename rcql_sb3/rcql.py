"""Relaxed Conservative Q-Learning (RCQL), as a subclass of SB3's SAC.

Equation numbers refer to the thesis "Penalty Relaxation Techniques for Efficient Offline
Reinforcement Learning"; the readings chosen where it is ambiguous are marked [reading] and listed in
the README's algorithm section.
"""

from __future__ import annotations

import contextlib
import math
import warnings
from typing import Any, ClassVar, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.utils import FloatSchedule, update_learning_rate
from stable_baselines3.sac import SAC

from rcql_sb3.behavior import BehaviorMixin
from rcql_sb3.buffers import StaticReplayBuffer
from rcql_sb3.callbacks import BehaviorRefitCallback
from rcql_sb3.compiled import CompiledStepMixin
from rcql_sb3.data import DatasetInfo, dataset_env_id
from rcql_sb3.denormals import flush_denormals
from rcql_sb3.finetune import FinetuneMixin
from rcql_sb3.hardware import cpu_lacks_bf16
from rcql_sb3.losses import critic_loss_terms
from rcql_sb3.offline import OfflineAlgorithmMixin, TrainStats
from rcql_sb3.params import check_env, check_hyperparams
from rcql_sb3.policies import (
    ACTION_EPS,
    RCQLPolicy,
    sample_squashed_gaussian,
    squashed_gaussian_log_prob,
)
from rcql_sb3.stacklevel import user_stacklevel

#: Above this share of action values on the bounds, k's density threshold stops meaning support (warned).
BOUND_ACTION_SHARE = 0.10


def warn_if_actions_on_bounds(buffer: StaticReplayBuffer) -> None:
    """
    Warn where many of the dataset's (scaled) action values lie on the action bounds.

    Clipped actions, as a Gaussian policy such as PPO's leaves, sit exactly on ±1. π_β' is a
    tanh-Gaussian: fitted to them, its density there is set by the clamp ``ACTION_EPS`` and the fit's
    narrow std, orders of magnitude above its density anywhere inside the box. k = (1 − π_β'/C)_+ then
    reads "on a bound" against "inside", not "in the data's support" against "outside it"
    (bench/halfcheetah/medium-v0: 27% of its action values are ±1, and log π_β' at its actions has a
    median of 17 against log C = 2).

    :param buffer: the model's static buffer (actions scaled to [-1, 1])
    """
    actions = np.asarray(buffer.actions).reshape(buffer.size(), -1)  # SB3's (N, n_envs=1, A) layout
    on_bounds = np.abs(actions) >= 1.0 - ACTION_EPS
    share = float(on_bounds.mean()) if actions.size else 0.0
    if share > BOUND_ACTION_SHARE:
        warnings.warn(
            f"{share:.0%} of the dataset's action values lie on the action bounds (clipped actions, "
            f"{float(on_bounds.any(axis=1).mean()):.0%} of its transitions), as a Gaussian policy such as "
            "PPO's leaves them. π_β' is a tanh-Gaussian whose density on a bound dwarfs its density inside "
            "the box, so k is ≈ 0 on those actions and near 1 on actions inside, whatever the data's "
            "support: the relaxation then tells the bounds from the interior. Check train/k_data and "
            "train/k_policy, or compare with relaxation=False (CQL's penalty); README, 'Actions on the "
            "bounds'.",
            UserWarning,
            stacklevel=user_stacklevel(),
        )


class CriticLoss(NamedTuple):
    """What :meth:`RCQL.compute_critic_loss` returns."""

    #: named loss terms of Eq. 17 (``critic_loss`` is the one to minimise), see ``losses.critic_loss_terms``
    terms: dict[str, th.Tensor]
    #: (B, M) relaxation factors k of the sampled actions
    k_sampled: th.Tensor
    #: (B, 1) relaxation factor k of the data action
    k_data: th.Tensor


class RCQL(OfflineAlgorithmMixin, FinetuneMixin, BehaviorMixin, CompiledStepMixin, SAC):
    """
    Relaxed Conservative Q-Learning: offline SAC with a relaxed CQL(H) penalty, a compensation term
    and optimality-weighted critic and behavior updates (thesis Alg. 1, Eq. 16–18).

    With ``relaxation=False, optimality_weighting=False`` this is CQL(H) (the thesis's "CQL reprod."):
    the critic loss is then exactly η·(logsumexp − Q_data) + ½·Bellman error per critic.

    One ``learn`` timestep is one gradient step; the env is never stepped (it supplies the spaces and
    is what evaluation callbacks run on). ``finetune`` continues online in the env, SAC-style, on batches
    mixed from the dataset and the new transitions (:class:`rcql_sb3.finetune.FinetuneMixin`).

    :param policy: The policy model to use (``"MlpPolicy"`` = :class:`rcql_sb3.policies.RCQLPolicy`).
    :param env: The environment of the dataset (used for its spaces and for evaluation only).
    :param dataset: D, the offline dataset: a Minari id (``"mujoco/hopper/medium-v0"``), a
        ``minari.MinariDataset``, a D4RL-style mapping of arrays, a ``TransitionData`` or a
        ``StaticReplayBuffer`` (its transitions and clusters are shared, its stored Q values and weights
        are the model's own: one buffer serves several models). May be None only to load a model for
        ``predict``.
    :param learning_rate: η_Q, the critic learning rate (CORL: 3e-4); may be a schedule.
    :param actor_learning_rate: η_π, the actor (and entropy coefficient) learning rate (CORL: 3e-5);
        may be a schedule.
    :param behavior_lr: η_πβ, learning rate of the behavior policy π_ψ; may be a schedule (its value
        at the start, progress 1, during the pre-training).
    :param batch_size: Minibatch size N of dataset transitions per gradient step.
    :param tau: Polyak coefficient of the target critics.
    :param gamma: Discount factor γ.
    :param ent_coef: SAC entropy coefficient α_ent (``"auto"`` learns it, as in SAC).
    :param target_update_interval: Update the target critics every this many gradient steps.
    :param target_entropy: Target entropy of the automatic α_ent tuning (``"auto"``: -|A|).
    :param cql_alpha: η, weight of the CQL penalty and the compensation term relative to
        ½·Bellman error (η = 5 here equals CORL's cql_alpha = 10, which weights a full MSE).
    :param n_action_samples: Actions sampled per state from each of the three CQL(H) proposals
        (uniform, π_φ(·|s), π_φ(·|s')).
    :param relaxation: Use the relaxation factor k(s,a) = (1 − π_β'(a|s)/C)_+^α_r; False ⇒ k ≡ 1.
    :param relax_alpha: α_r, exponent of the relaxation factor (> 0; for k ≡ 1, CQL's penalty, set
        ``relaxation=False``).
    :param relax_log_c: log C, the relaxation constant in log space; None ⇒ log ρ = −|A|·log 2, the
        uniform density on [-1, 1]^|A|. Larger C (stronger penalty) suits expert data. ``"auto"``:
        [reading] C adapts to the data (the thesis says it should, without a rule): at every refit
        log C is set to the ``relax_c_quantile`` quantile of log π_β'(a|s) over the dataset's (s, a),
        so that a fixed share of the data actions keeps part of its penalty whatever the scale of
        π_β''s densities.
    :param relax_c_quantile: With ``relax_log_c="auto"``: the share q of dataset actions whose
        density under π_β' lies below C (those keep k > 0; the others have k = 0).
    :param penalty_form: How k enters the CQL(H) penalty and which E_π[k] the compensation uses:
        ``"weighted"`` (default): k weights each sampled action's share of CQL(H)'s soft-max push-down,
        and the compensation takes E_π[k] under that same soft-max, so push-down and push-up masses
        are equal; ``"logits_mean"``: k multiplies Q inside the log-sum-exp and E_π[k] is the plain
        mean over the proposals (the SPEC's first reading; measured to let Q and the Bellman error
        grow, see :func:`rcql_sb3.losses.critic_loss_terms`). Both are exactly CQL(H) when k ≡ 1.
    :param optimality_weighting: Weight critic and behavior updates by w; False ⇒ w ≡ 1.
    :param weight_temperature: τ of w_i = exp(q_i/τ) / mean_{j∈C(i)} exp(q_j/τ), in units of Q.
    :param weight_clip: Upper clip of w, >= 1 since w averages 1 over a cluster (None: no clip).
    :param cluster_size: Maximum members of a state cluster C(i).
    :param behavior_refit_freq: Gradient steps between π_β' ← π_ψ and stored-Q refreshes (1000).
    :param behavior_pretrain_steps: Steps of plain BC of π_ψ (and SARSA fit of Q^{π_β}) before training.
    :param init_from_behavior: Alg. 1 line 1: start the actor from π_ψ and the critics from Q^{π_β}
        (in CQL mode, both switches off: the actor from a BC-trained π_ψ, like CQL's BC warm-up; the
        critics start fresh, as CQL's do).
    :param backup_entropy: Subtract α_ent·log π in the Bellman target (SAC: yes; CORL's CQL: no).
    :param precision: ``"fp32"``, or ``"bf16"`` (autocast on CPU with AMX/AVX-512-bf16 and on CUDA;
        fp32 master weights, fp32 last critic layer and losses).
    :param compile: Run each gradient step (every loss, the backward pass, the optimizer steps and the
        target update) under ``torch.compile``: ``True`` uses inductor's default mode on CPU and CUDA
        graphs on CUDA (``"reduce-overhead"``); a string is the ``torch.compile`` mode (one of
        ``COMPILE_MODES``, e.g. ``"max-autotune-no-cudagraphs"``). The first step compiles (tens of
        seconds; inductor's on-disk cache makes later runs faster) and logs ``train/compile_time_s``. If
        compilation fails, training continues in eager mode from the state before that step, with one
        warning. Compiled steps draw their random numbers with inductor's generator, so a compiled run is
        not the eager run of the same seed bit for bit (``torch._inductor.config.fallback_random = True``
        makes it so). Off by default: on this project's CPUs it gains little (``benchmarks/FINDINGS.md``
        §5).
    :param dataset_kwargs: Extra arguments of ``StaticReplayBuffer.from_dataset``
        (e.g. ``download=True``, ``cache_dir=...``).
    :param stats_window_size: Window size for the rollout logging (SB3).
    :param tensorboard_log: The log location for tensorboard (if None, no logging).
    :param policy_kwargs: Additional arguments passed to the policy on creation.
    :param verbose: Verbosity level: 0 no output, 1 info messages, 2 debug messages.
    :param seed: Seed for the pseudo random generators.
    :param device: Device (cpu, cuda, ...) on which the code should be run.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": RCQLPolicy}
    policy: RCQLPolicy
    replay_buffer: StaticReplayBuffer | None
    hyperparameter_table = "rcql"  # rcql_sb3/params.py

    def __init__(
        self,
        policy: str | type[RCQLPolicy],
        env: GymEnv | str,
        dataset: Any = None,
        learning_rate: float | Any = 3e-4,
        actor_learning_rate: float | Any = 3e-5,
        behavior_lr: float | Any = 1e-4,
        batch_size: int = 256,
        tau: float = 0.005,
        gamma: float = 0.99,
        ent_coef: str | float = "auto",
        target_update_interval: int = 1,
        target_entropy: str | float = "auto",
        cql_alpha: float = 5.0,
        n_action_samples: int = 10,
        relaxation: bool = True,
        relax_alpha: float = 1.0,
        relax_log_c: float | str | None = None,
        relax_c_quantile: float = 0.5,
        penalty_form: str = "weighted",
        optimality_weighting: bool = True,
        weight_temperature: float = 10.0,
        weight_clip: float | None = 20.0,
        cluster_size: int = 50,
        behavior_refit_freq: int = 1000,
        behavior_pretrain_steps: int = 10_000,
        init_from_behavior: bool = False,
        backup_entropy: bool = False,
        precision: str = "fp32",
        compile: bool | str = False,
        dataset_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        check_hyperparams(self.hyperparameter_table, locals())  # types and ranges: rcql_sb3/params.py
        named = dataset_env_id(dataset) if env is None and _init_setup_model else None
        env = check_env(env, "RCQL", verbose, needed=_init_setup_model, env_id=named)
        self.dataset = dataset
        self.dataset_kwargs = dataset_kwargs
        self.dataset_info = DatasetInfo()
        self.actor_learning_rate = actor_learning_rate
        self.behavior_lr = behavior_lr
        self.cql_alpha = cql_alpha
        self.n_action_samples = n_action_samples
        self.relaxation = relaxation
        self.relax_alpha = relax_alpha
        self.relax_log_c = relax_log_c
        self.relax_c_quantile = relax_c_quantile
        self.penalty_form = penalty_form
        self.optimality_weighting = optimality_weighting
        self.weight_temperature = weight_temperature
        self.weight_clip = weight_clip
        self.cluster_size = cluster_size
        self.behavior_refit_freq = behavior_refit_freq
        self.behavior_pretrain_steps = behavior_pretrain_steps
        self.init_from_behavior = init_from_behavior
        self.backup_entropy = backup_entropy
        self.precision = precision
        self.compile = compile
        self._behavior_pretrained = False
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=1,
            learning_starts=0,
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=1,
            gradient_steps=1,
            ent_coef=ent_coef,
            target_update_interval=target_update_interval,
            target_entropy=target_entropy,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            # a copy: SB3 and _setup_model add their own entries, which must not reach the caller's dict
            policy_kwargs=None if policy_kwargs is None else dict(policy_kwargs),
            verbose=verbose,
            seed=None if seed is None else int(seed),  # a numpy integer too (random.seed takes no other)
            device=device,
            _init_setup_model=False,
        )
        if _init_setup_model:
            self._setup_model()

    # ------------------------------------------------------------------ setup

    @property
    def uses_behavior(self) -> bool:
        """Whether π_ψ / π_β' take part (CQL mode, both switches off, needs neither)."""
        return self.relaxation or self.optimality_weighting

    @property
    def run_label(self) -> str:
        """``CQL`` in CQL mode (both additions off), else ``RCQL``: the default TensorBoard run name."""
        return type(self).__name__ if self.uses_behavior else "CQL"

    def _attach_buffer(self, buffer: StaticReplayBuffer, standardise: bool) -> None:
        super()._attach_buffer(buffer, standardise)
        if self.relaxation:
            warn_if_actions_on_bounds(buffer)

    def _buffer_cluster_size(self) -> int | None:
        # Only the optimality weights use state clusters: CQL mode and relaxation-only runs build none.
        return self.cluster_size if self.optimality_weighting else None

    def _setup_model(self) -> None:
        if issubclass(self.policy_class, RCQLPolicy):
            self.policy_kwargs["behavior_lr"] = FloatSchedule(self.behavior_lr)(1.0)
            # CQL mode never uses π_ψ / π_β' (a warm start builds a temporary π_ψ, see pretrain_behavior)
            self.policy_kwargs["use_behavior"] = self.uses_behavior
        super()._setup_model()
        # SB3 makes lr_schedule of learning_rate; the actor's and π_ψ's rates may be schedules as well
        self.actor_lr_schedule = FloatSchedule(self.actor_learning_rate)
        self.behavior_lr_schedule = FloatSchedule(self.behavior_lr)
        # The entropy coefficient learns at the actor's rate, as in CORL.
        if self.ent_coef_optimizer is not None:
            update_learning_rate(self.ent_coef_optimizer, self.actor_lr_schedule(1.0))
        action_dim = int(np.prod(self.action_space.shape))
        # log ρ of the uniform density on [-1, 1]^|A|: the importance weight of uniform proposals
        self._log_uniform_density = -action_dim * math.log(2.0)
        self._log_c_tensor = th.zeros((), device=self.device)
        if self.relax_log_c == "auto":
            # set from the data at every π_β' sync (the first at the end of pre-training); a loaded
            # model keeps the value it was saved with
            self._set_log_c(getattr(self, "_log_c", self._log_uniform_density))
        else:
            self._set_log_c(
                self._log_uniform_density if self.relax_log_c is None else float(self.relax_log_c)
            )
        if self.precision == "bf16" and self.device.type == "cpu" and cpu_lacks_bf16():
            warnings.warn(
                "precision='bf16' on a CPU without AVX-512-bf16 or AMX: its bf16 matrix products are "
                "emulated, so a step is slower than in fp32 (2.4x with AVX-512, ~15x with AVX2 only, "
                "benchmarks/FINDINGS.md §5 and §7); precision='fp32' is the faster choice on this machine",
                UserWarning,
                stacklevel=user_stacklevel(),
            )
        self.train_stats = TrainStats("RCQL")
        self._refit_callback: BehaviorRefitCallback | None = None
        self._compiled_step: Any = None
        self._compile_failed = False

    def _set_log_c(self, value: float) -> None:
        self._log_c = value
        # The step reads C from this tensor, so a new C (relax_log_c="auto") needs no recompilation.
        self._log_c_tensor.fill_(value)

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.precision == "bf16":
            return th.autocast(device_type=self.device.type, dtype=th.bfloat16)
        return contextlib.nullcontext()

    @property
    def needs_pretraining(self) -> bool:
        """Whether the next ``learn`` pre-trains π_ψ (``behavior_pretrain_steps``) before its first step."""
        return (self.uses_behavior or self.init_from_behavior) and not self._behavior_pretrained

    def _on_offline_training_start(self, progress_bar: bool = False) -> list[BaseCallback]:
        self._refit_callback = BehaviorRefitCallback(self.behavior_refit_freq)
        self._refit_callback.init_callback(self)
        if self.needs_pretraining:
            self.pretrain_behavior(progress_bar=progress_bar)
        elif self.optimality_weighting and not self.replay_buffer.has_stored_q:
            # Continuing from a saved model on a freshly built buffer: stored Q from the current critics.
            # Only that: π_β' (and an "auto" C) stay as saved, so the refit schedule goes on unchanged.
            q = self.refresh_stored_q(batch_size=self._refit_callback.batch_size)
            self.record_train("stored_q_mean", float(q.mean()))
        return [self._refit_callback] if self.uses_behavior else []

    # ------------------------------------------------------------------ losses

    def relaxation_factor(self, observations: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """
        k(s, a) = (1 − π_β'(a|s)/C)_+^α_r (Sec. 3.1), computed in log space; no gradient.

        :param observations: (B, obs_dim) states.
        :param actions: (B, M, A) actions in [-1, 1].
        :return: (B, M) factors in [0, 1]; 0 where π_β' density ≥ C. All ones when relaxation is off.
        """
        if not self.relaxation:
            return th.ones(actions.shape[:-1], device=actions.device)
        with th.no_grad():
            mean, log_std, _ = self.policy.behavior_target.get_action_dist_params(observations)
            log_density = squashed_gaussian_log_prob(
                mean.float().unsqueeze(1), log_std.float().unsqueeze(1), actions
            )
            ratio = th.exp(th.clamp(log_density - self._log_c_tensor, max=0.0))
            return (1.0 - ratio).clamp(min=0.0).pow(self.relax_alpha)

    def compute_critic_loss(
        self,
        observations: th.Tensor,
        actions: th.Tensor,
        sampled_actions: th.Tensor,
        log_proposal: th.Tensor,
        target_q: th.Tensor,
        weights: th.Tensor,
    ) -> CriticLoss:
        """
        The critic loss of Eq. 17 for given sampled actions (deterministic given its inputs).

        :param observations: (B, obs_dim) dataset states s.
        :param actions: (B, A) dataset actions a_D (scaled to [-1, 1]).
        :param sampled_actions: (B, M, A) proposals a for the penalty, all evaluated at s.
        :param log_proposal: (B, M) log μ(a) of each proposal.
        :param target_q: (B, 1) Bellman target y.
        :param weights: (B, 1) optimality weights w (ones when weighting is off).
        :return: the named loss terms and the relaxation factors k of the sampled and the data actions.
        """
        all_actions = th.cat([sampled_actions, actions.unsqueeze(1)], dim=1)
        k = self.relaxation_factor(observations, all_actions)
        k_ood, k_data = k[:, :-1], k[:, -1:]
        # One batched call: every critic on the M sampled actions and the data action of each state.
        with self._autocast():
            q = self.critic.q_repeated(observations, all_actions)
        terms = critic_loss_terms(
            q_data=q[:, :, -1:],
            q_ood=q[:, :, :-1],
            log_proposal=log_proposal,
            k_ood=k_ood,
            k_data=k_data,
            target_q=target_q,
            weights=weights,
            cql_alpha=self.cql_alpha,
            penalty_form=self.penalty_form,
        )
        return CriticLoss(terms, k_ood, k_data)

    # ------------------------------------------------------------------- train

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """
        ``gradient_steps`` RCQL updates (Alg. 1 lines 4–7), each in the order of SB3's ``SAC.train``: sample
        a batch, compute every loss from the same (pre-step) networks (:meth:`_losses`: entropy
        coefficient, actor Eq. 16, critic Eq. 17, behavior policy Eq. 18), one backward pass, each
        optimizer's step, the target critics' Polyak update, the statistics recorded under ``train/``.
        The behavior refit and the stored-Q refresh (Alg. 1 lines 8–9) run between steps, in
        :class:`~rcql_sb3.callbacks.BehaviorRefitCallback`.

        :param gradient_steps: Number of updates.
        :param batch_size: Transitions per update.
        """
        assert self.replay_buffer is not None
        self.policy.set_training_mode(True)
        progress = self._current_progress_remaining
        learning_rate = self.lr_schedule(progress)
        actor_learning_rate = self.actor_lr_schedule(progress)
        update_learning_rate(self.critic.optimizer, learning_rate)
        update_learning_rate(self.actor.optimizer, actor_learning_rate)
        if self.ent_coef_optimizer is not None:
            update_learning_rate(self.ent_coef_optimizer, actor_learning_rate)
        if self.policy.behavior is not None:
            update_learning_rate(self.policy.behavior.optimizer, self.behavior_lr_schedule(progress))
        self.record_train("learning_rate", learning_rate)  # the critics', as SAC logs it
        self.record_train("actor_learning_rate", actor_learning_rate)
        with flush_denormals():  # subnormal gradients slowed a step up to 1.5x (rcql_sb3/denormals.py)
            for _ in range(gradient_steps):
                self._train_step(self.replay_buffer.sample(batch_size))

    def _train_step(self, data: Any) -> dict[str, th.Tensor]:
        """
        One update on the batch ``data``: losses and backward, optimizer steps, target update, statistics.

        :param data: A batch of the buffer (``StaticReplayBuffer.sample``).
        :return: the step's statistics (detached tensors, on the device).
        """
        update_target = (self._n_updates + 1) % self.target_update_interval == 0
        # Outside the compiled functions: Dynamo would apply `grad = None` after the graph's backward.
        for optimizer in self._optimizers().values():
            optimizer.zero_grad()
        if self.compile and not self._compile_failed:
            stats = self._compiled_gradient_step(data, update_target)
        else:
            stats = self._backward(data)
            self._optimize(update_target)
        self._n_updates += 1
        # On the device until the logging interval, where the NaN/inf check also runs (no sync per step).
        # offline: the gradient step this update completes; online: the env step it follows
        self.train_stats.add(stats, self.num_timesteps if self._online_phase else self.num_timesteps + 1)
        return stats

    def _backward(self, data: Any) -> dict[str, th.Tensor]:
        """
        Every loss of the step from the same (pre-step) networks, and each network's gradient of its own.

        Each loss reaches only its own network's parameters (the actor loss sees the critics frozen, the
        critic loss sees the sampled actions without gradient, the entropy loss only log α_ent), so one
        backward pass of their sum gives each network the gradient of its own loss.

        Gradients accumulate: the caller clears them first.

        :return: the step's statistics (detached).
        """
        # One autocast region for every forward pass of the step: weights are cast to bf16 once per
        # step, not once per call. Q values and losses stay fp32 (see EnsembleCritic).
        with self._autocast():
            losses, stats = self._losses(data)
        sum(losses.values()).backward()
        return {key: value.detach() for key, value in stats.items()}

    def _losses(self, data: Any) -> tuple[dict[str, th.Tensor], dict[str, th.Tensor]]:
        """
        :param data: A batch of the buffer.
        :return: (the loss of each optimizer, keyed as :meth:`_optimizers`; the step's named statistics).
        """
        obs, actions, next_obs = data.observations, data.actions, data.next_observations
        batch, n = obs.shape[0], self.n_action_samples
        # Alg. 1 line 4: w from the stored Q of the batch vs. its cluster (computed by the buffer)
        weights = data.weights if self.optimality_weighting else th.ones(batch, 1, device=obs.device)

        mean, log_std, _ = self.actor.get_action_dist_params(obs)
        mean, log_std = mean.float(), log_std.float()

        # --- entropy coefficient (SAC)
        actions_pi, log_prob = sample_squashed_gaussian(mean, log_std)
        log_prob = log_prob.unsqueeze(-1)
        if self.ent_coef_optimizer is not None:
            ent_coef = th.exp(self.log_ent_coef.detach())
            ent_coef_loss = -(self.log_ent_coef * (log_prob + self.target_entropy).detach()).mean()
        else:
            ent_coef = self.ent_coef_tensor
            ent_coef_loss = None

        # --- actor, Eq. 16: E_s[α_ent·log π_φ(a|s) − min_j Q_θj(s, a)], a ~ π_φ(·|s); the critics' weights
        # are frozen here, so this loss trains the actor only
        q_pi = self.critic.q_all(obs, actions_pi, frozen=True).min(dim=0).values
        actor_loss = (ent_coef * log_prob - q_pi).mean()

        # --- critic, Eq. 17
        with th.no_grad():
            next_mean, next_log_std, _ = self.actor.get_action_dist_params(next_obs)
            next_mean, next_log_std = next_mean.float(), next_log_std.float()
            next_action, next_log_prob = sample_squashed_gaussian(next_mean, next_log_std)
            next_q = self.critic_target.q_all(next_obs, next_action).min(dim=0).values
            if self.backup_entropy:
                next_q = next_q - ent_coef * next_log_prob.unsqueeze(-1)
            target_q = data.rewards + (1.0 - data.dones) * self.gamma * next_q

            # CQL(H) proposals: uniform, π_φ(·|s'), π_φ(·|s); all evaluated at s
            random_actions = th.rand(batch, n, actions.shape[-1], device=obs.device) * 2.0 - 1.0
            next_pi_actions, next_pi_log_prob = sample_squashed_gaussian(next_mean, next_log_std, n)
            pi_actions, pi_log_prob = sample_squashed_gaussian(mean.detach(), log_std.detach(), n)
            sampled = th.cat([random_actions, next_pi_actions, pi_actions], dim=1)
            log_uniform = th.full((batch, n), self._log_uniform_density, device=obs.device)
            log_proposal = th.cat([log_uniform, next_pi_log_prob, pi_log_prob], dim=1)

        critic = self.compute_critic_loss(obs, actions, sampled, log_proposal, target_q, weights)
        critic_terms = critic.terms

        losses = {"actor_loss": actor_loss, "critic_loss": critic_terms["critic_loss"]}
        stats = {
            **critic_terms,
            "actor_loss": actor_loss,
            "ent_coef": ent_coef.reshape(()),
            "entropy": -log_prob.mean(),
        }
        if ent_coef_loss is not None:
            losses["ent_coef_loss"] = stats["ent_coef_loss"] = ent_coef_loss
        if self.relaxation:
            stats["k_policy"] = critic.k_sampled.mean()
            stats["k_data"] = critic.k_data.mean()
        else:
            stats.pop("k_mu")

        # --- behavior policy, Eq. 18: E_D[−w·log π_ψ(a|s)] (plain BC when weighting is off)
        if self.uses_behavior:
            b_mean, b_log_std, _ = self.policy.behavior.get_action_dist_params(obs)
            nll = -squashed_gaussian_log_prob(b_mean.float(), b_log_std.float(), actions)
            offline_mask = getattr(data, "offline_mask", None)
            if offline_mask is None:
                losses["behavior_loss"] = (weights.squeeze(-1) * nll).mean()
                stats["behavior_nll"] = nll.mean()
            else:  # fine-tuning: π_ψ models the dataset's behavior, so only offline samples train it
                offline_mask = offline_mask.squeeze(-1)
                n_offline = offline_mask.sum().clamp(min=1.0)
                losses["behavior_loss"] = (offline_mask * weights.squeeze(-1) * nll).sum() / n_offline
                stats["behavior_nll"] = (offline_mask * nll).sum() / n_offline
        if self.optimality_weighting:
            stats["weight_mean"] = weights.mean()
            stats["weight_max"] = weights.max()
        return losses, stats

    def _optimizers(self) -> dict[str, th.optim.Optimizer]:
        """The optimizer of each loss."""
        optimizers = {"actor_loss": self.actor.optimizer, "critic_loss": self.critic.optimizer}
        if self.ent_coef_optimizer is not None:
            optimizers["ent_coef_loss"] = self.ent_coef_optimizer
        if self.policy.behavior is not None:
            optimizers["behavior_loss"] = self.policy.behavior.optimizer
        return optimizers

    def _optimize(self, update_target: bool) -> None:
        """Every optimizer's step on the gradients of :meth:`_backward`, then the target critics' update."""
        # A network whose loss the step did not compute has no gradients, and Adam leaves it unchanged.
        for optimizer in self._optimizers().values():
            optimizer.step()
        if update_target:
            # SB3's polyak_update, written out so that torch.compile traces it without .data
            with th.no_grad():
                for param, target in zip(
                    self.critic.parameters(), self.critic_target.parameters(), strict=True
                ):
                    target.mul_(1.0 - self.tau).add_(param, alpha=self.tau)

    # --------------------------------------------------------------- save/load

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "dataset",
            "train_stats",
            "_refit_callback",
            "_log_c_tensor",
            "_compiled_step",
            "actor_lr_schedule",  # made again from actor_learning_rate / behavior_lr by _setup_model
            "behavior_lr_schedule",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        if self.policy.behavior is not None:
            state_dicts = [*state_dicts, "policy.behavior.optimizer"]
        return state_dicts, variables

    def set_parameters(
        self,
        load_path_or_dict: str | dict[str, Any],
        exact_match: bool = True,
        device: th.device | str = "auto",
    ) -> None:
        """
        SB3's ``set_parameters``; also loads CQL-mode models saved before CQL mode stopped building π_ψ and
        π_β' (their behavior networks and optimizer are dropped), and CQL-mode models into a model with
        the relaxation or the optimality weights on: its behavior networks keep their current values
        (fresh ones in ``load``) and the next ``learn`` pre-trains them (:meth:`pretrain_behavior`).

        :param load_path_or_dict: Path to a saved model, or a dict of state dicts (``get_parameters()``).
        :param exact_match: Every object of ``_get_torch_save_params`` must be set (SB3).
        :param device: Device on which the parameters are loaded.
        """
        params = load_path_or_dict
        if not isinstance(params, dict):
            _, params, _ = load_from_zip_file(load_path_or_dict, device=device, load_data=False)
        behavior_keys = ("behavior.", "behavior_target.")
        if self.policy.behavior is None and "policy.behavior.optimizer" in params:
            params = {k: v for k, v in params.items() if k != "policy.behavior.optimizer"}
            params["policy"] = {k: v for k, v in params["policy"].items() if not k.startswith(behavior_keys)}
        behavior = self.policy.behavior
        if behavior is not None and not any(k.startswith("behavior.") for k in params.get("policy", {})):
            # A CQL-mode model continued as RCQL: no π_ψ/π_β' to load; they are fitted before its next step.
            fresh = self.policy.state_dict()
            params = {
                **params,
                "policy": {
                    **params["policy"],
                    **{k: v for k, v in fresh.items() if k.startswith(behavior_keys)},
                },
            }
            params.setdefault("policy.behavior.optimizer", behavior.optimizer.state_dict())
            self._behavior_pretrained = False
        super().set_parameters(params, exact_match=exact_match, device=device)
