"""Networks for RCQL and BC: state normalisation, the fused twin critic, the behavior policy.

Everything here sits behind SB3's interfaces (``BaseFeaturesExtractor``, ``ContinuousCritic``'s
``forward(obs, actions) -> tuple``, ``SACPolicy``), so ``save``/``load``/``predict`` work unchanged.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel, BasePolicy
from stable_baselines3.common.preprocessing import get_action_dim, get_flattened_obs_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, get_actor_critic_arch
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.sac.policies import Actor, SACPolicy
from torch import nn

from rcql_sb3.stacklevel import user_stacklevel

# Actions are clamped this far inside (-1, 1) before atanh: data collected by clipping a Gaussian
# (PPO) sits exactly on the bounds, where the squashed density is infinite.
ACTION_EPS = 1e-4
_LOG2 = math.log(2.0)


class NormalizedFlattenExtractor(BaseFeaturesExtractor):
    """
    Flatten observations and standardise them with dataset statistics.

    The statistics are buffers, not parameters: they are saved with the policy (so ``predict`` on raw
    env observations works after ``load``), never trained, and untouched by Polyak updates.

    :param observation_space: The (Box) observation space.
    """

    def __init__(self, observation_space: spaces.Space) -> None:
        dim = get_flattened_obs_dim(observation_space)
        super().__init__(observation_space, dim)
        self.flatten = nn.Flatten()
        self.register_buffer("obs_mean", th.zeros(dim))
        self.register_buffer("obs_std", th.ones(dim))

    def set_statistics(self, mean: np.ndarray | th.Tensor, std: np.ndarray | th.Tensor) -> None:
        """
        :param mean: Per-dimension mean of the dataset's observations.
        :param std: Per-dimension standard deviation (already floored by the caller).
        """
        self.obs_mean.copy_(th.as_tensor(np.asarray(mean, dtype=np.float32)).reshape(-1))
        self.obs_std.copy_(th.as_tensor(np.asarray(std, dtype=np.float32)).reshape(-1))

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return (self.flatten(observations) - self.obs_mean) / self.obs_std


def set_obs_normalization(module: nn.Module, mean: np.ndarray, std: np.ndarray) -> None:
    """
    Set the statistics of every :class:`NormalizedFlattenExtractor` inside ``module``.

    :param module: A policy (or any module holding normalising extractors).
    :param mean: Dataset observation mean.
    :param std: Dataset observation standard deviation (floored).
    """
    for sub in module.modules():
        if isinstance(sub, NormalizedFlattenExtractor):
            sub.set_statistics(mean, std)


def warn_if_unnormalized(features_extractor_class: type[BaseFeaturesExtractor]) -> None:
    """Warn that a features extractor other than :class:`NormalizedFlattenExtractor` gets raw observations."""
    if not issubclass(features_extractor_class, NormalizedFlattenExtractor):
        warnings.warn(
            f"features_extractor_class={features_extractor_class.__name__} is not a "
            "NormalizedFlattenExtractor: it gets the observations as the env gives them. The dataset's "
            "mean and std are applied by NormalizedFlattenExtractor (or a subclass of it) alone.",
            UserWarning,
            stacklevel=user_stacklevel(),
        )


def squashed_gaussian_log_prob(mean: th.Tensor, log_std: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """
    Log density of ``actions`` (in [-1, 1]) under tanh(N(mean, exp(log_std))).

    Uses log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u)), which stays finite for large |u|.

    :param mean: Gaussian mean, broadcastable against ``actions``.
    :param log_std: Gaussian log standard deviation, broadcastable against ``actions``.
    :param actions: Squashed actions, last dimension is the action dimension.
    :return: Log density summed over the action dimension (shape ``actions.shape[:-1]``).
    """
    actions = actions.clamp(-1.0 + ACTION_EPS, 1.0 - ACTION_EPS)
    u = th.atanh(actions)
    z = (u - mean) * th.exp(-log_std)
    gaussian = -0.5 * z.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    log_det = 2.0 * (_LOG2 - u - nn.functional.softplus(-2.0 * u))
    return (gaussian - log_det).sum(dim=-1)


def sample_squashed_gaussian(
    mean: th.Tensor, log_std: th.Tensor, n_samples: int | None = None
) -> tuple[th.Tensor, th.Tensor]:
    """
    Reparameterised samples of tanh(N(mean, std)) and their log densities.

    :param mean: (B, A) Gaussian means.
    :param log_std: (B, A) Gaussian log standard deviations.
    :param n_samples: If given, draw this many actions per row: shapes (B, n, A) and (B, n).
        The network is evaluated once per state, not once per sample.
    :return: (actions, log_prob)
    """
    if n_samples is not None:
        mean, log_std = mean.unsqueeze(1), log_std.unsqueeze(1)
        shape = (mean.shape[0], n_samples, mean.shape[-1])
    else:
        shape = mean.shape
    noise = th.randn(shape, device=mean.device, dtype=mean.dtype)
    u = mean + noise * log_std.exp()
    log_det = 2.0 * (_LOG2 - u - nn.functional.softplus(-2.0 * u))
    gaussian = -0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)
    return th.tanh(u), (gaussian - log_det).sum(dim=-1)


class EnsembleCritic(BaseModel):
    """
    ``n_critics`` Q networks evaluated as one ensemble: stacked weights, one batched matmul per layer.

    Drop-in for SB3's ``ContinuousCritic`` (same constructor and ``forward(obs, actions)`` returning a
    tuple of ``(B, 1)`` tensors), plus :meth:`q_all` and :meth:`q_repeated` for the CQL penalty, which
    evaluates every critic on many sampled actions per state.

    The last layer always runs in float32 (outside any autocast region) so that Q values and the
    losses built on them keep full precision under ``precision="bf16"``.

    :param observation_space: Observation space.
    :param action_space: Action space.
    :param net_arch: Hidden layer sizes of each Q network.
    :param features_extractor: Features extractor (shared by the critics of the ensemble).
    :param features_dim: Number of features.
    :param activation_fn: Activation function.
    :param normalize_images: Kept for SB3 compatibility.
    :param n_critics: Number of Q networks.
    :param share_features_extractor: Whether the features extractor is shared with the actor.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 2,
        share_features_extractor: bool = True,
    ) -> None:
        super().__init__(
            observation_space,
            action_space,
            features_extractor=features_extractor,
            normalize_images=normalize_images,
        )
        if len(net_arch) == 0:
            raise ValueError("EnsembleCritic needs at least one hidden layer in net_arch (e.g. [256, 256]).")
        action_dim = get_action_dim(self.action_space)
        self.share_features_extractor = share_features_extractor
        self.n_critics = n_critics
        self.net_arch = list(net_arch)
        # In place: the pre-activation is never needed again, which saves one large buffer per layer.
        self.activation = nn.ReLU(inplace=True) if activation_fn is nn.ReLU else activation_fn()
        sizes = [features_dim + action_dim, *net_arch, 1]
        self.features_dim = features_dim
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(sizes[:-1], sizes[1:], strict=True):
            # Same init as nn.Linear, drawn independently for every member of the ensemble.
            bound = 1.0 / math.sqrt(fan_in)
            self.weights.append(nn.Parameter(th.empty(n_critics, fan_in, fan_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(th.empty(n_critics, 1, fan_out).uniform_(-bound, bound)))

    def _layer_parameters(self, frozen: bool) -> tuple[list[th.Tensor], list[th.Tensor]]:
        if frozen:
            return [w.detach() for w in self.weights], [b.detach() for b in self.biases]
        return list(self.weights), list(self.biases)

    def _tail(self, hidden: th.Tensor, weights: list[th.Tensor], biases: list[th.Tensor]) -> th.Tensor:
        """Hidden layers after the first and the float32 output layer; hidden is (n, M, h)."""
        hidden = self.activation(hidden)
        for weight, bias in zip(weights[1:-1], biases[1:-1], strict=True):
            hidden = self.activation(th.baddbmm(bias, hidden, weight))
        with th.autocast(device_type=hidden.device.type, enabled=False):
            return th.baddbmm(biases[-1], hidden.float(), weights[-1])

    def q_all(self, obs: PyTorchObs, actions: th.Tensor, frozen: bool = False) -> th.Tensor:
        """
        :param obs: (B, ...) observations.
        :param actions: (B, A) actions in [-1, 1].
        :param frozen: Evaluate with the weights detached: gradients reach the actions only, not the
            critics (the actor loss, so that one backward of all losses trains each network on its own).
        :return: (n_critics, B, 1) Q values.
        """
        return self.q_repeated(obs, actions.unsqueeze(1), frozen=frozen)

    def q_repeated(self, obs: PyTorchObs, actions: th.Tensor, frozen: bool = False) -> th.Tensor:
        """
        Q values of M actions per state: every critic on all B·M pairs in one batched matmul per layer.

        The state features are repeated per action and concatenated with the actions before the
        first layer. Splitting that layer instead (state part once per state, action part per pair,
        then a broadcast add) was measured slower on CPU in fp32 and bf16 (``benchmarks/
        bench_throughput.py --first-layer``): the broadcast add and its reduction in the
        backward pass cost more than the K = |S| + |A| columns of the GEMM they save.

        :param obs: (B, ...) observations.
        :param actions: (B, M, A) actions in [-1, 1].
        :param frozen: Evaluate with the weights detached (see :meth:`q_all`).
        :return: (n_critics, B, M) Q values.
        """
        with th.set_grad_enabled(not self.share_features_extractor and th.is_grad_enabled()):
            features = self.extract_features(obs, self.features_extractor)
        weights, biases = self._layer_parameters(frozen)
        batch, n_actions, _ = actions.shape
        pairs = th.cat([features.unsqueeze(1).expand(-1, n_actions, -1), actions], dim=-1)
        pairs = pairs.reshape(1, batch * n_actions, -1).expand(self.n_critics, -1, -1)
        hidden = th.baddbmm(biases[0], pairs, weights[0])
        return self._tail(hidden, weights, biases).view(self.n_critics, batch, n_actions)

    def q_repeated_split(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """:meth:`q_repeated` with the first layer split into state and action parts (for benchmarks)."""
        features = self.extract_features(obs, self.features_extractor)
        batch, n_actions, _ = actions.shape
        w0, b0 = self.weights[0], self.biases[0]
        state_part = th.matmul(features, w0[:, : self.features_dim])
        action_part = th.matmul(actions.reshape(batch * n_actions, -1), w0[:, self.features_dim :])
        hidden = action_part.view(self.n_critics, batch, n_actions, -1) + (state_part + b0).unsqueeze(2)
        q = self._tail(hidden.view(self.n_critics, batch * n_actions, -1), *self._layer_parameters(False))
        return q.view(self.n_critics, batch, n_actions)

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> tuple[th.Tensor, ...]:
        q = self.q_all(obs, actions)
        return tuple(q[j] for j in range(self.n_critics))

    def q1_forward(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """First critic only (SB3 ``ContinuousCritic`` interface, used by TD3-style code)."""
        return self.q_all(obs, actions)[0]

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                net_arch=self.net_arch,
                features_dim=self.features_dim,
                activation_fn=type(self.activation),
                n_critics=self.n_critics,
                share_features_extractor=self.share_features_extractor,
            )
        )
        return data


class RCQLPolicy(SACPolicy):
    """
    SAC policy with state normalisation, a fused twin critic and the behavior policy of RCQL.

    Holds, besides SAC's actor (π_φ), critics (Q_θ1, Q_θ2) and their targets:

    - ``behavior``: the learned behavior policy π_ψ (same tanh-Gaussian family and architecture
      as the actor), trained by (weighted) behavior cloning with its own optimizer;
    - ``behavior_target``: the frozen copy π_β' used inside the relaxation factor k, refreshed
      every ``behavior_refit_freq`` steps by :class:`rcql_sb3.callbacks.BehaviorRefitCallback`.

    Both are None with ``use_behavior=False`` (CQL mode, which never uses them).

    Every network standardises observations with the dataset statistics
    (:class:`NormalizedFlattenExtractor`), so ``predict`` takes raw env observations. Another
    ``features_extractor_class`` gets them raw (with a warning).

    :param observation_space: Observation space (Box).
    :param action_space: Action space (Box).
    :param lr_schedule: Learning rate schedule of actor and critic (RCQL overrides both each step).
    :param net_arch: ``dict(pi=[...], qf=[...])`` or a list used for both.
    :param activation_fn: Activation function.
    :param features_extractor_class: Features extractor (default: normalising flatten).
    :param features_extractor_kwargs: Its keyword arguments.
    :param optimizer_class: Optimizer for every network.
    :param optimizer_kwargs: Extra optimizer arguments (besides the learning rate).
    :param n_critics: Number of critics (2: the thesis's point is EDAC-level results with two).
    :param behavior_lr: Learning rate of the behavior policy π_ψ.
    :param use_behavior: Build π_ψ, π_β' and π_ψ's optimizer (RCQL sets False in CQL mode).
    :param kwargs: Further ``SACPolicy`` arguments (gSDE is not supported).
    """

    critic: EnsembleCritic
    critic_target: EnsembleCritic

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = NormalizedFlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        behavior_lr: float = 1e-4,
        use_behavior: bool = True,
        **kwargs: Any,
    ) -> None:
        if kwargs.get("use_sde"):
            raise ValueError(
                "RCQL does not support gSDE (use_sde=True): the behavior density needs a Gaussian head."
            )
        warn_if_unnormalized(features_extractor_class)
        self.behavior_lr = behavior_lr
        self.use_behavior = use_behavior
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch if net_arch is not None else dict(pi=[256, 256], qf=[256, 256]),
            activation_fn=activation_fn,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            n_critics=n_critics,
            **kwargs,
        )

    def _build(self, lr_schedule: Schedule) -> None:
        super()._build(lr_schedule)
        self.behavior: Actor | None = None
        self.behavior_target: Actor | None = None
        if self.use_behavior:
            self.behavior = self.make_behavior()
            self.behavior_target = self.make_actor()
            self.behavior_target.load_state_dict(self.behavior.state_dict())
            self.behavior_target.set_training_mode(False)
            self.behavior_target.requires_grad_(False)

    def make_behavior(self) -> Actor:
        """
        A fresh behavior policy π_ψ (the actor's family and architecture) with its own optimizer, on
        unit observation statistics (the caller sets the dataset's, see :meth:`set_obs_normalization`).
        """
        behavior = self.make_actor()
        behavior.optimizer = self.optimizer_class(
            behavior.parameters(), lr=self.behavior_lr, **self.optimizer_kwargs
        )
        return behavior

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> EnsembleCritic:
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return EnsembleCritic(**critic_kwargs).to(self.device)

    def set_obs_normalization(self, mean: np.ndarray, std: np.ndarray) -> None:
        """
        Set the observation statistics of every network (actor, critics, targets, behavior).

        :param mean: Dataset observation mean.
        :param std: Dataset observation standard deviation (floored).
        """
        set_obs_normalization(self, mean, std)

    def sync_behavior_target(self) -> None:
        """π_β' ← π_ψ (Alg. 1 lines 8–9)."""
        if self.behavior is None:
            raise RuntimeError("This policy was built with use_behavior=False: it has no π_ψ / π_β' to sync.")
        self.behavior_target.load_state_dict(self.behavior.state_dict())

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(behavior_lr=self.behavior_lr, use_behavior=self.use_behavior)
        return data

    def set_training_mode(self, mode: bool) -> None:
        super().set_training_mode(mode)
        if self.behavior is not None:
            self.behavior.set_training_mode(mode)


