"""Relaxed Conservative Q-Learning (RCQL), as a subclass of SB3's SAC.

Equation numbers refer to the thesis "Penalty Relaxation Techniques for Efficient Offline
Reinforcement Learning"; the readings chosen where it is ambiguous are marked [reading] and listed in
the README's algorithm section.
"""

from __future__ import annotations

import contextlib
import copy
import math
import time
import types
import warnings
from typing import Any, ClassVar, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.utils import configure_logger, polyak_update, update_learning_rate
from stable_baselines3.sac import SAC

from rcql_sb3.buffers import StaticReplayBuffer
from rcql_sb3.callbacks import BehaviorRefitCallback
from rcql_sb3.data import DatasetInfo
from rcql_sb3.finetune import FinetuneMixin
from rcql_sb3.offline import FINITE_CHECK_INTERVAL, OfflineAlgorithmMixin, TrainStats, build_static_buffer
from rcql_sb3.params import check_action_space, check_hyperparams
from rcql_sb3.policies import (
    RCQLPolicy,
    sample_squashed_gaussian,
    set_obs_normalization,
    squashed_gaussian_log_prob,
)


class CriticLoss(NamedTuple):
    """What :meth:`RCQL.compute_critic_loss` returns."""

    #: named loss terms of Eq. 17 (``critic_loss`` is the one to minimise), see ``critic_loss_terms``
    terms: dict[str, th.Tensor]
    #: (B, M) relaxation factors k of the sampled actions
    k_sampled: th.Tensor
    #: (B, 1) relaxation factor k of the data action
    k_data: th.Tensor


