"""Datasets shipped with the package, so the main job needs no network beyond PyPI.

They are stored in Minari's on-disk layout (``<namespace>/<name>-v<N>/data/main_data.hdf5`` with
gzip-compressed HDF5 and ``metadata.json``). :func:`ensure_dataset` copies one into the local Minari
root (:func:`rcql_sb3.data.minari_root`) the first time it is asked for, after which
it is an ordinary Minari dataset: ``minari.load_dataset("rcql/hopper/medium-v0")`` works everywhere.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from rcql_sb3.data.minari_io import dataset_path

SHIPPED_ROOT = Path(__file__).resolve().parent

# 30k transitions collected from the rl-zoo SAC Hopper agent, sampling its actions (D4RL's "medium"
# recipe); made with `python -m rcql_sb3.collect`, see README.md ("The shipped dataset").
DEFAULT_DATASET_ID = "rcql/hopper/medium-v0"


def shipped_dataset_ids() -> list[str]:
    """:return: the ids of the datasets inside the package, sorted."""
    ids = [p.parent.relative_to(SHIPPED_ROOT).as_posix() for p in SHIPPED_ROOT.glob("**/data/metadata.json")]
    return sorted(ids)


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
