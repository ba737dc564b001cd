"""Checks of an offline dataset before anything is built from it (policy: ``rcql_sb3.data``'s docstring)."""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces

from rcql_sb3.data.info import DatasetError
from rcql_sb3.data.transitions import TransitionData
from rcql_sb3.stacklevel import user_stacklevel

# Actions this far outside the bounds (relative to the bound width) are float noise: clip silently.
_ACTION_TOLERANCE = 1e-5


def check_lengths(arrays: Mapping[str, np.ndarray]) -> None:
    lengths = {k: (len(v) if np.ndim(v) > 0 else None) for k, v in arrays.items()}
    if len(set(lengths.values())) > 1:
        desc = ", ".join(f"{k}: {v}" for k, v in lengths.items())
        raise DatasetError(
            f"The dataset arrays have unequal lengths ({desc}); every array needs one row per transition."
        )


def require_box(space: Any, kind: str, whose: str) -> None:
    if not isinstance(space, spaces.Box):
        how = ""
        if kind == "observation" and isinstance(space, (spaces.Dict, spaces.Tuple)):
            # a flattened copy of the data is a D4RL-style mapping, which every dataset argument takes
            how = (
                " Flatten the observations (gymnasium.spaces.flatten for each, or "
                "gymnasium.wrappers.FlattenObservation's space) and pass the transitions as a D4RL-style "
                "dict of arrays (observations, actions, rewards, terminals, timeouts, env_id), with the "
                "env wrapped in FlattenObservation."
            )
        raise DatasetError(
            f"{whose} {kind} space is {space}: {type(space).__name__} {kind} spaces are not supported yet "
            f"(only gymnasium.spaces.Box).{how}"
        )
    if len(space.shape) != 1:
        raise DatasetError(
            f"{whose} {kind} space has shape {space.shape}: multi-dimensional Box {kind} spaces are "
            "not supported yet (only flat, 1-D ones; flatten them with "
            "gymnasium.wrappers.FlattenObservation)."
        )
    if kind == "action" and not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
        raise DatasetError(
            f"{whose} action space {space} has infinite bounds; actions are scaled to [-1, 1] from "
            "the bounds, so they must be finite."
        )


def check_space_match(
    dataset_space: spaces.Box, env_space: spaces.Box, kind: str, env_id: str | None = None
) -> None:
    """
    Fail with a :class:`DatasetError` where the dataset's space differs from the env's in shape, or in
    its action bounds (which scale the actions); warn where observation bounds differ.

    :param kind: ``observation`` or ``action``
    :param env_id: the env the dataset was collected in, named in the error (None: not known)
    """
    collected_in = (
        f"the env the dataset was collected in, {env_id}"
        if env_id
        else "the env the dataset was collected in (rcql_sb3.data.recover_env)"
    )
    if dataset_space.shape != env_space.shape:
        raise DatasetError(
            f"The dataset's {kind} space has shape {dataset_space.shape} but the env's has {env_space.shape} "
            f"({dataset_space} vs {env_space}); use {collected_in}."
        )
    for name in ("low", "high"):
        a, b = getattr(dataset_space, name).astype(np.float64), getattr(env_space, name).astype(np.float64)
        if not np.allclose(a, b, rtol=1e-5, atol=1e-6, equal_nan=True):
            bad = np.flatnonzero(~np.isclose(a, b, rtol=1e-5, atol=1e-6, equal_nan=True))
            message = (
                f"The dataset's {kind} space bounds differ from the env's: {name} at dims {bad[:8].tolist()} "
                f"is {a[bad[:8]].tolist()} in the dataset but {b[bad[:8]].tolist()} in the env "
                f"({dataset_space} vs {env_space})"
            )
            if kind == "action":  # actions are scaled by the bounds: other bounds mean other actions
                raise DatasetError(f"{message}; use {collected_in}.")
            # observations are standardised with the dataset's statistics, never scaled by the bounds
            warnings.warn(
                f"{message}: is it the env the dataset was collected in?",
                UserWarning,
                stacklevel=user_stacklevel(),
            )
            return


def _as_float32(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float32)


def check_finite_values(name: str, x: np.ndarray) -> None:
    finite = np.isfinite(x)
    if not finite.all():
        bad_rows = np.flatnonzero(~finite.reshape(len(x), -1).all(axis=1))
        raise DatasetError(
            f"The dataset's {name} contain NaN or inf ({int((~finite).sum())} values in {len(bad_rows)} "
            f"transitions, the first at index {int(bad_rows[0])}); drop or repair those transitions first."
        )


