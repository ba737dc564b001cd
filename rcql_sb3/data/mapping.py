"""D4RL-style mappings of arrays as :class:`~rcql_sb3.data.TransitionData`."""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from rcql_sb3.data.checks import check_array_shape, check_finite_values, check_lengths
from rcql_sb3.data.info import DatasetError, DatasetInfo, optional_float
from rcql_sb3.data.transitions import TransitionData
from rcql_sb3.stacklevel import user_stacklevel


def _pick(mapping: Mapping, names: Sequence[str], required: bool = True) -> np.ndarray | None:
    present = [k for k in names if k in mapping]
    if not present:
        if required:
            raise DatasetError(
                f"The dataset mapping has no {' / '.join(repr(k) for k in names)} array "
                f"(keys present: {sorted(map(str, mapping))})."
            )
        return None
    arrays = [np.asarray(mapping[k]) for k in present]
    if len(arrays) == 2 and (arrays[0].shape != arrays[1].shape or not np.array_equal(arrays[0], arrays[1])):
        raise DatasetError(
            f"The dataset mapping has both {present[0]!r} and {present[1]!r} and they differ; keep only one."
        )
    return arrays[0]


def from_mapping(
    mapping: Mapping,
    observation_space: spaces.Space | None,
    action_space: spaces.Space | None,
    rewards_required: bool = True,
) -> TransitionData:
    obs = _pick(mapping, ["observations"])
    actions = _pick(mapping, ["actions"])
    rewards = _pick(mapping, ["rewards"], required=False)
    has_rewards = rewards is not None
    if not has_rewards:
        if rewards_required:
            raise DatasetError(
                "The dataset mapping has no 'rewards' array, which offline RL learns from (keys present: "
                f"{sorted(map(str, mapping))}); only BC trains without them."
            )
        # zeros in their place, marked as such (TransitionData.has_rewards): BC never reads them
        rewards = np.zeros(len(obs), dtype=np.float32)
    # BC's data (rewards_required=False) needs observations and actions alone: what it lacks of the
    # episodes is filled in and marked (has_episodes=False), so that offline RL refuses it
    terms = _pick(mapping, ["terminals", "terminations"], required=rewards_required)
    next_obs = _pick(mapping, ["next_observations"], required=False)
    truncs = _pick(mapping, ["timeouts", "truncations"], required=False)
    has_episodes = terms is not None and (truncs is not None or next_obs is not None)
    if terms is None:
        terms = np.zeros(len(obs), dtype=bool)
    if truncs is None and next_obs is None:
        if rewards_required:
            raise DatasetError(
                "The dataset mapping has neither 'timeouts' (True where an episode was cut by its time "
                "limit; 'truncations' also works) nor 'next_observations', so its episode ends cannot be "
                f"told: add one of them (keys present: {sorted(map(str, mapping))})."
            )
        # every transition cut where it stands: no row is taken for another's successor, none dropped
        next_obs = obs
        truncs = np.ones(len(terms), dtype=bool)
    elif truncs is None:
        # d4rl.qlearning_dataset's form: the next observations are the bootstrap targets, and the ends
        # it does not flag are found below (_mark_unflagged_ends)
        truncs = np.zeros(len(terms), dtype=bool)
    arrays = {
        "observations": obs,
        "actions": actions,
        "rewards": rewards,
        "terminals": terms,
        "timeouts": truncs,
    }
    if next_obs is not None:
        arrays["next_observations"] = next_obs
    check_lengths(arrays)
    if len(rewards) == 0:
        raise DatasetError("The dataset is empty (0 transitions).")
    if obs.ndim != 2:
        raise DatasetError(
            f"'observations' must be a 2-D array (N, obs_dim), got shape {obs.shape}; "
            "only flat Box observations are supported yet."
        )
    if actions.ndim == 1:
        actions = actions[:, None]
    rewards = rewards.reshape(len(rewards), -1)
    if rewards.shape[1] != 1:
        raise DatasetError(
            f"'rewards' must hold one reward per transition, got shape {np.shape(mapping['rewards'])}."
        )
    rewards = rewards[:, 0]
    terms = _flags(terms.reshape(len(terms)), "terminals")
    truncs = _flags(truncs.reshape(len(truncs)), "timeouts")

    env_id = mapping.get("env_id")
    obs_space = observation_space if observation_space is not None else mapping.get("observation_space")
    act_space = action_space if action_space is not None else mapping.get("action_space")
    if (obs_space is None or act_space is None) and env_id is not None:
        try:
            env = gym.make(env_id)
        except Exception as exc:
            raise DatasetError(
                f"Could not make the env {env_id!r} named by the mapping's 'env_id' to get its spaces "
                f"({exc}); pass observation_space= and action_space= instead."
            ) from exc
        obs_space = env.observation_space if obs_space is None else obs_space
        act_space = env.action_space if act_space is None else act_space
        env.close()
    if act_space is None:
        raise DatasetError(
            "A D4RL-style mapping does not say its action space, which is needed to scale actions to "
            "[-1, 1]: pass action_space=env.action_space (and observation_space=), or add an 'env_id' key."
        )
    if obs_space is None:
        obs_space = spaces.Box(-np.inf, np.inf, shape=obs.shape[1:], dtype=np.float32)

    if next_obs is None:
        # validate() checks the transitions left once the last one of each time-limited episode is
        # dropped: these checks see the arrays as passed, so that an error names their own shapes and
        # a NaN in a dropped row is refused like one elsewhere
        for name, arr, space in (("observations", obs, obs_space), ("actions", actions, act_space)):
            if len(getattr(space, "shape", None) or ()) == 1:
                check_array_shape(name, arr, space)
        for name, arr in (("observations", obs), ("actions", actions), ("rewards", rewards)):
            if np.issubdtype(arr.dtype, np.number):
                check_finite_values(name, arr)
        obs, actions, rewards, next_obs, terms, truncs = _derive_next_observations(
            obs, actions, rewards, terms, truncs
        )
    elif has_episodes:
        truncs = _mark_unflagged_ends(obs, next_obs, terms, truncs)
    info = DatasetInfo(
        dataset_id=mapping.get("dataset_id"),
        env_id=env_id,
        ref_min_score=optional_float(mapping.get("ref_min_score"), "ref_min_score", "The dataset mapping"),
        ref_max_score=optional_float(mapping.get("ref_max_score"), "ref_max_score", "The dataset mapping"),
    )
    return TransitionData.from_arrays(
        (obs, actions, rewards, next_obs, terms, truncs),
        obs_space,
        act_space,
        info,
        has_rewards=has_rewards,
        has_episodes=has_episodes,
    )


