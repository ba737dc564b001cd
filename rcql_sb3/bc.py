"""Behavior cloning (BC): the imitation baseline of the benchmark table (deterministic BC, as CORL's)."""

from __future__ import annotations

from typing import Any, ClassVar

import torch as th
from gymnasium import spaces
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from rcql_sb3.buffers import StaticReplayBuffer
from rcql_sb3.data import DatasetInfo, dataset_env_id
from rcql_sb3.offline import OfflineAlgorithmMixin, TrainStats
from rcql_sb3.params import check_env, check_hyperparams
from rcql_sb3.policies import BCPolicy


class BC(OfflineAlgorithmMixin, OffPolicyAlgorithm):
    """
    Behavior cloning: minimise E_D[(tanh(μ(s)) − a)²] of a tanh-Gaussian actor on normalised states
    (deterministic BC, as CORL's; the log-std head is kept for SB3's interface but not trained).

    The same ``learn``/``save``/``load``/``predict`` as :class:`rcql_sb3.RCQL`; ``predict`` always
    returns tanh of the Gaussian mean (``deterministic`` is ignored, as by SB3's TD3: the untrained
    log-std head would only add noise).

    :param policy: The policy model (``"MlpPolicy"`` = :class:`rcql_sb3.policies.BCPolicy`).
    :param env: The environment of the dataset (spaces and evaluation only; never stepped).
    :param dataset: The offline dataset (same forms as RCQL's ``dataset``; a D4RL-style mapping needs no
        ``rewards``), or None to only predict.
    :param learning_rate: Learning rate (may be a schedule). CORL's BC default, 3e-4: at 1e-4 BC was
        far from converged within the benchmark's 10k steps (halfcheetah-expert 34 vs 84 at 3e-4).
    :param batch_size: Minibatch size.
    :param dataset_kwargs: Extra arguments of ``StaticReplayBuffer.from_dataset``.
    :param stats_window_size: Window size for the rollout logging (SB3).
    :param tensorboard_log: The log location for tensorboard (if None, no logging).
    :param policy_kwargs: Additional arguments passed to the policy on creation.
    :param verbose: Verbosity level.
    :param seed: Seed for the pseudo random generators.
    :param device: Device on which the code should be run.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": BCPolicy}
    policy: BCPolicy
    hyperparameter_table = "bc"  # rcql_sb3/params.py
    learns_from_rewards = False  # a D4RL-style mapping may leave out 'rewards'

    def __init__(
        self,
        policy: str | type[BCPolicy],
        env: GymEnv | str,
        dataset: Any = None,
        learning_rate: float | Schedule = 3e-4,
        batch_size: int = 256,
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
        env = check_env(env, "BC", verbose, needed=_init_setup_model, env_id=named)
        self.dataset = dataset
        self.dataset_kwargs = dataset_kwargs
        self.dataset_info = DatasetInfo()
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size=1,
            learning_starts=0,
            batch_size=batch_size,
            # a copy without SB3's use_sde=False (a dict that went through SAC or RCQL has it; BC has no
            # gSDE to switch off, and its policy does not take the argument)
            policy_kwargs=None
            if policy_kwargs is None
            else {k: v for k, v in policy_kwargs.items() if not (k == "use_sde" and not v)},
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=None if seed is None else int(seed),  # a numpy integer too (random.seed takes no other)
            sde_support=False,
            supported_action_spaces=(spaces.Box,),
        )
        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        super()._setup_model()
        self.train_stats = TrainStats("BC")

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        """
        ``gradient_steps`` maximum-likelihood updates.

        :param gradient_steps: Number of updates.
        :param batch_size: Transitions per update.
        """
        assert isinstance(self.replay_buffer, StaticReplayBuffer)
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)  # SB3's: also logs train/learning_rate
        for _ in range(gradient_steps):
            data = self.replay_buffer.sample(batch_size)
            mean, _, _ = self.policy.actor.get_action_dist_params(data.observations)
            # Deterministic BC as in CORL: regress tanh(mean) on the data actions. The tanh-Gaussian
            # NLL regresses atanh(a), which saturated data (PPO's clipped actions, TQC's near ±1)
            # blows up to ±5: its mean then sits between modes, and tanh of it acts badly.
            mse = (th.tanh(mean) - data.actions).pow(2).mean()
            self.policy.optimizer.zero_grad()
            mse.backward()
            self.policy.optimizer.step()
            self._n_updates += 1
            # checked for NaN/inf at the logging interval (no sync per step)
            self.train_stats.add({"bc_loss": mse}, self.num_timesteps + 1)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "dataset", "train_stats"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer"], []
