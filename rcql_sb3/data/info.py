"""What a dataset is, without its transitions: :class:`DatasetInfo`, the D4RL-normalized score, D4RL's
reference returns and the returns of a dataset's episodes (none of it needs torch)."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np


class DatasetError(ValueError):
    """An offline dataset that cannot be used as given (the message says why and how to fix it)."""


def optional_float(value: Any, name: str = "value", where: str = "the dataset") -> float | None:
    """
    :param value: a metadata field that may be absent
    :param name: its name, for the error
    :param where: whose field it is, for the error (``"Minari dataset 'x/y-v0'"``)
    :return: ``value`` as a float, None staying None
    :raises DatasetError: for a value that is not a finite number
    """
    if value is None:
        return None
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = float("nan")
    if not np.isfinite(number):
        raise DatasetError(f"{where} has {name}={value!r}, not a finite number: fix or remove it.")
    return number


def normalized_score(returns: Any, ref_min: float, ref_max: float) -> Any:
    """
    D4RL-normalized score: ``100 * (returns - ref_min) / (ref_max - ref_min)``.

    :param returns: one return or an array of returns
    :param ref_min: return of the random policy (score 0)
    :param ref_max: return of the expert policy (score 100)
    :return: a float for a scalar input, else an array of the input's shape
    """
    if ref_max == ref_min:
        raise ValueError(f"ref_max_score ({ref_max}) must differ from ref_min_score ({ref_min})")
    scores = 100.0 * (np.asarray(returns, dtype=np.float64) - ref_min) / (ref_max - ref_min)
    return float(scores) if scores.ndim == 0 else scores


# D4RL's random / expert returns (d4rl/infos.py REF_MIN_SCORE / REF_MAX_SCORE), by lower-case env name.
# Used when a dataset is collected here and the user gives no reference scores, so that scores stay on
# D4RL's scale across v2 (D4RL) and v5 (Minari) versions of the same task.
D4RL_REF_SCORES: dict[str, tuple[float, float]] = {
    "hopper": (-20.272305, 3234.3),
    "halfcheetah": (-280.178953, 12135.0),
    "walker2d": (1.629008, 4592.3),
    "ant": (-325.6, 3879.7),
}


def d4rl_reference_scores(env_id: str | None) -> tuple[float, float] | None:
    """
    D4RL's (random, expert) reference returns for a MuJoCo env id such as ``"Hopper-v5"``.

    :param env_id: a gymnasium env id, or None
    :return: ``(ref_min_score, ref_max_score)``, or None when D4RL has no reference for this env
    """
    if env_id is None:
        return None
    name = env_id.split("/")[-1].split("-v")[0].lower()
    return D4RL_REF_SCORES.get(name)


def episode_returns(rewards: np.ndarray, episode_ends: np.ndarray) -> np.ndarray:
    """
    Undiscounted return of every episode in a flat transition array.

    :param rewards: (N,) rewards in dataset order
    :param episode_ends: (N,) bool, True at the last transition of an episode (terminated or
        truncated); a final episode without an end marker counts as one episode too
    :return: (n_episodes,) returns
    """
    rewards = np.asarray(rewards, dtype=np.float64).reshape(-1)
    ends = np.flatnonzero(np.asarray(episode_ends, dtype=bool).reshape(-1))
    if len(ends) == 0 or ends[-1] != len(rewards) - 1:
        ends = np.append(ends, len(rewards) - 1)
    cumulative = np.concatenate([[0.0], np.cumsum(rewards)])
    starts = np.concatenate([[0], ends[:-1] + 1])
    return cumulative[ends + 1] - cumulative[starts]


def dataset_episode_returns(data: Any) -> np.ndarray:
    """
    Returns of the behavior policy's episodes in a dataset (``TransitionData``-like: ``rewards``,
    ``terminations``, ``truncations``), i.e. what the data itself scores.

    :param data: a ``rcql_sb3.data.TransitionData``
    :return: (n_episodes,) returns
    :raises DatasetError: for data without rewards (``has_rewards=False``)
    """
    if not getattr(data, "has_rewards", True):
        raise DatasetError("The dataset has no rewards (has_rewards=False), so its episodes have no returns.")
    ends = np.asarray(data.terminations, dtype=bool) | np.asarray(data.truncations, dtype=bool)
    return episode_returns(data.rewards, ends)


@dataclass(frozen=True)
class DatasetInfo:
    """
    A dataset's description: small, picklable, saved with every model (``model.dataset_info``).

    :param dataset_id: Minari id (or other name) of the dataset
    :param env_id: gymnasium id of the env it was collected in, e.g. ``"Hopper-v5"``
    :param env_spec: that env's full ``EnvSpec`` as JSON (Minari's ``env_spec`` metadata), when known
    :param ref_min_score: return of a random policy (normalized score 0)
    :param ref_max_score: return of an expert policy (normalized score 100)
    :param n_transitions: number of transitions
    :param n_episodes: number of episodes
    :param has_rewards: False where the dataset had no rewards (zeros stood in for them: a mapping loaded
        with ``rewards_required=False``, as BC loads its data), so that a saved model says what it was
        trained from
    :param has_episodes: False where the dataset did not say where its episodes end (see
        :class:`~rcql_sb3.data.TransitionData`)
    """

    dataset_id: str | None = None
    env_id: str | None = None
    env_spec: str | None = None
    ref_min_score: float | None = None
    ref_max_score: float | None = None
    n_transitions: int | None = None
    n_episodes: int | None = None
    has_rewards: bool = True
    has_episodes: bool = True

    def __post_init__(self) -> None:
        # caught where a dataset is read, not after training at the first evaluation
        if self.has_reference_scores and self.ref_min_score == self.ref_max_score:
            raise DatasetError(
                f"Dataset {self.dataset_id!r} has ref_min_score = ref_max_score = {self.ref_min_score}: no "
                "normalized score can come of it; fix them in its metadata (or remove both)."
            )

    @property
    def has_reference_scores(self) -> bool:
        """Whether both reference scores are known (and a normalized score can be computed)."""
        return self.ref_min_score is not None and self.ref_max_score is not None

    def normalized_score(self, returns: Any) -> Any:
        """
        :param returns: episode return(s)
        :return: the D4RL-normalized score(s) (:func:`normalized_score` with this dataset's references)
        """
        if not self.has_reference_scores:
            missing = [k for k in ("ref_min_score", "ref_max_score") if getattr(self, k) is None]
            raise DatasetError(
                f"Dataset {self.dataset_id!r} has no {' or '.join(missing)} for a normalized score; "
                "add them to the Minari metadata (write_minari_dataset(..., ref_min_score=, ref_max_score=))."
            )
        return normalized_score(returns, self.ref_min_score, self.ref_max_score)

    def to_dict(self) -> dict[str, Any]:
        """:return: the fields as a plain mapping (what a saved model stores)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: Mapping[str, Any] | None) -> DatasetInfo:
        """
        :param values: :meth:`to_dict`'s mapping, or the four-key dict that models saved before
            :class:`DatasetInfo` existed hold (``dataset_id``, ``env_id``, ``ref_min_score``,
            ``ref_max_score``); unknown keys are ignored, missing ones take their defaults (a model
            saved before ``has_rewards`` / ``has_episodes`` existed reads as having both)
        :return: the description
        """
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in (values or {}).items() if k in names})