def _flags(values: np.ndarray, name: str) -> np.ndarray:
    """
    A column of episode-end flags as booleans: only 0/1 (bool, int or float) are flags; a cast would
    make any other value (0.3, NaN, a column mixed up with another) an episode end without a word.
    """
    if values.dtype == bool:
        return values
    try:
        numbers = values.astype(np.float64)
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"'{name}' must hold 0/1 or True/False flags, got dtype {values.dtype}.") from exc
    bad = np.flatnonzero((numbers != 0) & (numbers != 1))
    if len(bad):
        raise DatasetError(
            f"'{name}' must hold 0/1 or True/False flags, but {len(bad)} values are neither (the first: "
            f"{values[bad[0]]!r} at index {int(bad[0])})."
        )
    return numbers.astype(bool)


def _mark_unflagged_ends(
    obs: np.ndarray, next_obs: np.ndarray, terms: np.ndarray, truncs: np.ndarray
) -> np.ndarray:
    """
    Episode ends that carry neither flag (D4RL's v0 datasets lack some timeouts): where a transition's
    next observation is not the next transition's observation, an episode ended there. Marked as a
    truncation (its next observation stays the bootstrap target), with a warning; without it the next
    transition would be taken for its successor.

    :return: the truncation flags with those ends set
    """
    obs32, next32 = np.asarray(obs, np.float32), np.asarray(next_obs, np.float32)
    if not (np.isfinite(obs32).all() and np.isfinite(next32).all()):
        return truncs  # refused by the validation that follows, with the index of the bad value
    # compared in float32, the dtype training uses, so a float64 copy of the same values counts as equal
    jumps = next32[:-1] != obs32[1:]
    unflagged = ~(terms[:-1] | truncs[:-1]) & np.any(jumps, axis=tuple(range(1, obs.ndim)))
    if not unflagged.any():
        return truncs
    where = np.flatnonzero(unflagged)
    warnings.warn(
        f"{len(where)} transitions (the first at index {int(where[0])}) are followed by one that does not "
        "start at their next observation, and carry no terminal or timeout flag: taken as episode ends "
        "(timeouts). Add the flags to the mapping to silence this.",
        UserWarning,
        stacklevel=user_stacklevel(),
    )
    truncs = truncs.copy()
    truncs[where] = True
    return truncs


def _derive_next_observations(obs, actions, rewards, terms, truncs):
    n = len(obs)
    end = terms | truncs
    end[-1] = True
    # s' of a terminal transition is never used (done=1 stops the bootstrap), but it must be finite.
    next_obs = np.empty_like(obs)
    next_obs[:-1] = obs[1:]
    next_obs[terms] = obs[terms]
    keep = ~(end & ~terms)
    if not keep.any():
        raise DatasetError(
            "Without 'next_observations', the last transition of each time-limited episode is dropped, and "
            "that leaves no transition here; add 'next_observations' to the mapping."
        )
    idx = np.flatnonzero(keep)
    # The transition before a dropped one now ends its (shortened) episode: a cut, so bootstrap.
    new_trunc = np.zeros(n, dtype=bool)
    dropped = np.flatnonzero(~keep)
    before = dropped - 1
    before = before[before >= 0]
    new_trunc[before] = keep[before] & ~terms[before]
    return (
        obs[idx],
        actions[idx],
        rewards[idx],
        next_obs[idx],
        terms[idx],
        (truncs & keep & ~terms)[idx] | new_trunc[idx],
    )