def check_array_shape(name: str, arr: np.ndarray, space: spaces.Space) -> None:
    """Refuse an array of ``name`` that is not (N, dim) for ``space`` (a flat Box), naming its shape."""
    dim = space.shape[0]
    if arr.ndim != 2 or arr.shape[1] != dim:
        kind = "action" if name == "actions" else "observation"
        raise DatasetError(
            f"The dataset's {name} have shape {arr.shape} but the {kind} space {space} needs "
            f"(N, {dim}); use the env the dataset was collected in."
        )


def validate(
    data: TransitionData, observation_space: spaces.Space | None, action_space: spaces.Space | None
) -> TransitionData:
    require_box(data.observation_space, "observation", "The dataset's")
    require_box(data.action_space, "action", "The dataset's")
    if observation_space is not None:
        check_space_match(data.observation_space, observation_space, "observation", data.env_id)
    if action_space is not None:
        check_space_match(data.action_space, action_space, "action", data.env_id)
    obs_space = observation_space if observation_space is not None else data.observation_space
    act_space = action_space if action_space is not None else data.action_space

    arrays = {
        "observations": data.observations,
        "actions": data.actions,
        "rewards": data.rewards,
        "next_observations": data.next_observations,
        "terminations": data.terminations,
        "truncations": data.truncations,
    }
    if data.next_indices is not None:
        arrays["next_indices"] = data.next_indices
    check_lengths(arrays)
    n = len(data.rewards)
    if n == 0:
        raise DatasetError("The dataset is empty (0 transitions).")

    act_dim = act_space.shape[0]
    obs = _as_float32(data.observations)
    next_obs = _as_float32(data.next_observations)
    actions = _as_float32(data.actions)
    if actions.ndim == 1 and act_dim == 1:
        actions = actions[:, None]
    rewards = _as_float32(data.rewards).reshape(-1)
    for name, arr, space in (
        ("observations", obs, obs_space),
        ("next_observations", next_obs, obs_space),
        ("actions", actions, act_space),
    ):
        check_array_shape(name, arr, space)
    if rewards.shape != (n,):
        raise DatasetError(f"rewards must hold one value per transition, got shape {np.shape(data.rewards)}.")
    for name, arr in (
        ("observations", obs),
        ("next_observations", next_obs),
        ("actions", actions),
        ("rewards", rewards),
    ):
        check_finite_values(name, arr)

    actions = _clip_actions(actions, act_space)

    terms = np.asarray(data.terminations).reshape(-1).astype(bool, copy=False)
    # One end flag per transition: a terminal step does not bootstrap, even if also marked truncated.
    truncs = np.asarray(data.truncations).reshape(-1).astype(bool) & ~terms
    if data.next_indices is not None:
        next_indices = np.asarray(data.next_indices, dtype=np.int64).reshape(-1)
        if next_indices.min() < -1 or next_indices.max() >= n:
            raise DatasetError(f"next_indices must lie in [-1, {n - 1}]; got values outside.")
        # A transition with no successor and no end flag is the end of the data: a cut.
        truncs = truncs | ((next_indices < 0) & ~terms)
        # ...and an episode end has no successor, whatever next_indices said.
        next_indices = np.where(terms | truncs, -1, next_indices)
    else:
        if not (terms[-1] or truncs[-1]):
            truncs[-1] = True
        next_indices = None
    arrays = (obs, actions, rewards, next_obs, terms, truncs)
    return TransitionData.from_arrays(
        arrays,
        obs_space,
        act_space,
        data.info,
        next_indices,
        has_rewards=data.has_rewards,
        has_episodes=data.has_episodes,
    )


def _clip_actions(actions: np.ndarray, action_space: spaces.Box) -> np.ndarray:
    low = action_space.low.astype(np.float32)
    high = action_space.high.astype(np.float32)
    below, above = actions < low, actions > high
    if not (below.any() or above.any()):
        return actions
    tol = _ACTION_TOLERANCE * (high - low)
    excess = np.maximum(low - actions, actions - high)
    n_bad = int(np.count_nonzero(excess > tol))
    if n_bad:
        warnings.warn(
            f"{n_bad} action values ({int(np.count_nonzero((excess > tol).any(axis=1)))} transitions) lie "
            f"outside the action bounds [{action_space.low.min()}, {action_space.high.max()}] by up to "
            f"{float(excess.max()):.4g}; "
            "they are clipped to the bounds (the env applies clipped controls too). Check that the dataset "
            "matches the env if this is unexpected.",
            UserWarning,
            stacklevel=user_stacklevel(),
        )
    return np.clip(actions, low, high)
