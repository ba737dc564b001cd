"""Minari datasets on disk: the dataset root, the copies shipped inside the package, opening, reading
into :class:`TransitionData`, the env a dataset was collected in, and writing episodes as a new
dataset."""

from __future__ import annotations

import contextlib
import difflib
import json
import os
import shutil
import time
import warnings
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from rcql_sb3.data.checks import require_box
from rcql_sb3.data.info import DatasetError, DatasetInfo, optional_float
from rcql_sb3.data.transitions import TransitionData

if TYPE_CHECKING:
    import minari


def minari_root() -> Path:
    """
    The local Minari dataset root, as Minari itself finds it (``minari.storage.get_dataset_path``):
    ``$MINARI_DATASETS_PATH``, or ``~/.minari/datasets``.

    :return: the root directory
    """
    from minari.storage import get_dataset_path

    return get_dataset_path()


def dataset_path(dataset_id: str) -> Path:
    """:return: the folder of a dataset id under :func:`minari_root` (which may not hold it)."""
    return minari_root() / dataset_id


# the package's own datasets (package data under rcql_sb3/datasets/, in Minari's on-disk layout)
SHIPPED_ROOT = Path(__file__).resolve().parents[1] / "datasets"


def shipped_dataset_path(dataset_id: str) -> Path | None:
    """
    :param dataset_id: a Minari dataset id
    :return: the folder of the shipped copy, or None when the package does not ship it
    """
    path = SHIPPED_ROOT / dataset_id
    return path if (path / "data" / "metadata.json").is_file() else None