class RCQL(OfflineAlgorithmMixin, FinetuneMixin, SAC):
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
        ``StaticReplayBuffer``. May be None only to load a model for ``predict``.
    :param learning_rate: η_Q, the critic learning rate (CORL: 3e-4); may be a schedule.
    :param actor_learning_rate: η_π, the actor (and entropy coefficient) learning rate (CORL: 3e-5).
    :param behavior_lr: η_πβ, learning rate of the behavior policy π_ψ.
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
    :param relax_alpha: α_r, exponent of the relaxation factor.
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
        grow, see ``critic_loss_terms``). Both are exactly CQL(H) when k ≡ 1.
    :param optimality_weighting: Weight critic and behavior updates by w; False ⇒ w ≡ 1.
    :param weight_temperature: τ of w_i = exp(q_i/τ) / mean_{j∈C(i)} exp(q_j/τ), in units of Q.
    :param weight_clip: Upper clip of w (None: no clip).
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

    def __init__(
        self,
        policy: str | type[RCQLPolicy],
        env: GymEnv | str,
        dataset: Any = None,
        learning_rate: float | Any = 3e-4,
        actor_learning_rate: float = 3e-5,
        behavior_lr: float = 1e-4,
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
        check_hyperparams("rcql", locals())  # types and ranges: rcql_sb3/params.py
        check_action_space(env, "RCQL")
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
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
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

    def _buffer_cluster_size(self) -> int | None:
        # Only the optimality weights use state clusters: CQL mode and relaxation-only runs build none.
        return self.cluster_size if self.optimality_weighting else None

    def _setup_model(self) -> None:
        if issubclass(self.policy_class, RCQLPolicy):
            self.policy_kwargs["behavior_lr"] = self.behavior_lr
            # CQL mode never uses π_ψ / π_β' (a warm start builds a temporary π_ψ, see pretrain_behavior)
            self.policy_kwargs["use_behavior"] = self.uses_behavior
        super()._setup_model()
        # The entropy coefficient learns at the actor's rate, as in CORL.
        if self.ent_coef_optimizer is not None:
            update_learning_rate(self.ent_coef_optimizer, self.actor_learning_rate)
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
        self.train_stats = TrainStats("RCQL")
        self._refit_callback: BehaviorRefitCallback | None = None
        self._compiled_step: Any = None
        self._compile_failed = False

    def _set_log_c(self, value: float) -> None:
        self._log_c = value
        # The step reads C from this tensor, so a new C (relax_log_c="auto") needs no recompilation.
        self._log_c_tensor.fill_(value)

    def set_dataset(self, dataset: Any) -> None:
        """
        Attach a dataset (e.g. after ``load`` without one) so that ``learn`` can continue.

        :param dataset: Any form accepted by the constructor's ``dataset``.
        """
        self.replay_buffer = build_static_buffer(
            dataset,
            self.observation_space,
            self.action_space,
            self.device,
            self._buffer_cluster_size(),
            self.dataset_kwargs,
        )
        self.dataset_info = self.replay_buffer.dataset_info

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.precision == "bf16":
            return th.autocast(device_type=self.device.type, dtype=th.bfloat16)
        return contextlib.nullcontext()

    def _on_offline_training_start(self, progress_bar: bool = False) -> list[BaseCallback]:
        self._refit_callback = BehaviorRefitCallback(self.behavior_refit_freq)
        self._refit_callback.init_callback(self)
        if (self.uses_behavior or self.init_from_behavior) and not self._behavior_pretrained:
            self.pretrain_behavior(progress_bar=progress_bar)
        elif self.optimality_weighting and not self.replay_buffer.has_stored_q:
            # Continuing from a saved model on a freshly built buffer: stored Q from the current critics.
            self._refit_callback.refit()
        return [self._refit_callback] if self.uses_behavior else []

    # ------------------------------------------------------------ pre-training

    def pretrain_behavior(
        self, n_steps: int | None = None, progress_bar: bool = False, log_interval: int | None = None
    ) -> None:
        """
        Alg. 1 "Require" and lines 1–2: BC pre-training of π_ψ and the initial stored Q.

        π_ψ is trained by plain BC (w ≡ 1). [reading] Q^{π_β} is fitted in the same phase by SARSA on
        the dataset's own next actions (π_ψ's action where the episode has no next step), so no
        out-of-distribution action is ever evaluated; the stored Q of every sample starts from it.
        ``learn`` calls it before its first step; it may also be called on its own before ``learn``.

        In CQL mode (``init_from_behavior=True``) π_ψ is a temporary network that only warm-starts the
        actor: the model keeps no behavior networks.

        :param n_steps: Gradient steps (default ``behavior_pretrain_steps``).
        :param progress_bar: Show a progress bar of these steps (tqdm + rich, as SB3's).
        :param log_interval: Dump the ``pretrain/`` statistics every this many steps (default: a tenth
            of ``n_steps``, at most 1000).
        """
        if self.replay_buffer is None:
            raise ValueError(
                "RCQL has no dataset to pre-train on: pass dataset=... or call set_dataset first."
            )
        if getattr(self, "_logger", None) is None:  # learn() configures SB3's logger; on its own: stdout
            self._logger = configure_logger(self.verbose)
        n_steps = self.behavior_pretrain_steps if n_steps is None else n_steps
        log_interval = log_interval or max(1, min(1000, n_steps // 10))
        bar = None
        if progress_bar:
            from stable_baselines3.common.callbacks import tqdm  # tqdm.rich, with SB3's warning filter

            bar = tqdm(total=n_steps, desc="pre-training")
        start = time.time()
        behavior = self.policy.behavior
        if behavior is None:
            behavior = self.policy.make_behavior()
            set_obs_normalization(behavior, self.replay_buffer.obs_mean, self.replay_buffer.obs_std)
        sarsa = sarsa_target = None
        if self.optimality_weighting:
            sarsa = self.policy.make_critic()
            sarsa_target = self.policy.make_critic()
            for critic in (sarsa, sarsa_target):
                critic.features_extractor.set_statistics(
                    self.replay_buffer.obs_mean, self.replay_buffer.obs_std
                )
            sarsa_target.load_state_dict(sarsa.state_dict())
            sarsa_target.set_training_mode(False)
            sarsa_optimizer = self.policy.optimizer_class(sarsa.parameters(), lr=self.lr_schedule(1))
        stats = TrainStats("RCQL pre-training")
        for step in range(1, n_steps + 1):
            data = self.replay_buffer.sample(self.batch_size)
            with self._autocast():
                mean, log_std, _ = behavior.get_action_dist_params(data.observations)
            nll = -squashed_gaussian_log_prob(mean, log_std, data.actions).mean()
            behavior.optimizer.zero_grad()
            nll.backward()
            behavior.optimizer.step()
            step_stats = {"behavior_nll": nll}
            if sarsa is not None:
                with th.no_grad(), self._autocast():
                    next_mean, next_log_std, _ = behavior.get_action_dist_params(data.next_observations)
                    pi_next, _ = sample_squashed_gaussian(next_mean, next_log_std)
                    next_actions = th.where(data.next_action_mask > 0, data.next_actions, pi_next)
                    next_q = sarsa_target.q_all(data.next_observations, next_actions).min(dim=0).values
                    target = data.rewards + (1.0 - data.dones) * self.gamma * next_q
                with self._autocast():
                    q = sarsa.q_all(data.observations, data.actions)
                sarsa_loss = 0.5 * (q - target).pow(2).mean(dim=(1, 2)).sum()
                sarsa_optimizer.zero_grad()
                sarsa_loss.backward()
                sarsa_optimizer.step()
                polyak_update(sarsa.parameters(), sarsa_target.parameters(), self.tau)
                step_stats["sarsa_loss"] = sarsa_loss
            stats.add(step_stats, step)  # reduce() below checks for NaN/inf at least every 1000 steps
            if bar is not None:
                bar.update(1)
            if step % log_interval == 0 or step == n_steps:
                for key, value in stats.reduce().items():
                    self.logger.record(f"pretrain/{key}", value)
                self.logger.record("pretrain/steps", step)
                self.logger.record("pretrain/time_elapsed", int(time.time() - start), exclude="tensorboard")
                if step < n_steps:  # the last row also gets the stored Q below
                    self.logger.dump(step=step)
        if bar is not None:
            bar.close()
        if self.uses_behavior:
            self.sync_behavior_target()
        if self.relaxation:
            self.logger.record("pretrain/relax_log_c", self._log_c)
        if sarsa_target is not None:
            q = self.refresh_stored_q(sarsa_target)
            self.logger.record("pretrain/stored_q_mean", float(q.mean()))
        if n_steps > 0:  # at the pre-training step: TensorBoard's pretrain/ curves are over those steps
            self.logger.dump(step=n_steps)
        if self.init_from_behavior:
            self.actor.load_state_dict(behavior.state_dict())
            if sarsa is not None:
                self.critic.load_state_dict(sarsa.state_dict())
                self.critic_target.load_state_dict(sarsa_target.state_dict())
        self._behavior_pretrained = True

    @property
    def log_c(self) -> float:
        """log C of the relaxation factor in use (derived from the data with ``relax_log_c="auto"``)."""
        return self._log_c

    def sync_behavior_target(self) -> None:
        """
        π_β' ← π_ψ (Alg. 1 line 9); with ``relax_log_c="auto"`` also log C from the new π_β'.
        """
        self.policy.sync_behavior_target()
        if self.relax_log_c == "auto":
            self._set_log_c(self.data_log_c(self.relax_c_quantile))

    @th.no_grad()
    def data_log_c(self, quantile: float, batch_size: int = 65536) -> float:
        """
        The ``quantile`` of log π_β'(a|s) over every (s, a) of the dataset (``relax_log_c="auto"``).

        :param quantile: q in (0, 1).
        :param batch_size: Transitions per forward pass.
        :return: log C such that a share q of the dataset's actions has π_β'(a|s) < C.
        """
        assert self.replay_buffer is not None
        behavior = self.policy.behavior_target
        log_density = th.empty(self.replay_buffer.size())
        for index, obs, actions in self.replay_buffer.iter_batches(batch_size):
            mean, log_std, _ = behavior.get_action_dist_params(obs)
            log_density[index] = squashed_gaussian_log_prob(mean.float(), log_std.float(), actions).cpu()
        return float(th.quantile(log_density, quantile))

    def refresh_stored_q(self, critic: Any = None, batch_size: int = 65536) -> np.ndarray:
        """
        Alg. 1 line 2 / Sec. 3.3: store min_j Q_j(s_i, a_i) for every dataset sample, from which the
        buffer recomputes the optimality weights w.

        :param critic: The ensemble to evaluate (default: the target critics Q̄).
        :param batch_size: Transitions per forward pass.
        :return: (N,) the stored Q values.
        """
        buffer = self.offline_buffer  # the dataset, also while fine-tuning on a mixed buffer
        assert buffer is not None
        critic = self.critic_target if critic is None else critic
        was_training = self.policy.training
        self.policy.set_training_mode(False)
        q = np.empty(buffer.size(), dtype=np.float32)
        with th.no_grad():
            for index, obs, actions in buffer.iter_batches(batch_size):
                q[index] = critic.q_all(obs, actions).min(dim=0).values.squeeze(-1).float().cpu().numpy()
        self.policy.set_training_mode(was_training)
        buffer.set_stored_q(q, temperature=self.weight_temperature, clip=self.weight_clip)
        return q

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

    def critic_loss_terms(
        self,
        q_data: th.Tensor,
        q_ood: th.Tensor,
        log_proposal: th.Tensor,
        k_ood: th.Tensor,
        k_data: th.Tensor,
        target_q: th.Tensor,
        weights: th.Tensor,
    ) -> dict[str, th.Tensor]:
        """
        Eq. 17 for every critic, summed over critics, averaged over the batch.

            η·w·( E_p[k·Q(s,a)] + H_p − k_D·Q(s,a_D) )       relaxed CQL(H) penalty
          − η·w·( E_p[k] − k_D )·Q(s,a_D)                     compensation (Eq. 13)
          + ½·w·( Q(s,a_D) − y )²                             weighted Bellman error

        [reading] ``penalty_form="weighted"`` (default). CQL(H) pushes Q down under p =
        softmax_a(Q(s,a) − log μ(a)) over the importance-sampled proposals, the maximiser of
        E_p[Q] + H(p); Eq. 17's E_{a~π}[k·Q] is taken with π := p, so each sampled action's share p_a of
        the push-down is scaled by k_a, and its value is written as LSE + E_p[(k − 1)·Q] (H_p above:
        LSE − E_p[Q], detached p) so that k ≡ 1 gives CQL(H)'s value exactly. The compensation's E_π[k]
        is taken under the same p, so the mass pushed down, E_p[k], equals the mass pushed up on
        Q(s, a_D), k_D + (E_p[k] − k_D), for every state: Eq. 13's balance. Where the policy's own
        actions dominate p and lie where π_β' is dense (k ≈ 0), neither push acts, which is the
        relaxation the thesis intends.

        ``penalty_form="logits_mean"`` (the SPEC's first reading) puts k inside the log-sum-exp,
        LSE_a[k·Q − log μ], and takes E_μ[k] as the plain mean over the proposals. k then also removes
        Q from the logits of dense actions, so the soft-max mass moves to the uniform proposals far
        from the data while Q(s, a_D) is pushed up by η·E_μ[k] with nothing pushed down near it; on
        bench/hopper/medium-v0 (w ≡ 1) its Bellman error grew 2.6 → 10 → 18 over 1,500 steps where
        CQL's stayed ≈ 2–5 (benchmarks/RESULTS.md, "RCQL diagnosis"). With k ≡ 1 both forms have
        E[k] = 1 exactly, zero compensation and CQL(H)'s loss.

        :param q_data: (n_critics, B, 1) Q(s, a_D).
        :param q_ood: (n_critics, B, M) Q(s, a) of the sampled actions.
        :param log_proposal: (B, M) log μ(a) of each sampled action under its proposal.
        :param k_ood: (B, M) relaxation factors of the sampled actions.
        :param k_data: (B, 1) relaxation factor of the data action.
        :param target_q: (B, 1) Bellman target y.
        :param weights: (B, 1) optimality weights w.
        :return: named loss terms (``critic_loss`` is the one to minimise).
        """
        if self.penalty_form == "weighted":
            # p: CQL(H)'s soft-max over the importance-sampled proposals (the maximiser of E_p[Q] + H(p)),
            # the π of Eq. 17's E_{a~π}[k·Q]. The value is CQL(H)'s log-sum-exp plus E_p[(k − 1)·Q],
            # whose gradient is p·k per action: exactly CQL(H)'s when k ≡ 1.
            logits = q_ood - log_proposal
            lse = th.logsumexp(logits, dim=-1, keepdim=True)
            with th.no_grad():
                soft = th.softmax(logits, dim=-1)
                # E_p[k]; a ratio of identical sums when k ≡ 1, hence exactly 1.0 there
                k_mu = (soft * k_ood).sum(dim=-1, keepdim=True) / soft.sum(dim=-1, keepdim=True)
            pushed_down = lse + (soft * (k_ood - 1.0) * q_ood).sum(dim=-1, keepdim=True)
        else:  # "logits_mean": k inside the log-sum-exp, E_μ[k] as the plain mean over the proposals
            logits = k_ood * q_ood - log_proposal
            lse = th.logsumexp(logits, dim=-1, keepdim=True)
            pushed_down = lse
            k_mu = k_ood.detach().mean(dim=-1, keepdim=True).expand_as(q_data)
        penalty = pushed_down - k_data * q_data
        compensation = -(k_mu - k_data) * q_data
        bellman = 0.5 * (q_data - target_q).pow(2)
        per_sample = self.cql_alpha * weights * (penalty + compensation) + weights * bellman
        return {
            "critic_loss": per_sample.mean(dim=(1, 2)).sum(),
            "cql_penalty": penalty.mean(),
            "compensation": compensation.mean(),
            "bellman_error": (2.0 * bellman).mean(),
            "q_data": q_data.mean(),
            "q_ood_lse": lse.mean(),
            "k_mu": k_mu.mean(),
        }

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
        terms = self.critic_loss_terms(
            q_data=q[:, :, -1:],
            q_ood=q[:, :, :-1],
            log_proposal=log_proposal,
            k_ood=k_ood,
            k_data=k_data,
            target_q=target_q,
            weights=weights,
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
        update_learning_rate(self.critic.optimizer, self.lr_schedule(self._current_progress_remaining))
        update_learning_rate(self.actor.optimizer, self.actor_learning_rate)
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
        self.train_stats.add(stats, self.num_timesteps + 1)
        if self._online_phase and self._n_updates % FINITE_CHECK_INTERVAL == 0:
            # SB3's online loop logs per episodes (or never): check here so a NaN stops fine-tuning soon
            # and the pending statistics stay bounded.
            self.train_stats.check()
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

    # -------------------------------------------------------------- compilation

    def _compiled_gradient_step(self, data: Any, update_target: bool) -> dict[str, th.Tensor]:
        """
        :meth:`_backward` and :meth:`_optimize` under ``torch.compile``; on failure, the eager step (with
        one warning).
        """
        first_call = self._compiled_step is None
        snapshot = None
        try:
            if first_call:
                snapshot = self._training_state()
                self._compiled_step = self._compile_gradient_step()
                start = time.perf_counter()
            backward, optimize = self._compiled_step
            # Dynamo traces the backward pass into the losses' graph only with trace_autograd_ops (else a
            # graph break). The frames of Optimizer.step are shared by every optimizer of the process and
            # compiled once per optimizer (four per model): past recompile_limit Dynamo would run them
            # eagerly, so the limit is raised for these calls.
            limit = max(th._dynamo.config.recompile_limit, 64)
            with th._dynamo.config.patch(trace_autograd_ops=True, recompile_limit=limit):
                stats = backward(data)
                optimize(update_target)
        except Exception as error:  # any failure of tracing, lowering or the C++/Triton build
            self._compile_failed = True
            self._compiled_step = None
            if snapshot is not None:
                # the compiled call may have run part of the step before failing: start it again
                self._restore_training_state(snapshot)
                redo = "repeats the failed step"
            else:
                redo = "continues from the state the failed step left"
            message = str(error).strip().splitlines()[0] if str(error).strip() else ""
            warnings.warn(
                f"RCQL(compile=True): torch.compile failed ({type(error).__name__}: {message[:300]}); "
                f"training {redo} in eager mode (same losses and updates, without the speed-up).",
                RuntimeWarning,
                stacklevel=2,
            )
            for optimizer in self._optimizers().values():
                optimizer.zero_grad()
            stats = self._backward(data)
            self._optimize(update_target)
            return stats
        if first_call:
            seconds = time.perf_counter() - start
            self.logger.record("train/compile_time_s", seconds)
            if self.verbose >= 1:
                print(f"RCQL: compiled the gradient step in {seconds:.1f} s (first step included)")
        return stats

    def _compile_gradient_step(self) -> tuple[Any, Any]:
        """
        The compiled (backward, optimize) pair. Two functions, called one after the other: the optimizers'
        ``step`` breaks Dynamo's graph on purpose, and resuming after it inside the losses' frame fails.
        """
        mode = self.compile if isinstance(self.compile, str) else None
        if mode is None and self.device.type == "cuda":
            mode = "reduce-overhead"
        if self.device.type == "cuda" and mode in ("reduce-overhead", "max-autotune"):
            # Adam's step counters on the device: CUDA graphs capture no CPU tensors. Set here, after any
            # load_state_dict (which restores the saved groups' flags).
            for optimizer in self._optimizers().values():
                for group in optimizer.param_groups:
                    group["capturable"] = True
        options = {} if mode is None else {"mode": mode}
        return (
            th.compile(_own_code(self._backward), **options),
            th.compile(_own_code(self._optimize), **options),
        )

    def _training_state(self) -> dict[str, Any]:
        """Copies of everything one gradient step changes (networks, optimizers, RNG)."""
        return {
            "policy": copy.deepcopy(self.policy.state_dict()),
            "optimizers": {k: copy.deepcopy(o.state_dict()) for k, o in self._optimizers().items()},
            "log_ent_coef": self.log_ent_coef.detach().clone()
            if self.ent_coef_optimizer is not None
            else None,
            "rng": th.random.get_rng_state(),
            "cuda_rng": th.cuda.get_rng_state_all() if self.device.type == "cuda" else None,
        }

    def _restore_training_state(self, state: dict[str, Any]) -> None:
        self.policy.load_state_dict(state["policy"])
        for name, optimizer in self._optimizers().items():
            optimizer.load_state_dict(state["optimizers"][name])
            for group in optimizer.param_groups:
                for param in group["params"]:
                    param.grad = None
        if state["log_ent_coef"] is not None:
            with th.no_grad():
                self.log_ent_coef.copy_(state["log_ent_coef"])
        th.random.set_rng_state(state["rng"])
        if state["cuda_rng"] is not None:
            th.cuda.set_rng_state_all(state["cuda_rng"])

    # --------------------------------------------------------------- save/load

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "dataset",
            "train_stats",
            "_refit_callback",
            "_log_c_tensor",
            "_compiled_step",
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
        π_β' (their behavior networks and optimizer are dropped).

        :param load_path_or_dict: Path to a saved model, or a dict of state dicts (``get_parameters()``).
        :param exact_match: Every object of ``_get_torch_save_params`` must be set (SB3).
        :param device: Device on which the parameters are loaded.
        """
        params = load_path_or_dict
        if not isinstance(params, dict):
            _, params, _ = load_from_zip_file(load_path_or_dict, device=device, load_data=False)
        if self.policy.behavior is None and "policy.behavior.optimizer" in params:
            params = {k: v for k, v in params.items() if k != "policy.behavior.optimizer"}
            params["policy"] = {
                k: v
                for k, v in params["policy"].items()
                if not k.startswith(("behavior.", "behavior_target."))
            }
        super().set_parameters(params, exact_match=exact_match, device=device)


def _own_code(method: types.MethodType) -> types.MethodType:
    """
    ``method`` with a copy of its code object. Dynamo keeps one cache of compiled graphs per code object:
    with the class's own, every model of the process (a sweep, a benchmark) would add its graphs to one
    list, guard-checked at every call and capped by ``torch._dynamo.config.recompile_limit``.
    """
    func = method.__func__
    copied = types.FunctionType(
        func.__code__.replace(), func.__globals__, func.__name__, func.__defaults__, func.__closure__
    )
    return types.MethodType(copied, method.__self__)
