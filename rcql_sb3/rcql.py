"""Relaxed Conservative Q-Learning (RCQL), as a subclass of SB3's SAC.

Equation numbers refer to the thesis "Penalty Relaxation Techniques for Efficient Offline
Reinforcement Learning"; the readings chosen where it is ambiguous are marked [reading] and listed in
the README's algorithm section.
"""

from __future__ import annotations

import contextlib
import math
import time
from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.utils import configure_logger, polyak_update, update_learning_rate
from stable_baselines3.sac import SAC

from rcql_sb3.buffers import StaticReplayBuffer
from rcql_sb3.callbacks import BehaviorRefitCallback, compute_stored_q
from rcql_sb3.data import DatasetInfo
from rcql_sb3.finetune import FinetuneMixin
from rcql_sb3.offline import (
    OfflineAlgorithmMixin,
    TrainStats,
    build_static_buffer,
    check_finite,
)
from rcql_sb3.params import check_action_space, check_hyperparams
from rcql_sb3.policies import RCQLPolicy, sample_squashed_gaussian, squashed_gaussian_log_prob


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

    def _setup_model(self) -> None:
        if issubclass(self.policy_class, RCQLPolicy):
            self.policy_kwargs["behavior_lr"] = self.behavior_lr
        super()._setup_model()
        # The entropy coefficient learns at the actor's rate, as in CORL.
        if self.ent_coef_optimizer is not None:
            update_learning_rate(self.ent_coef_optimizer, self.actor_learning_rate)
        action_dim = int(np.prod(self.action_space.shape))
        # log ρ of the uniform density on [-1, 1]^|A|: the importance weight of uniform proposals
        self._log_uniform_density = -action_dim * math.log(2.0)
        if self.relax_log_c == "auto":
            # set from the data at every π_β' sync (the first at the end of pre-training); a loaded
            # model keeps the value it was saved with
            self._log_c = getattr(self, "_log_c", self._log_uniform_density)
        else:
            self._log_c = self._log_uniform_density if self.relax_log_c is None else float(self.relax_log_c)
        self.train_stats = TrainStats()
        self._refit_callback: BehaviorRefitCallback | None = None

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
            self.cluster_size,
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
        stats = TrainStats()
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
            check_finite(step_stats, 0, "RCQL pre-training")
            stats.add(step_stats)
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
            self._log_c = self.data_log_c(self.relax_c_quantile)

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
        q = compute_stored_q(critic, buffer, batch_size)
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
            ratio = th.exp(th.clamp(log_density - self._log_c, max=0.0))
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
    ) -> tuple[dict[str, th.Tensor], th.Tensor, th.Tensor]:
        """
        The critic loss of Eq. 17 for given sampled actions (deterministic given its inputs).

        :param observations: (B, obs_dim) dataset states s.
        :param actions: (B, A) dataset actions a_D (scaled to [-1, 1]).
        :param sampled_actions: (B, M, A) proposals a for the penalty, all evaluated at s.
        :param log_proposal: (B, M) log μ(a) of each proposal.
        :param target_q: (B, 1) Bellman target y.
        :param weights: (B, 1) optimality weights w (ones when weighting is off).
        :return: (named loss terms, k of the sampled actions (B, M), k of the data actions (B, 1)).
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
        return terms, k_ood, k_data

    # ------------------------------------------------------------------- train

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """
        ``gradient_steps`` RCQL updates (Alg. 1 lines 4–7), all losses from the same networks.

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
        # One autocast region for every forward pass of the step: weights are cast to bf16 once per
        # step, not once per call. Q values and losses stay fp32 (see EnsembleCritic).
        with self._autocast():
            losses, stats, k_ood, k_data, weights, nll = self._losses(data)
        return self._optimize(losses, stats, k_ood, k_data, weights, nll)

    def _losses(self, data: Any) -> tuple:
        obs, actions, next_obs = data.observations, data.actions, data.next_observations
        batch, n = obs.shape[0], self.n_action_samples
        # Alg. 1 line 4: w from the stored Q of the batch vs. its cluster (computed by the buffer)
        weights = data.weights if self.optimality_weighting else self._ones(batch)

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

        # --- actor, Eq. 16: E_s[α_ent·log π_φ(a|s) − min_j Q_θj(s, a)], a ~ π_φ(·|s)
        q_pi = self.critic.q_all(obs, actions_pi).min(dim=0).values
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
            random_actions = th.rand(batch, n, actions.shape[-1], device=self.device) * 2.0 - 1.0
            next_pi_actions, next_pi_log_prob = sample_squashed_gaussian(next_mean, next_log_std, n)
            pi_actions, pi_log_prob = sample_squashed_gaussian(mean.detach(), log_std.detach(), n)
            sampled = th.cat([random_actions, next_pi_actions, pi_actions], dim=1)
            log_proposal = th.cat([self._log_uniform_block(batch), next_pi_log_prob, pi_log_prob], dim=1)

        critic_terms, k_ood, k_data = self.compute_critic_loss(
            obs, actions, sampled, log_proposal, target_q, weights
        )

        # --- behavior policy, Eq. 18: E_D[−w·log π_ψ(a|s)] (plain BC when weighting is off)
        losses = {"actor_loss": actor_loss, "critic_loss": critic_terms["critic_loss"]}
        if ent_coef_loss is not None:
            losses["ent_coef_loss"] = ent_coef_loss
        nll = None
        if self.uses_behavior:
            b_mean, b_log_std, _ = self.policy.behavior.get_action_dist_params(obs)
            nll = -squashed_gaussian_log_prob(b_mean.float(), b_log_std.float(), actions)
            behavior_weights = weights.squeeze(-1)
            offline_mask = getattr(data, "offline_mask", None)
            if offline_mask is None:
                losses["behavior_loss"] = (behavior_weights * nll).mean()
            else:  # fine-tuning: π_ψ models the dataset's behavior, so only offline samples train it
                offline_mask = offline_mask.squeeze(-1)
                losses["behavior_loss"] = (
                    offline_mask * behavior_weights * nll
                ).sum() / offline_mask.sum().clamp(min=1.0)
        stats = {
            **critic_terms,
            "actor_loss": actor_loss,
            "ent_coef": ent_coef.reshape(()),
            "entropy": -log_prob.mean(),
        }
        return losses, stats, k_ood, k_data, weights, nll

    def _ones(self, batch: int) -> th.Tensor:
        if getattr(self, "_ones_cache", None) is None or self._ones_cache.shape[0] != batch:
            self._ones_cache = th.ones(batch, 1, device=self.device)
        return self._ones_cache

    def _log_uniform_block(self, batch: int) -> th.Tensor:
        """(B, n) constant log ρ of the uniform proposals, allocated once."""
        shape = (batch, self.n_action_samples)
        if getattr(self, "_log_uniform_cache", None) is None or self._log_uniform_cache.shape != shape:
            self._log_uniform_cache = th.full(shape, self._log_uniform_density, device=self.device)
        return self._log_uniform_cache

    def _optimize(
        self,
        losses: dict[str, th.Tensor],
        stats: dict[str, th.Tensor],
        k_ood: th.Tensor,
        k_data: th.Tensor,
        weights: th.Tensor,
        nll: th.Tensor | None,
    ) -> dict[str, th.Tensor]:
        check_finite(losses, self.num_timesteps + 1, "RCQL")
        # The actor loss also reaches the critic's weights: those gradients are cleared before the
        # critic's own backward, so every network steps on the losses of the same (pre-step) networks.
        if "ent_coef_loss" in losses:
            self.ent_coef_optimizer.zero_grad()
            losses["ent_coef_loss"].backward()
            self.ent_coef_optimizer.step()
        self.actor.optimizer.zero_grad()
        losses["actor_loss"].backward()
        self.critic.optimizer.zero_grad()
        losses["critic_loss"].backward()
        self.actor.optimizer.step()
        self.critic.optimizer.step()
        if "behavior_loss" in losses:
            self.policy.behavior.optimizer.zero_grad()
            losses["behavior_loss"].backward()
            self.policy.behavior.optimizer.step()

        self._n_updates += 1
        if self._n_updates % self.target_update_interval == 0:
            polyak_update(self.critic.parameters(), self.critic_target.parameters(), self.tau)

        if "ent_coef_loss" in losses:
            stats["ent_coef_loss"] = losses["ent_coef_loss"]
        if self.relaxation:
            stats["k_policy"] = k_ood.mean()
            stats["k_data"] = k_data.mean()
        else:
            stats.pop("k_mu", None)
        if nll is not None:
            stats["behavior_nll"] = nll.mean()
        if self.optimality_weighting:
            stats["weight_mean"] = weights.mean()
            stats["weight_max"] = weights.max()
        self.train_stats.add(stats)
        return stats

    # --------------------------------------------------------------- save/load

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "dataset",
            "train_stats",
            "_refit_callback",
            "_ones_cache",
            "_log_uniform_cache",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "policy.behavior.optimizer"], variables