def ensure_dataset(dataset_id: str) -> bool:
    """
    Make a shipped dataset available to Minari under its id (no-op for other ids or when present).

    :param dataset_id: a Minari dataset id
    :return: True when the dataset is now (or already was) in the local Minari root
    """
    local = dataset_path(dataset_id)
    if (local / "data" / "metadata.json").is_file():
        return True
    shipped = shipped_dataset_path(dataset_id)
    if shipped is None:
        return False
    # copy to a temporary name first so an interrupted copy never looks like a dataset
    tmp = local.with_name(local.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(shipped, tmp)
    tmp.rename(local)
    return True


def is_local(dataset_id: str) -> bool:
    """:return: whether the local root holds the dataset's data folder."""
    return (dataset_path(dataset_id) / "data").is_dir()


DATASET_ID_FORM = (
    "ids are [namespace/]name-v<version> of letters, digits, - and _ (a namespace of 2 or more), "
    "e.g. mine/hopper/random-v0"
)


def is_dataset_id(dataset_id: str) -> bool:
    """:return: whether ``dataset_id`` has Minari's id form, with a version (``[namespace/]name-v<N>``)."""
    from minari.dataset.minari_dataset import parse_dataset_id

    try:
        _, _, version = parse_dataset_id(dataset_id)
    except (ValueError, TypeError):  # TypeError: no version (Minari's int(None))
        return False
    # Minari's pattern lets "a//b-v0" through; its characters keep ".." and absolute paths out
    return version is not None and "//" not in dataset_id


def check_dataset_id(dataset_id: str, root: str | os.PathLike | None = None) -> str:
    """
    Check a new dataset's id before anything is collected or written: Minari's id form with a version,
    and a folder of its own under the root (not inside another dataset, not a namespace of others).

    :param dataset_id: e.g. ``"mine/hopper/random-v0"``
    :param root: the dataset root (default: :func:`minari_root`)
    :return: the id
    :raises DatasetError: saying what is wrong and what an id looks like
    """
    if not is_dataset_id(dataset_id):
        raise DatasetError(f"{dataset_id!r} is not a Minari dataset id: {DATASET_ID_FORM}.")
    root = Path(root) if root is not None else minari_root()
    target = root / dataset_id
    for parent in target.relative_to(root).parents:
        if parent != Path(".") and (root / parent / "data" / "metadata.json").is_file():
            raise DatasetError(
                f"{dataset_id!r} would lie inside the dataset {parent.as_posix()!r} in {root}: pick an id "
                f"that does not start with another dataset's ({DATASET_ID_FORM})."
            )
    if target.is_dir() and not (target / "data").is_dir() and any(target.iterdir()):
        raise DatasetError(
            f"{target} is a folder of other datasets, not a dataset: pick another id ({DATASET_ID_FORM})."
        )
    return dataset_id


def local_dataset_ids(root: str | os.PathLike | None = None) -> list[str]:
    """:return: the ids of the datasets under the root (default: :func:`minari_root`), sorted."""
    root = Path(root) if root is not None else minari_root()
    found, seen = [], set()
    # os.walk, not Path.glob("**"): a linked folder of datasets (ln -s /data/bench root/bench) counts,
    # and glob follows no links before Python 3.13. seen stops a link that loops back.
    for folder, subfolders, files in os.walk(root, followlinks=True):
        real = os.path.realpath(folder)
        if real in seen:
            subfolders.clear()
            continue
        seen.add(real)
        if Path(folder).name == "data" and "metadata.json" in files:
            found.append(Path(folder).parent.relative_to(root).as_posix())
            subfolders.clear()
    return sorted(i for i in found if not i.startswith(_STAGING))


def is_minari_dataset(obj: Any) -> bool:
    """:return: whether ``obj`` is a ``minari.MinariDataset``."""
    try:
        from minari import MinariDataset
    except ImportError:  # pragma: no cover - minari is a dependency
        return False
    return isinstance(obj, MinariDataset)


def open_minari(dataset_id: str | os.PathLike, download: bool = False) -> minari.MinariDataset:
    """
    Open a Minari dataset (its metadata; the data file is read by :func:`from_minari`).

    :param dataset_id: a Minari id, looked up in :func:`minari_root` (a dataset the package ships is
        copied there first, :func:`ensure_dataset`), or the path of a dataset folder (or of its
        data file, ``data/main_data.hdf5``)
    :param download: download a dataset that is not in the local root
    :return: the dataset
    """
    import minari

    dataset_id = os.fspath(dataset_id)

    as_path = Path(dataset_id)
    if as_path.is_dir() and (as_path / "metadata.json").exists():
        return minari.MinariDataset(as_path)
    if as_path.is_dir() and (as_path / "data" / "metadata.json").exists():
        return minari.MinariDataset(as_path / "data")
    if as_path.is_file() and (as_path.parent / "metadata.json").exists():
        return minari.MinariDataset(as_path.parent)  # a Minari dataset's own data file, main_data.hdf5
    if as_path.is_file() and as_path.suffix in (".hdf5", ".h5"):
        raise DatasetError(
            f"{dataset_id!r} is an HDF5 file, not a Minari dataset folder. A D4RL file "
            "(hopper_medium-v2.hdf5): read its arrays with h5py into a D4RL-style dict and pass that "
            '(README, "D4RL\'s own files"); a Minari dataset: give the folder that holds data/metadata.json.'
        )
    if as_path.is_absolute() or as_path.exists() or dataset_id.startswith(".") or as_path.suffix:
        raise FileNotFoundError(
            f"{dataset_id!r} is not a Minari dataset folder: give the folder that holds data/metadata.json "
            "(or that data/ folder), or a dataset id such as mujoco/hopper/medium-v0."
        )
    if "://" not in dataset_id and not is_dataset_id(dataset_id):  # "hf://...": a remote's, Minari's to read
        raise DatasetError(
            f"{dataset_id!r} is neither a Minari dataset id nor a dataset folder: {DATASET_ID_FORM} "
            "(see `minari list local`)."
        )
    root = minari_root()
    ensure_dataset(dataset_id)
    if not is_local(dataset_id):
        if not download:
            close = difflib.get_close_matches(dataset_id, local_dataset_ids(root), n=3)
            get = (
                f"download it with `minari download {dataset_id}` (or download=True; RCQL and BC take "
                "dataset_kwargs=dict(download=True)), or set MINARI_DATASETS_PATH to a directory that "
                "holds it."
            )
            # a near-miss of a local id is most likely a typo: say so first, the download second
            close_ids = " or ".join(repr(c) for c in close)
            advice = f"Did you mean {close_ids}? If not, {get}" if close else get[:1].upper() + get[1:]
            raise FileNotFoundError(
                f"Minari dataset {dataset_id!r} is not in the local dataset root {root} "
                f"(MINARI_DATASETS_PATH, default ~/.minari/datasets). {advice}"
            )
        try:
            return minari.load_dataset(dataset_id, download=True)
        except Exception as exc:
            raise RuntimeError(
                f"Downloading Minari dataset {dataset_id!r} into {root} failed ({exc}). Check the id "
                f"(`minari list remote`) and the network, or run `minari download {dataset_id}` yourself."
            ) from exc
    return minari.load_dataset(dataset_id)


def minari_dataset_info(ds: minari.MinariDataset) -> DatasetInfo:
    """:return: the :class:`DatasetInfo` of an open Minari dataset, from its metadata alone."""
    meta = ds.storage.metadata
    env_spec = ds.env_spec
    return DatasetInfo(
        dataset_id=ds.id,
        env_id=None if env_spec is None else env_spec.id,
        env_spec=meta.get("env_spec"),
        ref_min_score=optional_float(meta.get("ref_min_score"), "ref_min_score", f"Minari dataset {ds.id!r}"),
        ref_max_score=optional_float(meta.get("ref_max_score"), "ref_max_score", f"Minari dataset {ds.id!r}"),
        n_transitions=int(ds.total_steps),
        n_episodes=int(ds.total_episodes),
    )


def from_minari(ds: minari.MinariDataset) -> TransitionData:
    """
    Read the transitions of an open Minari dataset into float32 arrays.

    :param ds: the dataset (:func:`open_minari`)
    :return: the transitions, not yet validated (:func:`rcql_sb3.data.load_dataset` does that)
    """
    obs_space, act_space = ds.observation_space, ds.action_space
    require_box(obs_space, "observation", f"Minari dataset {ds.id}'s")
    require_box(act_space, "action", f"Minari dataset {ds.id}'s")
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
    arrays = (obs, actions, rewards, next_obs, terms, truncs)
    return TransitionData.from_arrays(arrays, obs_space, act_space, minari_dataset_info(ds))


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
            "(a dataset shipped with rcql-sb3 is copied in again on its next use; one you made, make again)."
        ) from exc


