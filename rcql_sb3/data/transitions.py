"""The flat array-of-transitions view of an offline dataset: :class:`TransitionData`."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from gymnasium import spaces

from rcql_sb3.data.info import DatasetInfo

# the fields of a TransitionData that its DatasetInfo repeats
_DESCRIPTION = (
    "dataset_id",
    "env_id",
    "env_spec",
    "ref_min_score",
    "ref_max_score",
    "has_rewards",
    "has_episodes",
)


@dataclass(eq=False)  # array fields: element-wise == would make dataclass equality ambiguous
class TransitionData:
    """
    An offline dataset as flat arrays of N transitions (s, a, r, s', terminated, truncated).

    :param observations: (N, obs_dim) float32, raw env units
    :param actions: (N, act_dim) float32, raw env units (NOT scaled)
    :param rewards: (N,) float32
    :param next_observations: (N, obs_dim) float32
    :param terminations: (N,) bool, true terminal: no bootstrap
    :param truncations: (N,) bool, episode cut (time limit / end of data): bootstrap
    :param observation_space: the observation space (1-D Box)
    :param action_space: the action space (1-D Box with finite bounds)
    :param dataset_id: Minari id (or other name) of the dataset
    :param env_id: gymnasium id of the env it was collected in, e.g. ``"Hopper-v5"``
    :param ref_min_score: return of a random policy, for normalised scores
    :param ref_max_score: return of an expert policy, for normalised scores
    :param next_indices: (N,) int64 index of the next transition of the same episode, -1 at episode
        ends. ``None`` derives it from ``terminations | truncations`` (episodes stored contiguously).
    :param env_spec: the env's ``EnvSpec`` as JSON (Minari's ``env_spec`` metadata), when known
    :param has_rewards: False where the dataset had no rewards and ``rewards`` holds zeros in their
        place (a mapping loaded with ``rewards_required=False``, as BC loads its data)
    :param has_episodes: False where the dataset did not say how its episodes go on (a mapping loaded
        with ``rewards_required=False`` without ``terminals``, or without both ``timeouts`` and
        ``next_observations``): ``terminations`` are then zeros where the mapping had none, and without
        either way to find the next observations ``next_observations`` repeats ``observations`` and
        every transition is cut (a truncation). BC reads only observations and actions; offline RL
        refuses such data.
    """

    observations: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    next_observations: np.ndarray
    terminations: np.ndarray
    truncations: np.ndarray
    observation_space: spaces.Box
    action_space: spaces.Box
    dataset_id: str | None = None
    env_id: str | None = None
    ref_min_score: float | None = None
    ref_max_score: float | None = None
    next_indices: np.ndarray | None = None
    env_spec: str | None = None
    has_rewards: bool = True
    has_episodes: bool = True

    def __post_init__(self) -> None:
        if self.next_indices is None and len(self.terminations) == len(self.truncations):
            self.next_indices = _next_indices(np.asarray(self.terminations) | np.asarray(self.truncations))

    @classmethod
    def from_arrays(
        cls,
        arrays: Sequence[np.ndarray],
        observation_space: spaces.Box,
        action_space: spaces.Box,
        info: DatasetInfo,
        next_indices: np.ndarray | None = None,
        has_rewards: bool = True,
        has_episodes: bool = True,
    ) -> TransitionData:
        """
        :param arrays: ``(observations, actions, rewards, next_observations, terminations, truncations)``
        :param observation_space: the observation space
        :param action_space: the action space
        :param info: the dataset's ids, env and reference scores (its sizes are the arrays')
        :param next_indices: successor indices (None: derived from the episode ends)
        :param has_rewards: False where zeros stand in for rewards the dataset did not have
        :param has_episodes: False where the dataset did not say where its episodes end (see the class)
        :return: the transitions
        """
        return cls(
            *arrays,
            observation_space=observation_space,
            action_space=action_space,
            dataset_id=info.dataset_id,
            env_id=info.env_id,
            ref_min_score=info.ref_min_score,
            ref_max_score=info.ref_max_score,
            next_indices=next_indices,
            env_spec=info.env_spec,
            has_rewards=has_rewards,
            has_episodes=has_episodes,
        )

    def __len__(self) -> int:
        return len(self.rewards)

    @property
    def num_episodes(self) -> int:
        """Number of episodes (counted by episode ends)."""
        return int(np.count_nonzero(self.next_indices < 0))

    @property
    def info(self) -> DatasetInfo:
        """The dataset's description without its arrays (ids, env, reference scores, sizes)."""
        described = {name: getattr(self, name) for name in _DESCRIPTION}
        return DatasetInfo(**described, n_transitions=len(self), n_episodes=self.num_episodes)

    def get_normalized_score(self, returns: float | np.ndarray) -> float | np.ndarray:
        """
        D4RL-style normalised score 100 * (return - ref_min) / (ref_max - ref_min).

        :param returns: episode return(s)
        :return: the normalised score(s)
        """
        return self.info.normalized_score(returns)


def _next_indices(episode_end: np.ndarray) -> np.ndarray:
    n = len(episode_end)
    nxt = np.arange(1, n + 1, dtype=np.int64)
    nxt[np.asarray(episode_end, dtype=bool)] = -1
    if n:
        nxt[-1] = -1
    return nxt
