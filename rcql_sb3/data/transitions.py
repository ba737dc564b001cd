"""The flat array-of-transitions view of an offline dataset: :class:`TransitionData`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from gymnasium import spaces

from rcql_sb3.data.info import DatasetInfo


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

    def __post_init__(self) -> None:
        if self.next_indices is None and len(self.terminations) == len(self.truncations):
            self.next_indices = _next_indices(np.asarray(self.terminations) | np.asarray(self.truncations))

    def __len__(self) -> int:
        return len(self.rewards)

    @property
    def num_episodes(self) -> int:
        """Number of episodes (counted by episode ends)."""
        return int(np.count_nonzero(self.next_indices < 0))

    @property
    def info(self) -> DatasetInfo:
        """The dataset's description without its arrays (ids, env, reference scores, sizes)."""
        return DatasetInfo(
            dataset_id=self.dataset_id,
            env_id=self.env_id,
            env_spec=self.env_spec,
            ref_min_score=self.ref_min_score,
            ref_max_score=self.ref_max_score,
            n_transitions=len(self),
            n_episodes=self.num_episodes,
        )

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
