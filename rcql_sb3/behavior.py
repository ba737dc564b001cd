"""RCQL's behavior side: pre-training π_ψ (and Q^{π_β}), the frozen π_β', C from the data, the stored Q.

Alg. 1 "Require" and lines 1–2, 8–9, as a mixin of :class:`rcql_sb3.rcql.RCQL`, which owns the networks
(``policy.behavior``, ``policy.behavior_target``, the critics), the static buffer and the settings
(``behavior_pretrain_steps``, ``relax_log_c``, ``relax_c_quantile``, ``weight_temperature``, ...).
:class:`~rcql_sb3.callbacks.BehaviorRefitCallback` calls :meth:`BehaviorMixin.sync_behavior_target` and
:meth:`BehaviorMixin.refresh_stored_q` every ``behavior_refit_freq`` steps.
"""

from __future__ import annotations

import time
import warnings
from typing import Any, TypeVar

import numpy as np
import torch as th
from stable_baselines3.common.utils import configure_logger, polyak_update

from rcql_sb3.offline import TrainStats
from rcql_sb3.policies import sample_squashed_gaussian, set_obs_normalization, squashed_gaussian_log_prob
from rcql_sb3.stacklevel import user_stacklevel

SelfBehaviorMixin = TypeVar("SelfBehaviorMixin", bound="BehaviorMixin")


class BehaviorMixin:
    """Behavior pre-training, π_β' synchronisation, C from the data and the stored-Q refresh of RCQL."""

    def pretrain_behavior(
        self: SelfBehaviorMixin,
        n_steps: int | None = None,
        progress_bar: bool = False,
        log_interval: int | None = None,
    ) -> SelfBehaviorMixin:
        """
        Alg. 1 "Require" and lines 1–2: BC pre-training of π_ψ and the initial stored Q.

        π_ψ is trained by plain BC (w ≡ 1). [reading] Q^{π_β} is fitted in the same phase by SARSA on
        the dataset's own next actions (π_ψ's action where the episode has no next step), so no
        out-of-distribution action is ever evaluated; the stored Q of every sample starts from it.
        ``learn`` calls it before its first step; it may also be called on its own before ``learn``.

        In CQL mode (``init_from_behavior=True``) π_ψ is a temporary network that only warm-starts the
        actor: the model keeps no behavior networks.

        A model that has already been trained (a CQL-mode model loaded with the relaxation or the
        optimality weights on) keeps its actor and critics: only π_ψ is fitted, its stored Q comes from
        its own target critics, and ``init_from_behavior`` is ignored with a warning.

        :param n_steps: Gradient steps (default ``behavior_pretrain_steps``).
        :param progress_bar: Show a progress bar of these steps (tqdm + rich, as SB3's).
        :param log_interval: Dump the ``pretrain/`` statistics every this many steps (default: a tenth
            of ``n_steps``, at most 1000).
        :return: the model itself, as ``learn`` returns it (``model.pretrain_behavior().learn(...)``).
        """
        if self.replay_buffer is None:
            raise ValueError(
                "RCQL has no dataset to pre-train on: pass dataset=... or call set_dataset first."
            )
        if getattr(self, "_logger", None) is None:  # learn() configures SB3's logger; on its own: stdout
            self._logger = configure_logger(self.verbose)
        # Alg. 1's start (SARSA's Q^{π_β}, the warm start) is for a model before its first step.
        trained = self._n_updates > 0
        if trained and self.init_from_behavior:
            kept = "only π_ψ is pre-trained" if self.uses_behavior else "nothing is pre-trained"
            warnings.warn(
                f"init_from_behavior=True is ignored: this model has already taken {self._n_updates} "
                f"gradient steps, and its actor and critics are kept ({kept}).",
                stacklevel=user_stacklevel(),
            )
            if not self.uses_behavior:  # CQL mode: π_ψ would only have warm-started the actor
                self._behavior_pretrained = True
                return self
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
        if self.optimality_weighting and not trained:
            sarsa = self.policy.make_critic()
            sarsa_target = self.policy.make_critic()
            for critic in (sarsa, sarsa_target):
                set_obs_normalization(critic, self.replay_buffer.obs_mean, self.replay_buffer.obs_std)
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
        if sarsa_target is not None or (trained and self.optimality_weighting):
            q = self.refresh_stored_q(sarsa_target)  # None: the model's own target critics
            self.logger.record("pretrain/stored_q_mean", float(q.mean()))
        if n_steps > 0:  # at the pre-training step: TensorBoard's pretrain/ curves are over those steps
            self.logger.dump(step=n_steps)
        if self.init_from_behavior and not trained:
            self.actor.load_state_dict(behavior.state_dict())
            if sarsa is not None:
                self.critic.load_state_dict(sarsa.state_dict())
                self.critic_target.load_state_dict(sarsa_target.state_dict())
        self._behavior_pretrained = True
        return self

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
        buffer = self.offline_buffer  # the dataset, also while fine-tuning on a mixed buffer
        assert buffer is not None
        behavior = self.policy.behavior_target
        log_density = th.empty(buffer.size())
        for index, obs, actions in buffer.iter_batches(batch_size):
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
