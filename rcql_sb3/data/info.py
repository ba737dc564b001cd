"""What a dataset is, without its transitions: :class:`DatasetInfo`, and the D4RL-normalized score."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np


class DatasetError(ValueError):
    """An offline dataset that cannot be used as given (the message says why and how to fix it)."""


def optional_float(value: Any) -> float | None:
    """:return: ``value`` as a float, None staying None (metadata fields that may be absent)."""
    return None if value is None else float(value)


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
    """

    dataset_id: str | None = None
    env_id: str | None = None
    env_spec: str | None = None
    ref_min_score: float | None = None
    ref_max_score: float | None = None
    n_transitions: int | None = None
    n_episodes: int | None = None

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
            raise DatasetError(
                f"Dataset {self.dataset_id!r} has no reference scores (ref_min_score / ref_max_score); "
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
            ``ref_max_score``); unknown keys are ignored
        :return: the description
        """
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in (values or {}).items() if k in names})
