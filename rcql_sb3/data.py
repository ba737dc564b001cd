"""Offline datasets: Minari datasets, D4RL-style mappings and :class:`TransitionData`.

:func:`load_dataset` turns any supported input into a validated :class:`TransitionData`, a flat
array-of-transitions view with raw (unscaled) actions, true terminations and truncations kept
apart, and the index of each transition's successor in its episode. :func:`write_minari_dataset`
writes episodes as a Minari dataset (used by the tests and the ``collect`` tool) and
:func:`recover_env` rebuilds the environment a dataset was collected in.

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

import contextlib
import dataclasses
import os
import shutil
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

if TYPE_CHECKING:
    import minari

__all__ = [
    "DatasetError",
    "TransitionData",
    "load_dataset",
    "minari_root",
    "recover_env",
    "write_minari_dataset",
]

# Actions this far outside the bounds (relative to the bound width) are float noise: clip silently.
_ACTION_TOLERANCE = 1e-5


class DatasetError(ValueError):
    """An offline dataset that cannot be used as given (the message says why and how to fix it)."""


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

    def __post_init__(self) -> None:
        if self.next_indices is None and len(self.terminations) == len(self.truncations):
            self.next_indices = _next_indices(np.asarray(self.terminations) | np.asarray(self.truncations))

    def __len__(self) -> int:
        return len(self.rewards)

    def __bool__(self) -> bool:
        # An info() copy has length 0 but is still a valid description: `if data:` must not be False.
        return True

    @property
    def num_episodes(self) -> int:
        """Number of episodes (counted by episode ends)."""
        return int(np.count_nonzero(self.next_indices < 0))

    def info(self) -> TransitionData:
        """
        The same dataset description without the big arrays (zero-length arrays of the right
        shapes and dtypes): ids, reference scores, env id and spaces. Small enough to pickle into a
        saved model.

        :return: a :class:`TransitionData` with 0 transitions
        """
        obs_dim = self.observations.shape[1:]
        act_dim = self.actions.shape[1:]
        return dataclasses.replace(
            self,
            observations=np.zeros((0, *obs_dim), dtype=np.float32),
            actions=np.zeros((0, *act_dim), dtype=np.float32),
            rewards=np.zeros(0, dtype=np.float32),
            next_observations=np.zeros((0, *obs_dim), dtype=np.float32),
            terminations=np.zeros(0, dtype=bool),
            truncations=np.zeros(0, dtype=bool),
            next_indices=np.zeros(0, dtype=np.int64),
        )

    def get_normalized_score(self, returns: float | np.ndarray) -> float | np.ndarray:
        """
        D4RL-style normalised score 100 * (return - ref_min) / (ref_max - ref_min).

        :param returns: episode return(s)
        :return: the normalised score(s)
        """
        if self.ref_min_score is None or self.ref_max_score is None:
            raise DatasetError(
                f"Dataset {self.dataset_id!r} has no reference scores (ref_min_score / ref_max_score); "
                "add them to the Minari metadata (write_minari_dataset(..., ref_min_score=, ref_max_score=))."
            )
        return 100.0 * (np.asarray(returns) - self.ref_min_score) / (self.ref_max_score - self.ref_min_score)


def _next_indices(episode_end: np.ndarray) -> np.ndarray:
    n = len(episode_end)
    nxt = np.arange(1, n + 1, dtype=np.int64)
    nxt[np.asarray(episode_end, dtype=bool)] = -1
    if n:
        nxt[-1] = -1
    return nxt


def minari_root() -> Path:
    """
    The local Minari dataset root: ``$MINARI_DATASETS_PATH``, or ``~/.minari/datasets``.

    :return: the root directory
    """
    root = os.environ.get("MINARI_DATASETS_PATH")
    return Path(root) if root else Path(os.path.expanduser("~")) / ".minari" / "datasets"


# ------------------------------------------------------------------------------------------------
# Loading
# ------------------------------------------------------------------------------------------------
def load_dataset(
    dataset: Any,
    download: bool = False,
    observation_space: spaces.Space | None = None,
    action_space: spaces.Space | None = None,
) -> TransitionData:
    """
    Load and validate an offline dataset (checks and the action-clipping policy in the module
    docstring).

    :param dataset: one of

        - a Minari dataset id (``"bench/hopper/medium-v0"``), looked up in the local root
          (:func:`minari_root`) and downloaded only when ``download=True``; a path to a Minari
          dataset directory also works;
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
    :return: the validated dataset (float32 arrays, the given spaces when passed)
    """
    if observation_space is not None:
        _require_box(observation_space, "observation", "The env's")
    if action_space is not None:
        _require_box(action_space, "action", "The env's")
    if isinstance(dataset, TransitionData):
        data = dataset
    elif isinstance(dataset, (str, os.PathLike)):
        data = _from_minari(_open_minari(os.fspath(dataset), download))
    elif isinstance(dataset, Mapping):
        data = _from_mapping(dataset, observation_space, action_space)
    elif _is_minari_dataset(dataset):
        data = _from_minari(dataset)
    else:
        raise TypeError(
            f"Cannot load a dataset from {type(dataset).__name__}: pass a Minari id, a minari.MinariDataset, "
            "a D4RL-style mapping of arrays or a TransitionData."
        )
    return _validate(data, observation_space, action_space)


def _is_minari_dataset(obj: Any) -> bool:
    try:
        from minari import MinariDataset
    except ImportError:  # pragma: no cover - minari is a dependency
        return False
    return isinstance(obj, MinariDataset)


def _open_minari(dataset_id: str, download: bool):
    import minari

    as_path = Path(dataset_id)
    if as_path.is_dir() and (as_path / "metadata.json").exists():
        return minari.MinariDataset(as_path)
    if as_path.is_dir() and (as_path / "data" / "metadata.json").exists():
        return minari.MinariDataset(as_path / "data")
    root = minari_root()
    local = root / dataset_id / "data"
    if not local.exists():
        if not download:
            raise FileNotFoundError(
                f"Minari dataset {dataset_id!r} is not in the local dataset root {root} "
                "(MINARI_DATASETS_PATH, default ~/.minari/datasets). Download it with "
                f"`minari download {dataset_id}`, pass download=True, or set MINARI_DATASETS_PATH to a "
                "directory that holds it."
            )
        try:
            return minari.load_dataset(dataset_id, download=True)
        except Exception as exc:
            raise RuntimeError(
                f"Downloading Minari dataset {dataset_id!r} into {root} failed ({exc}). Check the id "
                f"(`minari list remote`) and the network, or run `minari download {dataset_id}` yourself."
            ) from exc
    return minari.load_dataset(dataset_id)


def _from_minari(ds) -> TransitionData:
    obs_space, act_space = ds.observation_space, ds.action_space
    _require_box(obs_space, "observation", f"Minari dataset {ds.id!r}'s")
    _require_box(act_space, "action", f"Minari dataset {ds.id!r}'s")
    obs_dim, act_dim = int(np.prod(obs_space.shape)), int(np.prod(act_space.shape))
    total = int(ds.total_steps)
    # Preallocated float32 arrays filled episode by episode: never a float64 copy of the dataset.
    obs = np.empty((total, obs_dim), dtype=np.float32)
    next_obs = np.empty((total, obs_dim), dtype=np.float32)
    actions = np.empty((total, act_dim), dtype=np.float32)
    rewards = np.empty(total, dtype=np.float32)
    terms = np.zeros(total, dtype=bool)
    truncs = np.zeros(total, dtype=bool)
    pos = 0
    for ep in _read_episodes(ds):
        ep_obs = np.asarray(ep["observations"])
        ep_act = np.asarray(ep["actions"])
        t = len(ep["rewards"])
        if t == 0:
            continue
        if ep_obs.shape[0] != t + 1 or ep_act.shape[0] != t:
            raise DatasetError(
                f"Episode {ep.get('id')} of Minari dataset {ds.id!r} has {ep_obs.shape[0]} observations and "
                f"{ep_act.shape[0]} actions for {t} rewards (expected {t + 1} and {t}); the file is corrupt."
            )
        if pos + t > total:
            raise DatasetError(
                f"Minari dataset {ds.id!r} holds more steps than its metadata's total_steps={total}; "
                "the file is corrupt or was modified while reading."
            )
        ep_obs = ep_obs.reshape(t + 1, obs_dim)
        obs[pos : pos + t] = ep_obs[:-1]
        next_obs[pos : pos + t] = ep_obs[1:]
        actions[pos : pos + t] = ep_act.reshape(t, act_dim)
        rewards[pos : pos + t] = np.asarray(ep["rewards"]).reshape(t)
        terms[pos : pos + t] = np.asarray(ep["terminations"], dtype=bool).reshape(t)
        truncs[pos : pos + t] = np.asarray(ep["truncations"], dtype=bool).reshape(t)
        # An episode that stops without either flag (collection stopped) still ends here.
        if not (terms[pos + t - 1] or truncs[pos + t - 1]):
            truncs[pos + t - 1] = True
        pos += t
    if pos < total:
        obs, next_obs, actions = obs[:pos].copy(), next_obs[:pos].copy(), actions[:pos].copy()
        rewards, terms, truncs = rewards[:pos], terms[:pos], truncs[:pos]
    meta = ds.storage.metadata
    env_spec = ds.env_spec
    return TransitionData(
        observations=obs,
        actions=actions,
        rewards=rewards,
        next_observations=next_obs,
        terminations=terms,
        truncations=truncs,
        observation_space=obs_space,
        action_space=act_space,
        dataset_id=ds.id,
        env_id=None if env_spec is None else env_spec.id,
        ref_min_score=_opt_float(meta.get("ref_min_score")),
        ref_max_score=_opt_float(meta.get("ref_max_score")),
    )


def _read_episodes(ds) -> Iterator[dict[str, Any]]:
    """The episodes of a Minari dataset; a damaged data file gives a DatasetError that says how to fix it."""
    try:
        yield from ds.storage.get_episodes(ds.episode_indices)
    except (OSError, KeyError, RuntimeError) as exc:  # what h5py raises for a truncated or corrupt file
        path = getattr(ds.storage, "_file_path", None) or getattr(ds.storage, "data_path", "?")
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise DatasetError(
            f"Minari dataset {ds.id!r}: cannot read {path}, it looks truncated or corrupt ({reason}). "
            f"Delete {Path(path).parent.parent} and fetch it again with `minari download {ds.id}` "
            "(a dataset shipped with rcql-sb3 is copied in again on its next use)."
        ) from exc


def _opt_float(x: Any) -> float | None:
    return None if x is None else float(x)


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


def _from_mapping(
    mapping: Mapping, observation_space: spaces.Space | None, action_space: spaces.Space | None
) -> TransitionData:
    obs = _pick(mapping, ["observations"])
    actions = _pick(mapping, ["actions"])
    rewards = _pick(mapping, ["rewards"])
    terms = _pick(mapping, ["terminals", "terminations"])
    truncs = _pick(mapping, ["timeouts", "truncations"])
    next_obs = _pick(mapping, ["next_observations"], required=False)
    arrays = {
        "observations": obs,
        "actions": actions,
        "rewards": rewards,
        "terminals": terms,
        "timeouts": truncs,
    }
    if next_obs is not None:
        arrays["next_observations"] = next_obs
    _check_lengths(arrays)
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
    terms = terms.reshape(len(terms)).astype(bool)
    truncs = truncs.reshape(len(truncs)).astype(bool)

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
        obs, actions, rewards, next_obs, terms, truncs = _derive_next_observations(
            obs, actions, rewards, terms, truncs
        )
    return TransitionData(
        observations=obs,
        actions=actions,
        rewards=rewards,
        next_observations=next_obs,
        terminations=terms,
        truncations=truncs,
        observation_space=obs_space,
        action_space=act_space,
        dataset_id=mapping.get("dataset_id"),
        env_id=env_id,
        ref_min_score=_opt_float(mapping.get("ref_min_score")),
        ref_max_score=_opt_float(mapping.get("ref_max_score")),
    )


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


def _check_lengths(arrays: Mapping[str, np.ndarray]) -> None:
    lengths = {k: (len(v) if np.ndim(v) > 0 else None) for k, v in arrays.items()}
    if len(set(lengths.values())) > 1:
        desc = ", ".join(f"{k}: {v}" for k, v in lengths.items())
        raise DatasetError(
            f"The dataset arrays have unequal lengths ({desc}); every array needs one row per transition."
        )


# ------------------------------------------------------------------------------------------------
# Validation
# ------------------------------------------------------------------------------------------------
def _require_box(space: Any, kind: str, whose: str) -> None:
    if not isinstance(space, spaces.Box):
        raise DatasetError(
            f"{whose} {kind} space is {space}: {type(space).__name__} {kind} spaces are not supported yet "
            f"(only gymnasium.spaces.Box)."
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


def _check_space_match(dataset_space: spaces.Box, env_space: spaces.Box, kind: str) -> None:
    if dataset_space.shape != env_space.shape:
        raise DatasetError(
            f"The dataset's {kind} space has shape {dataset_space.shape} but the env's has {env_space.shape} "
            f"({dataset_space} vs {env_space}); use the env the dataset was collected in "
            "(rcql_sb3.data.recover_env)."
        )
    for name in ("low", "high"):
        a, b = getattr(dataset_space, name).astype(np.float64), getattr(env_space, name).astype(np.float64)
        if not np.allclose(a, b, rtol=1e-5, atol=1e-6, equal_nan=True):
            bad = np.flatnonzero(~np.isclose(a, b, rtol=1e-5, atol=1e-6, equal_nan=True))
            raise DatasetError(
                f"The dataset's {kind} space bounds differ from the env's: {name} at dims {bad[:8].tolist()} "
                f"is {a[bad[:8]].tolist()} in the dataset but {b[bad[:8]].tolist()} in the env "
                f"({dataset_space} vs {env_space}); use the env the dataset was collected in."
            )


def _as_float32(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float32)


def _check_finite(name: str, x: np.ndarray) -> None:
    finite = np.isfinite(x)
    if not finite.all():
        bad_rows = np.flatnonzero(~finite.reshape(len(x), -1).all(axis=1))
        raise DatasetError(
            f"The dataset's {name} contain NaN or inf ({int((~finite).sum())} values in {len(bad_rows)} "
            f"transitions, the first at index {int(bad_rows[0])}); drop or repair those transitions first."
        )


def _validate(
    data: TransitionData, observation_space: spaces.Space | None, action_space: spaces.Space | None
) -> TransitionData:
    _require_box(data.observation_space, "observation", "The dataset's")
    _require_box(data.action_space, "action", "The dataset's")
    if observation_space is not None:
        _check_space_match(data.observation_space, observation_space, "observation")
    if action_space is not None:
        _check_space_match(data.action_space, action_space, "action")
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
    _check_lengths(arrays)
    n = len(data.rewards)
    if n == 0:
        raise DatasetError("The dataset is empty (0 transitions).")

    obs_dim, act_dim = obs_space.shape[0], act_space.shape[0]
    obs = _as_float32(data.observations)
    next_obs = _as_float32(data.next_observations)
    actions = _as_float32(data.actions)
    if actions.ndim == 1 and act_dim == 1:
        actions = actions[:, None]
    rewards = _as_float32(data.rewards).reshape(-1)
    for name, arr, dim in (
        ("observations", obs, obs_dim),
        ("next_observations", next_obs, obs_dim),
        ("actions", actions, act_dim),
    ):
        if arr.ndim != 2 or arr.shape[1] != dim:
            space = act_space if name == "actions" else obs_space
            kind = "action" if name == "actions" else "observation"
            raise DatasetError(
                f"The dataset's {name} have shape {arr.shape} but the {kind} space {space} needs "
                f"(N, {dim}); use the env the dataset was collected in."
            )
    if rewards.shape != (n,):
        raise DatasetError(f"rewards must hold one value per transition, got shape {np.shape(data.rewards)}.")
    for name, arr in (
        ("observations", obs),
        ("next_observations", next_obs),
        ("actions", actions),
        ("rewards", rewards),
    ):
        _check_finite(name, arr)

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
    return dataclasses.replace(
        data,
        observations=obs,
        actions=actions,
        rewards=rewards,
        next_observations=next_obs,
        terminations=terms,
        truncations=truncs,
        observation_space=obs_space,
        action_space=act_space,
        next_indices=next_indices,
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
            stacklevel=4,
        )
    return np.clip(actions, low, high)


# ------------------------------------------------------------------------------------------------
# Environments and writing
# ------------------------------------------------------------------------------------------------
def recover_env(dataset: Any, **make_kwargs: Any) -> gym.Env:
    """
    The gymnasium env a dataset was collected in.

    :param dataset: a Minari id or ``minari.MinariDataset`` (its stored env spec; ``eval_env=True`` in
        ``make_kwargs`` picks the evaluation env), a :class:`TransitionData` (its local Minari dataset
        when ``dataset_id`` is found locally, else ``gym.make(env_id)``), a mapping with an ``env_id``
        key, or a gymnasium env id
    :param make_kwargs: passed to ``gym.make`` (e.g. ``render_mode``)
    :return: a new env
    """
    if _is_minari_dataset(dataset):
        return dataset.recover_environment(**make_kwargs)
    if isinstance(dataset, TransitionData):
        if dataset.dataset_id is not None and (minari_root() / dataset.dataset_id / "data").exists():
            return recover_env(_open_minari(dataset.dataset_id, download=False), **make_kwargs)
        env_id = dataset.env_id
    elif isinstance(dataset, Mapping):
        env_id = dataset.get("env_id")
    elif isinstance(dataset, (str, os.PathLike)):
        name = os.fspath(dataset)
        if name in gym.registry and not (minari_root() / name / "data").exists():
            env_id = name
        else:
            return recover_env(_open_minari(name, download=False), **make_kwargs)
    else:
        raise TypeError(f"Cannot recover an env from {type(dataset).__name__}.")
    if env_id is None:
        raise DatasetError(
            "The dataset does not name the env it was collected in (env_id is None); make the env yourself "
            "with gymnasium.make(...)."
        )
    make_kwargs.pop("eval_env", None)
    return gym.make(env_id, **make_kwargs)


def write_minari_dataset(
    dataset_id: str,
    episodes: Sequence[Mapping[str, np.ndarray]],
    env: str | gym.Env | gym.envs.registration.EnvSpec,
    *,
    ref_min_score: float | None = None,
    ref_max_score: float | None = None,
    algorithm_name: str | None = None,
    author: str | None = None,
    description: str | None = None,
    data_path: str | os.PathLike | None = None,
) -> minari.MinariDataset:
    """
    Write episodes as a Minari dataset (``minari.create_dataset_from_buffers``; no jax needed).

    :param dataset_id: Minari id, e.g. ``"rcql/hopper/random-v0"``; must not exist yet
    :param episodes: one dict per episode with numpy arrays ``observations`` (T+1, obs_dim),
        ``actions`` (T, act_dim), ``rewards`` (T,), ``terminations`` (T,), ``truncations`` (T,);
        optional ``seed`` (int)
    :param env: the env (or its id / spec) the data was collected in; stored as the dataset's env spec
    :param ref_min_score: random-policy return, stored in the metadata as ``ref_min_score``
    :param ref_max_score: expert return, stored in the metadata as ``ref_max_score``
    :param algorithm_name: stored in the metadata
    :param author: stored in the metadata
    :param description: stored in the metadata
    :param data_path: dataset root to write into (default: :func:`minari_root`)
    :return: the new ``minari.MinariDataset``
    """
    import minari
    from minari.data_collector import EpisodeBuffer

    if isinstance(env, str):
        spec = gym.spec(env)
    elif isinstance(env, gym.envs.registration.EnvSpec):
        spec = env
    else:
        spec = env.spec
    if isinstance(env, gym.Env):
        obs_space, act_space = env.observation_space, env.action_space
    else:
        probe = gym.make(spec)
        obs_space, act_space = probe.observation_space, probe.action_space
        probe.close()
    _require_box(obs_space, "observation", "The env's")
    _require_box(act_space, "action", "The env's")
    if len(episodes) == 0:
        raise DatasetError("No episodes to write.")

    buffers = []
    for i, ep in enumerate(episodes):
        buffers.append(_episode_buffer(EpisodeBuffer, i, ep, obs_space, act_space))

    root = Path(data_path) if data_path is not None else minari_root()
    target = root / dataset_id
    if target.exists():
        raise FileExistsError(
            f"A Minari dataset {dataset_id!r} already exists at {target}; pick a new id or version."
        )
    with _minari_root(root), warnings.catch_warnings():
        # Minari warns about every optional metadata field left empty; that is noise here.
        warnings.filterwarnings("ignore", message=r".*is set to None.*", category=UserWarning)
        warnings.filterwarnings("ignore", message=r".*env_spec is None.*", category=UserWarning)
        try:
            ds = minari.create_dataset_from_buffers(
                dataset_id,
                buffers,
                env=spec,
                observation_space=obs_space,
                action_space=act_space,
                algorithm_name=algorithm_name,
                author=author,
                description=description,
            )
            extra = {}
            if ref_min_score is not None:
                extra["ref_min_score"] = float(ref_min_score)
            if ref_max_score is not None:
                extra["ref_max_score"] = float(ref_max_score)
            if extra:
                ds.storage.update_metadata(extra)
        except BaseException:
            # Nothing half-written: a failed write leaves no dataset behind.
            shutil.rmtree(target, ignore_errors=True)
            raise
    return minari.MinariDataset(target / "data")


def _episode_buffer(cls, i: int, ep: Mapping[str, Any], obs_space: spaces.Box, act_space: spaces.Box):
    missing = [
        k for k in ("observations", "actions", "rewards", "terminations", "truncations") if k not in ep
    ]
    if missing:
        raise DatasetError(f"Episode {i} lacks {missing}.")
    obs = np.asarray(ep["observations"], dtype=obs_space.dtype)
    act = np.asarray(ep["actions"], dtype=act_space.dtype)
    rew = np.asarray(ep["rewards"], dtype=np.float64).reshape(-1)
    term = np.asarray(ep["terminations"], dtype=bool).reshape(-1)
    trunc = np.asarray(ep["truncations"], dtype=bool).reshape(-1)
    t = len(rew)
    if t == 0:
        raise DatasetError(f"Episode {i} has no steps.")
    if act.ndim == 1 and act_space.shape[0] == 1:
        act = act[:, None]
    shapes_ok = (
        obs.shape == (t + 1, *obs_space.shape)
        and act.shape == (t, *act_space.shape)
        and term.shape == (t,)
        and trunc.shape == (t,)
    )
    if not shapes_ok:
        raise DatasetError(
            f"Episode {i}: expected observations {(t + 1, *obs_space.shape)}, actions "
            f"{(t, *act_space.shape)}, terminations/truncations ({t},) for {t} rewards; got "
            f"{obs.shape}, {act.shape}, {term.shape}, {trunc.shape}."
        )
    for name, arr in (("observations", obs), ("actions", act), ("rewards", rew)):
        if not np.isfinite(arr).all():
            raise DatasetError(f"Episode {i}: {name} contain NaN or inf.")
    seed = ep.get("seed")
    return cls(
        id=i,
        seed=None if seed is None else int(seed),
        observations=obs,
        actions=act,
        rewards=rew,
        terminations=term,
        truncations=trunc,
        infos={},
    )


@contextlib.contextmanager
def _minari_root(root: Path):
    # Minari reads the root from the environment only.
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = os.fspath(root)
    try:
        yield
    finally:
        if old is None:
            del os.environ["MINARI_DATASETS_PATH"]
        else:
            os.environ["MINARI_DATASETS_PATH"] = old
