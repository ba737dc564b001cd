"""SB3's online replay buffers next to the offline dataset: the mixed buffer of offline → online
fine-tuning, and the episodes of a saved SB3 replay buffer (for turning it into a Minari dataset).

- :class:`MixedReplayBuffer` adds env transitions to an SB3 ``ReplayBuffer`` and samples every batch
  from both it and a :class:`rcql_sb3.buffers.StaticReplayBuffer`, a fixed fraction from each
  (RLPD's symmetric sampling at 0.5).
- :func:`replay_buffer_episodes` reads the episodes back out of a ``ReplayBuffer`` written by
  ``save_replay_buffer``, in both of SB3's layouts (``optimize_memory_usage`` or not).
"""

from __future__ import annotations

import warnings
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer

from rcql_sb3.buffers import StaticReplayBuffer
from rcql_sb3.stacklevel import user_stacklevel

__all__ = ["MixedReplayBuffer", "MixedReplayBufferSamples", "replay_buffer_episodes"]


class MixedReplayBufferSamples(NamedTuple):
    """
    A batch of offline and online transitions, offline ones first; the fields of
    :class:`rcql_sb3.buffers.RCQLReplayBufferSamples` (positional-compatible), plus ``offline_mask``.

    Online transitions have index -1, weight 1 and no dataset next action (mask 0).

    :param observations: (B, obs_dim) raw observations, float32
    :param actions: (B, act_dim) scaled to [-1, 1]
    :param next_observations: (B, obs_dim)
    :param dones: (B, 1) 1.0 = terminated (a time-limit truncation is 0)
    :param rewards: (B, 1)
    :param discounts: always None
    :param indices: (B,) int64 dataset positions, -1 for online transitions
    :param weights: (B, 1) optimality weights of offline transitions, 1 for online ones
    :param next_actions: (B, act_dim) the dataset's next action (0 where none, and online)
    :param next_action_mask: (B, 1) 1.0 where next_actions is real
    :param offline_mask: (B, 1) 1.0 for offline transitions, 0.0 for online ones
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
    offline_mask: th.Tensor


class MixedReplayBuffer:
    """
    An offline dataset and an online SB3 replay buffer sampled together, as one replay buffer for SB3's
    ``collect_rollouts`` and an algorithm's ``train``: :meth:`add` stores env transitions in the online
    buffer, :meth:`sample` draws ``round(offline_fraction · batch_size)`` transitions from the offline
    dataset and the rest from the online buffer (each uniformly, with replacement).

    Neither buffer is copied. Pickling keeps only the online part (the dataset is rebuilt from its id),
    but an algorithm should save ``online`` itself: a plain ``ReplayBuffer`` that any SB3 tool reads.

    :param offline: the offline dataset
    :param online: the online replay buffer (same spaces as the dataset; next observations stored,
        i.e. ``optimize_memory_usage=False``)
    :param offline_fraction: share of each batch drawn from the offline dataset, in [0, 1]
    """

    def __init__(self, offline: StaticReplayBuffer, online: ReplayBuffer, offline_fraction: float = 0.5):
        check_offline_fraction(offline_fraction)
        if not isinstance(offline, StaticReplayBuffer):
            raise TypeError(f"offline must be a StaticReplayBuffer, got {type(offline).__name__}.")
        if not isinstance(online, ReplayBuffer) or isinstance(online, (StaticReplayBuffer, DictReplayBuffer)):
            raise TypeError(
                f"online must be an SB3 ReplayBuffer with Box observations, got {type(online).__name__}."
            )
        for kind in ("observation", "action"):
            offline_space = getattr(offline, f"{kind}_space")
            online_space = getattr(online, f"{kind}_space")
            if offline_space.shape != online_space.shape:
                raise ValueError(
                    f"The online buffer's {kind} space {online_space} does not match the dataset's "
                    f"{offline_space}: fine-tune in the env the dataset was collected in."
                )
        if online.optimize_memory_usage:
            raise ValueError(
                "The online buffer must store next observations (optimize_memory_usage=False): the "
                "memory-optimized layout loses the observation after an episode's last step."
            )
        self.offline = offline
        self.online = online
        self.offline_fraction = float(offline_fraction)
        self._constants: dict[tuple[int, int], tuple[th.Tensor, ...]] = {}

    @property
    def device(self) -> th.device:
        """Torch device of the sampled tensors (the offline dataset's)."""
        return self.offline.device

    def size(self) -> int:
        """:return: number of transitions sampled from: the dataset's plus the online buffer's."""
        return self.offline.size() + self.online.size()

    # SAC's buffer is the online one: a callback written for SAC reads its fill state here
    @property
    def pos(self) -> int:
        """The online buffer's next write position (SB3's ``ReplayBuffer.pos``)."""
        return self.online.pos

    @property
    def full(self) -> bool:
        """Whether the online buffer has wrapped around (SB3's ``ReplayBuffer.full``)."""
        return self.online.full

    @property
    def buffer_size(self) -> int:
        """The online buffer's capacity per env (SB3's ``ReplayBuffer.buffer_size``)."""
        return self.online.buffer_size

    @property
    def n_envs(self) -> int:
        """The online buffer's number of envs."""
        return self.online.n_envs

    def add(
        self,
        obs: np.ndarray,
        next_obs: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """Store env transitions in the online buffer (SB3's ``ReplayBuffer.add`` arguments)."""
        self.online.add(obs, next_obs, action, reward, done, infos)

    def offline_batch_size(self, batch_size: int) -> int:
        """:return: how many of ``batch_size`` transitions :meth:`sample` draws from the dataset."""
        return int(round(self.offline_fraction * batch_size))

    def sample(self, batch_size: int, env: Any = None) -> MixedReplayBufferSamples:
        """
        A batch of ``offline_batch_size(batch_size)`` dataset transitions followed by online ones.

        :param batch_size: number of transitions
        :param env: ignored: observations and rewards are returned raw (the policy normalises)
        :return: the batch, float32 on the dataset's device
        """
        n_off = self.offline_batch_size(batch_size)
        n_on = batch_size - n_off
        if n_on > 0 and self.online.size() == 0:
            raise RuntimeError(
                "The online buffer is empty: collect env transitions before sampling "
                "(or use offline_fraction=1)."
            )
        off = self.offline.sample(n_off)
        if n_on == 0:
            on_weights, on_indices, on_next_actions, on_mask, offline_mask = self._constant_parts(n_off, 0)
            return MixedReplayBufferSamples(*off, offline_mask=offline_mask)
        # Raw observations and rewards (env=None): the offline ones are raw, the policy normalises both.
        on = self.online.sample(n_on, env=None)
        device = self.device
        on_weights, on_indices, on_next_actions, on_mask, offline_mask = self._constant_parts(n_off, n_on)

        def cat(offline_part: th.Tensor, online_part: th.Tensor) -> th.Tensor:
            return th.cat([offline_part, online_part.to(device=device, dtype=th.float32)])

        return MixedReplayBufferSamples(
            observations=cat(off.observations, on.observations),
            actions=cat(off.actions, on.actions),
            next_observations=cat(off.next_observations, on.next_observations),
            dones=cat(off.dones, on.dones),
            rewards=cat(off.rewards, on.rewards),
            discounts=None,
            indices=th.cat([off.indices, on_indices]),
            weights=th.cat([off.weights, on_weights]),
            next_actions=th.cat([off.next_actions, on_next_actions]),
            next_action_mask=th.cat([off.next_action_mask, on_mask]),
            offline_mask=offline_mask,
        )

    def _constant_parts(self, n_off: int, n_on: int) -> tuple[th.Tensor, ...]:
        """The online part's fixed fields and the offline mask, allocated once per split."""
        key = (n_off, n_on)
        if key not in self._constants:
            device = self.device
            act_dim = int(np.prod(self.offline.action_space.shape))
            offline_mask = th.cat([th.ones(n_off, 1, device=device), th.zeros(n_on, 1, device=device)])
            self._constants[key] = (
                th.ones(n_on, 1, device=device),
                th.full((n_on,), -1, dtype=th.int64, device=device),
                th.zeros(n_on, act_dim, device=device),
                th.zeros(n_on, 1, device=device),
                offline_mask,
            )
        return self._constants[key]

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["offline"] = None  # the dataset is rebuilt from its id, never pickled with the online data
        state["_constants"] = {}
        return state


def check_offline_fraction(offline_fraction: float) -> None:
    """:raises ValueError: unless ``offline_fraction`` is a number in [0, 1]."""
    if not (isinstance(offline_fraction, (int, float)) and 0.0 <= float(offline_fraction) <= 1.0):
        raise ValueError(
            f"offline_fraction must be in [0, 1] (the share of each batch drawn from the offline dataset; "
            f"0.5 is RLPD's symmetric sampling), got {offline_fraction!r}."
        )


# ------------------------------------------------------------------------------------------------
# SB3 replay buffer -> episodes
# ------------------------------------------------------------------------------------------------


class ReplayEpisodes(NamedTuple):
    """
    The episodes of a replay buffer and what the conversion could not keep exactly.

    :param episodes: dicts of ``observations`` (T+1, obs_dim), ``actions`` (T, act_dim) in env units,
        ``rewards``, ``terminations``, ``truncations`` (T,): the input of
        :func:`rcql_sb3.data.write_minari_dataset`
    :param n_transitions: transitions in ``episodes``
    :param n_dropped: transitions left out because their next observation is not in the buffer
    :param n_placeholder_obs: terminated episodes whose final observation is not in the buffer (a copy
        of the last observation stands in; no target bootstraps from it)
    :param n_inferred_truncations: episode ends taken for time-limit truncations from their length
        (buffers without ``timeouts``)
    :param n_cut: episodes cut (truncated) where the env was reset without an episode end: the next
        stored observation is not the transition's next observation (a second ``learn`` call, or a
        ``load`` that reset the env)
    """

    episodes: list[dict[str, np.ndarray]]
    n_transitions: int
    n_dropped: int
    n_placeholder_obs: int
    n_inferred_truncations: int
    n_cut: int = 0


def replay_buffer_episodes(
    buffer: ReplayBuffer,
    action_space: spaces.Box | None = None,
    max_episode_steps: int | None = None,
) -> ReplayEpisodes:
    """
    The episodes stored in an SB3 ``ReplayBuffer`` (e.g. one written by ``save_replay_buffer``), in the
    order they were collected, each parallel env's on its own.

    - Episodes end at ``dones``. With ``handle_timeout_termination`` (SB3's default), SB3 stored
      ``info["TimeLimit.truncated"]`` in ``timeouts``: those ends are truncations, the others
      terminations. Without it (required by ``optimize_memory_usage``), an end after exactly
      ``max_episode_steps`` steps is taken for a truncation, every other end for a termination.
    - The transitions after the last end (an episode still running when the buffer was saved) form a
      truncated episode. In a full buffer the oldest episode starts where it was overwritten (so
      without ``timeouts`` its length is not its episode's, and a time-limit end of it cannot be
      told from a termination: it is recorded as one).
    - An episode is also cut, truncated, where the env was reset without an end: SB3's ``learn``
      resets the env at its start (a second ``learn`` call, ``load`` then ``learn(...,
      reset_num_timesteps=False)``) and stores no ``done`` for the unfinished episode, so there the
      stored next observation differs from the next transition's observation. In the
      ``optimize_memory_usage`` layout such a reset cannot be seen (the next observation is the next
      slot's observation by construction).
    - Next observations are the stored ones, so they are right across episode ends. In SB3's
      ``optimize_memory_usage`` layout the observation after an episode's last step is overwritten by
      the next episode's first observation (it is not in the buffer): a terminated episode keeps its
      last step with a copy of its last observation as the final one (a termination never bootstraps
      from it); a truncated one ends one step earlier, still truncated, so every next observation kept
      is a real one.
    - Actions are mapped back from SB3's [-1, 1] to the action space's units.

    :param buffer: the replay buffer (Box observations and actions)
    :param action_space: the env's action space (default: the buffer's)
    :param max_episode_steps: the time limit, for buffers without ``timeouts`` (None: every end without
        a ``timeouts`` flag is a termination)
    :return: the episodes and the conversion's counts
    """
    if isinstance(buffer, DictReplayBuffer) or not isinstance(buffer, ReplayBuffer):
        raise TypeError(
            f"Expected an SB3 ReplayBuffer with Box observations, got {type(buffer).__name__} "
            "(Dict observations and HER buffers cannot become Minari datasets here)."
        )
    action_space = buffer.action_space if action_space is None else action_space
    for space, kind in ((buffer.observation_space, "observation"), (action_space, "action")):
        if not isinstance(space, spaces.Box):
            raise TypeError(f"The replay buffer's {kind} space must be a Box, got {space}.")
    size, n_envs = buffer.buffer_size, buffer.n_envs
    optimized = bool(buffer.optimize_memory_usage)
    if not buffer.full and buffer.pos == 0:
        raise ValueError("The replay buffer is empty: there is nothing to convert.")
    if buffer.full:
        # Oldest first. In the memory-optimized layout the slot at `pos` holds the newest next
        # observation, not its own transition's observation (SB3 never samples it either).
        start = buffer.pos + 1 if optimized else buffer.pos
        order = (start + np.arange(size - 1 if optimized else size)) % size
    else:
        order = np.arange(buffer.pos)
    has_timeouts = bool(getattr(buffer, "handle_timeout_termination", False))
    low = action_space.low.astype(np.float64)
    high = action_space.high.astype(np.float64)

    episodes: list[dict[str, np.ndarray]] = []
    n_dropped = n_placeholder = n_inferred = n_cut = 0
    for env_index in range(n_envs):
        obs = buffer.observations[order, env_index]
        if optimized:
            next_obs = buffer.observations[(order + 1) % size, env_index]
        else:
            next_obs = buffer.next_observations[order, env_index]
        scaled = buffer.actions[order, env_index].astype(np.float64)
        actions = np.clip(low + 0.5 * (scaled + 1.0) * (high - low), low, high).astype(np.float32)
        rewards = buffer.rewards[order, env_index].astype(np.float64)
        timeouts = (
            buffer.timeouts[order, env_index].astype(bool) if has_timeouts else np.zeros(len(order), bool)
        )
        ends = buffer.dones[order, env_index].astype(bool) | timeouts
        if not optimized:  # a reset without an end: the stored next observation is not the next one
            gaps = np.zeros(len(order), dtype=bool)
            flat = obs.reshape(len(order), -1)
            gaps[:-1] = np.any(next_obs.reshape(len(order), -1)[:-1] != flat[1:], axis=1) & ~ends[:-1]
            n_cut += int(gaps.sum())
            ends = ends | gaps
            timeouts = timeouts | gaps  # cut, not terminated: a target may bootstrap from its next obs
        # Where each episode ends (inclusive); the transitions after the last end are an open episode.
        end_positions = list(np.flatnonzero(ends))
        if not end_positions or end_positions[-1] != len(order) - 1:
            end_positions.append(len(order) - 1)
        first = 0
        for last in end_positions:
            length = last - first + 1
            ended = bool(ends[last])
            truncated = bool(timeouts[last]) or not ended
            if ended and not has_timeouts and max_episode_steps is not None and length == max_episode_steps:
                truncated = True
                n_inferred += 1
            final_obs = next_obs[last]
            # Memory-optimized: after an episode end the next add overwrote the next observation, unless
            # the end is the newest transition in the buffer.
            lost = optimized and ended and last != len(order) - 1
            steps = slice(first, last + 1)
            if lost and truncated:
                n_dropped += 1
                steps = slice(first, last)
                length -= 1
                final_obs = obs[last]
            elif lost:
                n_placeholder += 1
                final_obs = obs[last]
            first = last + 1
            if length == 0:
                continue
            terminations = np.zeros(length, dtype=bool)
            truncations = np.zeros(length, dtype=bool)
            if truncated:
                truncations[-1] = True
            else:
                terminations[-1] = True
            episodes.append(
                {
                    "observations": np.concatenate([obs[steps], final_obs[None]]),
                    "actions": actions[steps],
                    "rewards": rewards[steps],
                    "terminations": terminations,
                    "truncations": truncations,
                }
            )
    if not has_timeouts and max_episode_steps is None:
        warnings.warn(
            "The replay buffer has no timeouts (handle_timeout_termination=False) and no "
            "max_episode_steps was given: every episode end is recorded as a termination.",
            stacklevel=user_stacklevel(),
        )
    n_transitions = int(sum(len(ep["actions"]) for ep in episodes))
    return ReplayEpisodes(episodes, n_transitions, n_dropped, n_placeholder, n_inferred, n_cut)
