"""The static replay buffer RCQL samples from: an offline dataset with cluster ids, stored Q values
and optimality weights.

Layout (N transitions, stored once as float32; on CPU the torch tensors share memory with the
numpy arrays, on CUDA the tensors are device copies):

- ``observations`` / ``next_observations`` (N, 1, obs_dim) raw env units (SB3's (size, n_envs, ...)
  layout, views of (N, obs_dim) arrays);
- ``actions`` (N, 1, act_dim) scaled to [-1, 1] from the action-space bounds;
- ``rewards`` (N, 1), ``dones`` (N, 1) = 1.0 only for true terminations; ``timeouts`` (N, 1) bool
  marks truncated episode ends, which bootstrap (done = 0);
- ``next_indices`` (N,) int64: the next transition of the same episode, -1 at episode ends (gives
  the dataset's next action for SARSA-style targets);
- ``cluster_ids`` (N,) int64, ``stored_q`` (N,) float32, ``weights`` (N,) float32 (and
  ``weights_tensor``, the same values on the device).

Memory (``benchmarks/bench_data.py``): 1M HalfCheetah-shaped transitions (17-d states, 6-d
actions) hold 184.6 MiB against 160.2 MiB of raw float32 (obs, next_obs, action, reward, done),
a ratio of 1.15. The float32 observation arrays of the loaded dataset are used in place.
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import BaseBuffer, ReplayBuffer
from stable_baselines3.common.utils import get_device

from rcql_sb3.clustering import cluster_states
from rcql_sb3.data import DatasetInfo, load_dataset
from rcql_sb3.data.checks import check_space_match

__all__ = ["RCQLReplayBufferSamples", "StaticReplayBuffer"]


class RCQLReplayBufferSamples(NamedTuple):
    """
    A batch of dataset transitions; positional-compatible with SB3's ``ReplayBufferSamples`` (the
    first six fields).

    :param observations: (B, obs_dim) raw observations (the policy normalises)
    :param actions: (B, act_dim) scaled to [-1, 1]
    :param next_observations: (B, obs_dim)
    :param dones: (B, 1) 1.0 = terminated (truncation is 0)
    :param rewards: (B, 1)
    :param discounts: always None (kept for SB3 compatibility)
    :param indices: (B,) int64 dataset positions
    :param weights: (B, 1) optimality weights (1 until stored Q is set)
    :param next_actions: (B, act_dim) the dataset's next action in the episode (0 where none)
    :param next_action_mask: (B, 1) 1.0 where next_actions is real
    """

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    discounts: th.Tensor | None
    indices: th.Tensor
    weights: th.Tensor
    next_actions: th.Tensor
    next_action_mask: th.Tensor


def _tensor(array: np.ndarray, device: th.device) -> th.Tensor:
    if device.type == "cpu":
        with warnings.catch_warnings():
            # Read-only inputs (e.g. memory-mapped) are fine: these tensors are never written to.
            warnings.filterwarnings("ignore", message=".*not writable.*")
            return th.from_numpy(array)
    return th.as_tensor(array, device=device)


class StaticReplayBuffer(ReplayBuffer):
    """
    A fixed offline dataset as an SB3 replay buffer. Build it with :meth:`from_dataset`, or let an SB3
    algorithm build it with ``replay_buffer_class=StaticReplayBuffer,
    replay_buffer_kwargs=dict(dataset=...)`` (``buffer_size`` is then ignored: the dataset sets the
    size). :meth:`add`, :meth:`extend` and :meth:`reset` raise: the buffer is static.

    :param buffer_size: ignored (SB3 signature compatibility)
    :param observation_space: the env's observation space; the dataset must match it (None: the dataset's)
    :param action_space: the env's action space; the dataset must match it (None: the dataset's)
    :param device: torch device of the sampled tensors
    :param n_envs: must be 1
    :param optimize_memory_usage: must be False
    :param handle_timeout_termination: must be True (truncations always bootstrap)
    :param dataset: anything :func:`rcql_sb3.data.load_dataset` accepts
    :param cluster_size: maximum cluster size for the optimality weights; None skips clustering (every
        transition its own cluster, so the weights stay 1: enough for BC and CQL)
    :param cache_dir: cluster cache directory (see :func:`rcql_sb3.clustering.cluster_states`)
    :param download: download a Minari dataset that is not available locally
    :param std_floor: lower bound of ``obs_std``, so constant state dimensions do not blow up
    :param cluster_kwargs: further keyword arguments for :func:`rcql_sb3.clustering.cluster_states`
    :param rewards_required: refuse a dataset that offline RL cannot learn from; False (BC's data) lets
        a mapping leave out the rewards (zeros stand in and ``has_rewards`` is False) and the episode
        ends (``terminals``, or both ``timeouts`` and ``next_observations``: ``has_episodes`` is False,
        see :class:`~rcql_sb3.data.TransitionData`). Offline RL models refuse such a buffer.
    """

    observations: np.ndarray
    next_observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    dones: np.ndarray
    timeouts: np.ndarray

    def __init__(
        self,
        buffer_size: int = 0,
        observation_space: spaces.Space | None = None,
        action_space: spaces.Space | None = None,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        *,
        dataset: Any = None,
        cluster_size: int | None = 50,
        cache_dir: str | None = None,
        download: bool = False,
        std_floor: float = 1e-3,
        cluster_kwargs: dict[str, Any] | None = None,
        rewards_required: bool = True,
    ):
        if dataset is None:
            raise TypeError(
                "StaticReplayBuffer holds an offline dataset: build it with "
                "StaticReplayBuffer.from_dataset(dataset) or pass replay_buffer_kwargs=dict(dataset=...)."
            )
        if n_envs != 1:
            raise ValueError(
                f"StaticReplayBuffer stores a dataset, not parallel envs: n_envs must be 1, got {n_envs}."
            )
        if optimize_memory_usage or not handle_timeout_termination:
            raise ValueError(
                "StaticReplayBuffer keeps next observations and always bootstraps through truncations: use "
                "optimize_memory_usage=False and handle_timeout_termination=True."
            )
        if not std_floor > 0:
            raise ValueError(f"std_floor must be positive, got {std_floor}.")
        # Validation happens here, before anything is allocated (nothing half-built on bad input).
        data = load_dataset(
            dataset,
            download=download,
            observation_space=observation_space,
            action_space=action_space,
            rewards_required=rewards_required,
        )
        n = len(data)
        # BaseBuffer, not ReplayBuffer.__init__: the latter would allocate a second full-size copy.
        BaseBuffer.__init__(self, n, data.observation_space, data.action_space, device=device, n_envs=1)
        self.pos = 0
        self.full = True
        self.optimize_memory_usage = False
        self.handle_timeout_termination = True
        self.dataset_info: DatasetInfo = data.info

        obs = data.observations
        next_obs = data.next_observations
        low = self.action_space.low.astype(np.float32)
        high = self.action_space.high.astype(np.float32)
        # In place on one new array: the raw actions stay untouched (they may be the caller's).
        scaled = data.actions - low
        scaled *= 2.0 / (high - low)
        scaled -= 1.0
        np.clip(scaled, -1.0, 1.0, out=scaled)
        self._obs = obs
        self._next_obs = next_obs
        self._actions = scaled.astype(np.float32, copy=False)
        self.rewards = data.rewards.reshape(n, 1)
        self.has_rewards = data.has_rewards
        self.has_episodes = data.has_episodes
        self.dones = data.terminations.astype(np.float32).reshape(n, 1)
        self.timeouts = data.truncations.reshape(n, 1)
        self.next_indices = np.asarray(data.next_indices, dtype=np.int64)
        del data

        self.obs_mean = obs.mean(axis=0, dtype=np.float64).astype(np.float32)
        std = obs.std(axis=0, dtype=np.float64)
        self.obs_std = np.maximum(std, std_floor).astype(np.float32)

        self.cluster_size = cluster_size
        if cluster_size is None:
            self.cluster_ids = np.arange(n, dtype=np.int64)
        else:
            normalized = (obs - self.obs_mean) / self.obs_std
            self.cluster_ids = cluster_states(
                normalized, cluster_size, cache_dir=cache_dir, **(cluster_kwargs or {})
            )
            del normalized
        self.num_clusters = int(self.cluster_ids.max()) + 1
        self._cluster_counts = np.bincount(self.cluster_ids, minlength=self.num_clusters).astype(np.float64)

        self.stored_q = np.zeros(n, dtype=np.float32)
        self.weights = np.ones(n, dtype=np.float32)
        self.has_stored_q = False
        self.weight_temperature: float | None = None
        self.weight_clip: float | None = None
        self._make_views()
        self._make_tensors()

    @classmethod
    def from_dataset(
        cls,
        dataset: Any,
        observation_space: spaces.Space | None = None,
        action_space: spaces.Space | None = None,
        device: th.device | str = "auto",
        cluster_size: int | None = 50,
        cache_dir: str | None = None,
        download: bool = False,
        std_floor: float = 1e-3,
        cluster_kwargs: dict[str, Any] | None = None,
        rewards_required: bool = True,
    ) -> StaticReplayBuffer:
        """
        Build the buffer from a dataset in one vectorised pass.

        :param dataset: a Minari id, ``minari.MinariDataset``, D4RL-style mapping or
            :class:`rcql_sb3.data.TransitionData` (see :func:`rcql_sb3.data.load_dataset`). The float32
            arrays of a TransitionData are used in place, not copied.
        :param observation_space: the env's observation space; the dataset must match it
        :param action_space: the env's action space; the dataset must match it
        :param device: torch device of the sampled tensors
        :param cluster_size: maximum cluster size (None: no clustering, weights stay 1)
        :param cache_dir: cluster cache directory
        :param download: download a Minari dataset that is not available locally
        :param std_floor: lower bound of ``obs_std``
        :param cluster_kwargs: further keyword arguments for :func:`rcql_sb3.clustering.cluster_states`
        :param rewards_required: refuse a dataset that offline RL cannot learn from (False: BC's data,
            see the class)
        :return: the buffer
        """
        return cls(
            0,
            observation_space,
            action_space,
            device=device,
            dataset=dataset,
            cluster_size=cluster_size,
            cache_dir=cache_dir,
            download=download,
            std_floor=std_floor,
            cluster_kwargs=cluster_kwargs,
            rewards_required=rewards_required,
        )

    def for_model(
        self, observation_space: spaces.Space, action_space: spaces.Space, device: th.device | str
    ) -> StaticReplayBuffer:
        """
        The buffer as a model takes it for its dataset: the same transitions and clusters (shared, and
        never written), on ``device``, with stored Q values and weights of its own, not computed yet
        (the model computes them from its critics before its first step). Two models given one buffer
        therefore never train with each other's weights.

        :param observation_space: the model's observation space; the buffer's must match it
        :param action_space: the model's action space; the buffer's must match it
        :param device: torch device of the sampled tensors
        :return: the model's buffer
        :raises DatasetError: where the spaces differ
        """
        env_id = self.dataset_info.env_id
        check_space_match(self.observation_space, observation_space, "observation", env_id)
        check_space_match(self.action_space, action_space, "action", env_id)
        other = object.__new__(type(self))  # not copy.copy: its __setstate__ would build the tensors twice
        other.__dict__.update(self.__dict__)
        other.stored_q = np.zeros_like(self.stored_q)
        other.weights = np.ones_like(self.weights)
        other.has_stored_q = False
        other.weight_temperature = other.weight_clip = None
        other.device = device  # and its tensors, over its own weights
        return other

    # --------------------------------------------------------------------------------------------
    # storage
    # --------------------------------------------------------------------------------------------
    def _make_views(self) -> None:
        n = self.buffer_size
        # SB3's (buffer_size, n_envs, ...) layout, as views: no extra memory.
        self.observations = self._obs.reshape(n, 1, -1)
        self.next_observations = self._next_obs.reshape(n, 1, -1)
        self.actions = self._actions.reshape(n, 1, -1)

    def _make_tensors(self) -> None:
        device = self._device
        self._obs_t = _tensor(self._obs, device)
        self._next_obs_t = _tensor(self._next_obs, device)
        self._actions_t = _tensor(self._actions, device)
        self._rewards_t = _tensor(self.rewards, device)
        self._dones_t = _tensor(self.dones, device)
        self._next_indices_t = _tensor(self.next_indices, device)
        self.weights_tensor = _tensor(self.weights, device)

    @property
    def device(self) -> th.device:
        """Torch device of the sampled tensors; assigning it moves them (SB3's load_replay_buffer does)."""
        return self._device

    @device.setter
    def device(self, value: th.device | str) -> None:
        self._device = get_device(value)
        if "_obs" in self.__dict__:
            self._make_tensors()

    @property
    def nbytes(self) -> int:
        """Bytes of host memory held by the buffer's arrays (device copies not counted)."""
        arrays = (
            self._obs,
            self._next_obs,
            self._actions,
            self.rewards,
            self.dones,
            self.timeouts,
            self.next_indices,
            self.cluster_ids,
            self._cluster_counts,
            self.stored_q,
            self.weights,
        )
        return int(sum(a.nbytes for a in arrays))

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        # Tensors and views are rebuilt on load; pickling them would store the data twice.
        for key in list(state):
            if key.endswith("_t") or key in (
                "weights_tensor",
                "observations",
                "next_observations",
                "actions",
            ):
                del state[key]
        state["_device"] = str(self._device)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        device = state.pop("_device")
        # pickled before buffers could be built without rewards or episode ends
        state.setdefault("has_rewards", True)
        state.setdefault("has_episodes", True)
        self.__dict__.update(state)
        try:
            self._device = get_device(device)
            th.empty(0, device=self._device)
        except (RuntimeError, AssertionError):
            self._device = th.device("cpu")
        self._make_views()
        self._make_tensors()

    # --------------------------------------------------------------------------------------------
    # SB3 buffer API
    # --------------------------------------------------------------------------------------------
    def size(self) -> int:
        """
        :return: number of transitions
        """
        return self.buffer_size

    def add(self, *args: Any, **kwargs: Any) -> None:
        """Not supported: the buffer holds a fixed offline dataset."""
        raise RuntimeError("StaticReplayBuffer holds a fixed offline dataset; transitions cannot be added.")

    def extend(self, *args: Any, **kwargs: Any) -> None:
        """Not supported: the buffer holds a fixed offline dataset."""
        raise RuntimeError("StaticReplayBuffer holds a fixed offline dataset; transitions cannot be added.")

    def reset(self) -> None:
        """Not supported: the buffer holds a fixed offline dataset."""
        raise RuntimeError("StaticReplayBuffer holds a fixed offline dataset; it cannot be reset.")

    def sample(self, batch_size: int, env: Any = None) -> RCQLReplayBufferSamples:
        """
        Sample transitions uniformly with replacement, with ``torch.randint`` on the buffer's device
        (so ``torch.manual_seed`` makes it reproducible).

        :param batch_size: number of transitions
        :param env: ignored: observations are returned raw (the policy normalises them)
        :return: the batch
        """
        indices = th.randint(0, self.buffer_size, (batch_size,), device=self._device)
        return self.get_samples(indices)

    def get_samples(self, indices: th.Tensor | np.ndarray) -> RCQLReplayBufferSamples:
        """
        The transitions at the given dataset positions.

        :param indices: (B,) int positions
        :return: the batch
        """
        idx = th.as_tensor(indices, device=self._device).long().reshape(-1)
        next_idx = self._next_indices_t[idx]
        has_next = next_idx >= 0
        next_actions = self._actions_t[next_idx.clamp(min=0)]
        mask = has_next.to(th.float32).unsqueeze(1)
        return RCQLReplayBufferSamples(
            observations=self._obs_t[idx],
            actions=self._actions_t[idx],
            next_observations=self._next_obs_t[idx],
            dones=self._dones_t[idx],
            rewards=self._rewards_t[idx],
            discounts=None,
            indices=idx,
            weights=self.weights_tensor[idx].unsqueeze(1),
            next_actions=next_actions * mask,
            next_action_mask=mask,
        )

    def _get_samples(self, batch_inds: np.ndarray, env: Any = None) -> RCQLReplayBufferSamples:
        return self.get_samples(batch_inds)

    def iter_batches(self, batch_size: int = 65536) -> Iterator[tuple[slice, th.Tensor, th.Tensor]]:
        """
        Walk over the whole dataset in order, e.g. to refresh the stored Q values.

        :param batch_size: transitions per batch
        :return: iterator of ``(slice, observations, scaled actions)``, tensors on the buffer's device
        """
        if batch_size < 1:
            raise ValueError(f"batch_size must be positive, got {batch_size}.")
        for start in range(0, self.buffer_size, batch_size):
            sl = slice(start, min(start + batch_size, self.buffer_size))
            yield sl, self._obs_t[sl], self._actions_t[sl]

    # --------------------------------------------------------------------------------------------
    # stored Q and optimality weights
    # --------------------------------------------------------------------------------------------
    def set_stored_q(self, q: np.ndarray | th.Tensor, temperature: float, clip: float | None) -> None:
        """
        Store one Q value per transition and recompute the optimality weights
        w_i = exp(q_i / tau) / mean_{j in C(i)} exp(q_j / tau), then ``min(w_i, clip)``.

        Computed in float64 after subtracting each cluster's maximum of q / tau, so large |q| / tau
        neither overflows nor divides by zero (the cluster maximum contributes exp(0) = 1 to the
        mean). Unclipped weights average exactly 1 over each cluster.

        :param q: (N,) stored Q values, numpy or torch (any device)
        :param temperature: tau > 0
        :param clip: maximum weight (>= 1, since w averages 1 over a cluster), or None for no clipping
        """
        if isinstance(q, th.Tensor):
            q = q.detach().to("cpu", th.float64).numpy()
        q = np.asarray(q, dtype=np.float64).reshape(-1)
        if q.shape != (self.buffer_size,):
            raise ValueError(
                f"Expected {self.buffer_size} stored Q values (one per transition), got {q.shape[0]}."
            )
        if not np.isfinite(q).all():
            raise ValueError(
                f"Stored Q values contain NaN or inf ({int((~np.isfinite(q)).sum())} of them): "
                "the critic has diverged; lower the learning rate or check the rewards."
            )
        if not (np.isfinite(temperature) and temperature > 0):
            raise ValueError(f"temperature must be a positive number, got {temperature!r}.")
        if clip is not None and not clip >= 1:
            # w averages 1 over a cluster: a clip below 1 would cut the cluster's average sample too
            raise ValueError(
                f"clip must be a number >= 1 or None (w averages 1 over a cluster), got {clip!r}."
            )
        z = q / temperature
        cluster_max = np.full(self.num_clusters, -np.inf)
        np.maximum.at(cluster_max, self.cluster_ids, z)
        e = np.exp(z - cluster_max[self.cluster_ids])
        cluster_mean = (
            np.bincount(self.cluster_ids, weights=e, minlength=self.num_clusters) / self._cluster_counts
        )
        w = e / cluster_mean[self.cluster_ids]
        if clip is not None:
            np.minimum(w, clip, out=w)
        self.stored_q[:] = q
        self.weights[:] = w
        if self._device.type != "cpu":
            self.weights_tensor.copy_(th.from_numpy(self.weights))
        self.has_stored_q = True
        self.weight_temperature = float(temperature)
        self.weight_clip = None if clip is None else float(clip)
