"""What a dataset is, without its transitions: :class:`DatasetInfo`, and the D4RL-normalized score."""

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
            ``ref_max_score``); unknown keys are ignored
        :return: the description
        """
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in (values or {}).items() if k in names})