def recover_env(dataset: Any, **make_kwargs: Any) -> gym.Env:
    """
    The gymnasium env a dataset was collected in.

    :param dataset: a Minari id or ``minari.MinariDataset`` (its stored env spec; ``eval_env=True`` in
        ``make_kwargs`` picks the evaluation env), a :class:`TransitionData` or :class:`DatasetInfo` (its
        stored env spec, else its local Minari dataset, else ``gym.make(env_id)``), a mapping with an
        ``env_id`` key, or a gymnasium env id
    :param make_kwargs: passed to ``gym.make`` (e.g. ``render_mode``)
    :return: a new env
    """
    if is_minari_dataset(dataset):
        if dataset.spec.env_spec is None:  # (the evaluation env defaults to it)
            raise DatasetError(
                f"Minari dataset {dataset.id!r} does not name the env it was collected in (no env_spec "
                "in its metadata): give the env yourself (gymnasium.make(...), or --env ENV_ID)."
            )
        return dataset.recover_environment(**make_kwargs)
    if isinstance(dataset, TransitionData):
        dataset = dataset.info
    if isinstance(dataset, DatasetInfo):
        if dataset.env_spec is not None and not make_kwargs.get("eval_env"):
            make_kwargs.pop("eval_env", None)
            return gym.make(gym.envs.registration.EnvSpec.from_json(dataset.env_spec), **make_kwargs)
        if dataset.dataset_id is not None and is_local(dataset.dataset_id):
            return recover_env(open_minari(dataset.dataset_id), **make_kwargs)
        env_id = dataset.env_id
    elif isinstance(dataset, Mapping):
        env_id = dataset.get("env_id")
    elif isinstance(dataset, (str, os.PathLike)):
        name = os.fspath(dataset)
        if name in gym.registry and not is_local(name):
            env_id = name
        else:
            return recover_env(open_minari(name), **make_kwargs)
    else:
        raise TypeError(f"Cannot recover an env from {type(dataset).__name__}.")
    if env_id is None:
        raise DatasetError(
            "The dataset does not name the env it was collected in (env_id is None): give the env yourself "
            "(gymnasium.make(...), or --env ENV_ID)."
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
    author_email: str | None = None,
    code_permalink: str | None = None,
    description: str | None = None,
    data_path: str | os.PathLike | None = None,
    overwrite: bool = False,
    compress: bool = False,
) -> minari.MinariDataset:
    """
    Write episodes as a Minari dataset (``minari.create_dataset_from_buffers``; no jax needed).

    The dataset is written in a staging folder of the root and moved into place once complete, so an
    interrupted or failed write leaves no half-written dataset, and an overwritten one stays whole until
    its replacement is.

    :param dataset_id: Minari id, e.g. ``"rcql/hopper/random-v0"``; must not exist yet (see ``overwrite``)
    :param episodes: one dict per episode with numpy arrays ``observations`` (T+1, obs_dim),
        ``actions`` (T, act_dim), ``rewards`` (T,), ``terminations`` (T,), ``truncations`` (T,);
        optional ``seed`` (int)
    :param env: the env (or its id / spec) the data was collected in; stored as the dataset's env spec
    :param ref_min_score: random-policy return, stored in the metadata as ``ref_min_score``
    :param ref_max_score: expert return, stored in the metadata as ``ref_max_score``
    :param algorithm_name: stored in the metadata
    :param author: stored in the metadata
    :param author_email: stored in the metadata
    :param code_permalink: stored in the metadata (a link to the code that made the data)
    :param description: stored in the metadata
    :param data_path: dataset root to write into (default: :func:`minari_root`)
    :param overwrite: replace a dataset of the same id
    :param compress: gzip the data file (:func:`compress_minari_dataset`)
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
    require_box(obs_space, "observation", "The env's")
    require_box(act_space, "action", "The env's")
    if len(episodes) == 0:
        raise DatasetError("No episodes to write.")

    buffers = []
    for i, ep in enumerate(episodes):
        buffers.append(_episode_buffer(EpisodeBuffer, i, ep, obs_space, act_space))

    root = Path(data_path) if data_path is not None else minari_root()
    check_dataset_id(dataset_id, root)
    target = root / dataset_id
    if target.exists() and not overwrite:
        raise FileExistsError(
            f"A Minari dataset {dataset_id!r} already exists at {target}; pick a new id or version."
        )
    _remove_stale_staging(root)
    staging = root / f"{_STAGING}{os.getpid()}-{time.time_ns()}"
    try:
        with _minari_root(staging), warnings.catch_warnings():
            # Minari warns about every optional metadata field left empty; that is noise here.
            warnings.filterwarnings("ignore", message=r".*is set to None.*", category=UserWarning)
            warnings.filterwarnings("ignore", message=r".*env_spec is None.*", category=UserWarning)
            ds = minari.create_dataset_from_buffers(
                dataset_id,
                buffers,
                env=spec,
                observation_space=obs_space,
                action_space=act_space,
                algorithm_name=algorithm_name,
                author=author,
                author_email=author_email,
                code_permalink=code_permalink,
                description=description,
            )
            extra = {}
            if ref_min_score is not None:
                extra["ref_min_score"] = float(ref_min_score)
            if ref_max_score is not None:
                extra["ref_max_score"] = float(ref_max_score)
            if extra:
                ds.storage.update_metadata(extra)
        if compress:
            compress_minari_dataset(staging / dataset_id)
        _move_into_place(staging / dataset_id, target, staging / ".replaced")
    finally:
        shutil.rmtree(staging, ignore_errors=True)  # what a failed write left; the replaced dataset
    return minari.MinariDataset(target / "data")


# Folders of the dataset root that datasets are written in before they are moved into place.
_STAGING = ".rcql-staging-"


def _move_into_place(new: Path, target: Path, old: Path) -> None:
    """Put the complete dataset ``new`` at ``target``; a dataset there moves to ``old`` (deleted later)."""
    replaced = False
    try:
        if target.exists():
            os.replace(target, old)
            replaced = True
        target.parent.mkdir(parents=True, exist_ok=True)
        os.replace(new, target)
    except BaseException:
        if replaced and not target.exists():  # interrupted between the two moves: the old one goes back
            os.replace(old, target)
        raise


def _remove_stale_staging(root: Path) -> None:
    """Delete the staging folders of writers that no longer run (killed with SIGKILL, say)."""
    for folder in root.glob(f"{_STAGING}*"):
        pid = folder.name[len(_STAGING) :].split("-", 1)[0]
        if pid.isdigit() and not _process_alive(int(pid)):
            shutil.rmtree(folder, ignore_errors=True)


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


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


def compress_minari_dataset(dataset_path: str | Path, level: int = 9) -> int:
    """
    Rewrite a Minari dataset's ``main_data.hdf5`` with gzip (and byte shuffling, which helps floats);
    Minari reads it unchanged. Used for the dataset shipped inside the package.

    :param dataset_path: the dataset folder (``<root>/<id>``, holding ``data/``)
    :param level: gzip level 1-9
    :return: the new file size in bytes
    """
    import h5py

    data_dir = Path(dataset_path) / "data"
    source = data_dir / "main_data.hdf5"
    tmp = data_dir / "main_data.hdf5.tmp"

    def copy_group(src: Any, dst: Any) -> None:
        dst.attrs.update(src.attrs)
        for name, item in src.items():
            if isinstance(item, h5py.Group):
                copy_group(item, dst.create_group(name))
            elif item.shape == ():  # scalars cannot be chunked or compressed
                dst.create_dataset(name, data=item[()])
                dst[name].attrs.update(item.attrs)
            else:
                dst.create_dataset(
                    name, data=item[()], compression="gzip", compression_opts=level, shuffle=True
                )
                dst[name].attrs.update(item.attrs)

    with h5py.File(source, "r") as src, h5py.File(tmp, "w") as dst:
        copy_group(src, dst)
    tmp.replace(source)
    size = source.stat().st_size
    meta_path = data_dir / "metadata.json"
    metadata = json.loads(meta_path.read_text())
    metadata["dataset_size"] = round(size / 1e6, 1)  # Minari records MB
    meta_path.write_text(json.dumps(metadata))
    return size
