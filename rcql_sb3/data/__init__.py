"""Offline datasets: Minari datasets, D4RL-style mappings and :class:`TransitionData`.

:func:`load_dataset` turns any supported input into a validated :class:`TransitionData`, a flat
array-of-transitions view with raw (unscaled) actions, true terminations and truncations kept
apart, and the index of each transition's successor in its episode. :func:`write_minari_dataset`
writes episodes as a Minari dataset (used by the tests and the ``collect`` tool) and
:func:`recover_env` rebuilds the environment a dataset was collected in. :class:`DatasetInfo` describes
a dataset without its transitions (ids, env, reference scores, sizes); it is what a model saves.

Modules: :mod:`~rcql_sb3.data.info` (``DatasetInfo``, the normalized score), ``transitions``
(``TransitionData``), ``checks`` (validation), ``mapping`` (D4RL-style dicts), ``minari_io`` (the
Minari root, opening, reading, writing, the env).

Validation policy (every check runs before anything is built, and each error says what is wrong
and how to fix it):

- observation and action spaces must be 1-D :class:`gymnasium.spaces.Box` (other spaces: "not
  supported yet"), the action space with finite bounds;
- spaces given by the caller (the env's) must match the dataset's in shape and bounds;
- no NaN or inf in observations, next observations, actions or rewards;
- at least one transition; all arrays the same length;
- actions outside the action bounds are **clipped, with a warning** (beyond a float rounding
  tolerance). MuJoCo clamps controls to the same box, so the clipped action is the one the
  environment actually applied, and the scaled action must lie in [-1, 1] for the tanh policies.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

from gymnasium import spaces

from rcql_sb3.data.checks import require_box, validate
from rcql_sb3.data.info import DatasetError, DatasetInfo, normalized_score
from rcql_sb3.data.mapping import from_mapping
from rcql_sb3.data.minari_io import (
    check_dataset_id,
    compress_minari_dataset,
    dataset_path,
    from_minari,
    is_local,
    is_minari_dataset,
    minari_dataset_info,
    minari_root,
    open_minari,
    recover_env,
    shipped_dataset_path,
    write_minari_dataset,
)
from rcql_sb3.data.transitions import TransitionData

__all__ = [
    "DatasetError",
    "DatasetInfo",
    "TransitionData",
    "check_dataset_id",
    "compress_minari_dataset",
    "dataset_env_id",
    "dataset_path",
    "is_local",
    "load_dataset",
    "minari_dataset_info",
    "minari_root",
    "normalized_score",
    "open_minari",
    "recover_env",
    "write_minari_dataset",
]


def load_dataset(
    dataset: Any,
    download: bool = False,
    observation_space: spaces.Space | None = None,
    action_space: spaces.Space | None = None,
    rewards_required: bool = True,
) -> TransitionData:
    """
    Load and validate an offline dataset (checks and the action-clipping policy in the module
    docstring).

    :param dataset: one of

        - a Minari dataset id (``"bench/hopper/medium-v0"``), looked up in the local root
          (:func:`minari_root`) and downloaded only when ``download=True``; a path to a Minari
          dataset directory (or to its ``data/main_data.hdf5``) also works;
        - a ``minari.MinariDataset``;
        - a D4RL-style mapping of arrays: ``observations``, ``actions``, ``rewards``,
          ``terminals`` (or ``terminations``), ``timeouts`` (or ``truncations``) and optionally
          ``next_observations``; episodes end where ``terminals | timeouts``. Without
          ``next_observations`` the next observation is the following row, and the last transition
          of an episode that ends by a timeout (or by the end of the arrays) is dropped, as D4RL's
          ``qlearning_dataset`` does: its next observation is unknown. Optional metadata keys:
          ``env_id``, ``dataset_id``, ``ref_min_score``, ``ref_max_score``, ``observation_space``,
          ``action_space``. A mapping needs an action space: from ``action_space=``, the
          ``action_space`` key or the ``env_id`` key;
        - a :class:`TransitionData` (validated again, e.g. against the env's spaces).
    :param download: download a Minari dataset that is not in the local root
    :param observation_space: the env's observation space; the dataset must match it
    :param action_space: the env's action space; the dataset must match it
    :param rewards_required: refuse a dataset that offline RL cannot learn from. With False (BC's
        data) a mapping needs only ``observations`` and ``actions``: without ``rewards`` zeros stand in
        and the result's ``has_rewards`` is False; without ``terminals``, or without both ``timeouts``
        and ``next_observations``, its ``has_episodes`` is False (see :class:`TransitionData`).
    :return: the validated dataset (float32 arrays, the given spaces when passed)
    """
    if observation_space is not None:
        require_box(observation_space, "observation", "The env's")
    if action_space is not None:
        require_box(action_space, "action", "The env's")
    if isinstance(dataset, TransitionData):
        data = dataset
    elif isinstance(dataset, (str, os.PathLike)):
        data = from_minari(open_minari(dataset, download))
    elif isinstance(dataset, Mapping):
        data = from_mapping(dataset, observation_space, action_space, rewards_required)
    elif is_minari_dataset(dataset):
        data = from_minari(dataset)
    else:
        raise TypeError(
            f"Cannot load a dataset from {type(dataset).__name__}: pass a Minari id, a minari.MinariDataset, "
            "a D4RL-style mapping of arrays or a TransitionData."
        )
    if rewards_required and not data.has_rewards:
        raise DatasetError(
            "This TransitionData has no rewards (zeros stand in for them: has_rewards=False), which "
            "offline RL learns from; only BC trains without them."
        )
    if rewards_required and not data.has_episodes:
        raise DatasetError(
            "This TransitionData does not say where its episodes end (has_episodes=False: it was loaded "
            "for BC from a mapping without 'terminals', or without both 'timeouts' and "
            "'next_observations'), and offline RL bootstraps through them; only BC trains on it."
        )
    return validate(data, observation_space, action_space)


def dataset_env_id(dataset: Any) -> str | None:
    """
    The id of the env a dataset was collected in, where the dataset says so without reading its
    transitions: a Minari id or folder on this machine (the local root, a folder, or a dataset the
    package ships, read where it is: nothing is copied), a ``minari.MinariDataset``, a mapping's
    ``env_id``, a :class:`TransitionData`'s or a buffer's ``info``. For messages: never raises.

    :param dataset: any form :func:`load_dataset` takes, or a ``StaticReplayBuffer``
    :return: e.g. ``"Hopper-v5"``, or None
    """
    try:
        if isinstance(dataset, TransitionData):
            return dataset.info.env_id
        info = getattr(dataset, "dataset_info", None)  # a StaticReplayBuffer's
        if isinstance(info, DatasetInfo):
            return info.env_id
        if isinstance(dataset, Mapping):
            return str(dataset["env_id"]) if dataset.get("env_id") else None
        if isinstance(dataset, (str, os.PathLike)):
            if not (os.path.exists(dataset) or is_local(str(dataset))):  # a folder, or its data file
                dataset = shipped_dataset_path(str(dataset))  # nothing is downloaded or copied
                if dataset is None:
                    return None
            dataset = open_minari(dataset)
        if is_minari_dataset(dataset):
            return minari_dataset_info(dataset).env_id
    except Exception:  # a hint only: the dataset's own loading reports what is wrong with it
        return None
    return None