MlpPolicy = RCQLPolicy


class BCPolicy(BasePolicy):
    """
    Behavior-cloning policy: one tanh-Gaussian actor (SB3's SAC ``Actor``) on normalised states.

    :param observation_space: Observation space (Box).
    :param action_space: Action space (Box).
    :param lr_schedule: Learning rate schedule.
    :param net_arch: Hidden layer sizes (a list, or ``dict(pi=[...])``).
    :param activation_fn: Activation function.
    :param features_extractor_class: Features extractor (default: normalising flatten).
    :param features_extractor_kwargs: Its keyword arguments.
    :param optimizer_class: Optimizer.
    :param optimizer_kwargs: Extra optimizer arguments.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        features_extractor_class: type[BaseFeaturesExtractor] = NormalizedFlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        warn_if_unnormalized(features_extractor_class)
        super().__init__(
            observation_space,
            action_space,
            features_extractor_class,
            features_extractor_kwargs,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            squash_output=True,
        )
        self.net_arch = net_arch if net_arch is not None else [256, 256]
        actor_arch, _ = get_actor_critic_arch(self.net_arch)
        self.activation_fn = activation_fn
        self.actor = Actor(
            observation_space,
            action_space,
            net_arch=actor_arch,
            features_extractor=self.make_features_extractor(),
            features_dim=get_flattened_obs_dim(observation_space),
            activation_fn=activation_fn,
        )
        self.optimizer = self.optimizer_class(
            self.actor.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs
        )

    def set_obs_normalization(self, mean: np.ndarray, std: np.ndarray) -> None:
        """Set the dataset observation statistics (see :class:`NormalizedFlattenExtractor`)."""
        set_obs_normalization(self, mean, std)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            dict(
                net_arch=self.net_arch,
                activation_fn=self.activation_fn,
                lr_schedule=self._dummy_schedule,
                optimizer_class=self.optimizer_class,
                optimizer_kwargs=self.optimizer_kwargs,
                features_extractor_class=self.features_extractor_class,
                features_extractor_kwargs=self.features_extractor_kwargs,
            )
        )
        # SB3's BaseModel records it, and this policy does not take it (its extractor standardises)
        data.pop("normalize_images", None)
        return data

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        return self._predict(obs, deterministic=deterministic)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        # Always tanh of the mean, as SB3's TD3 ignores ``deterministic``: BC regresses the mean only, and
        # sampling with the untrained log-std head would add noise of about unit scale.
        return self.actor(observation, deterministic=True)
