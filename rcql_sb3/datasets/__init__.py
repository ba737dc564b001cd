"""Datasets shipped with the package, so the main job needs no network beyond PyPI.

They are stored in Minari's on-disk layout (``<namespace>/<name>-v<N>/data/main_data.hdf5`` with
gzip-compressed HDF5 and ``metadata.json``). :func:`ensure_dataset` copies one into the local Minari
root (:func:`rcql_sb3.data.minari_root`) the first time it is asked for (opening it by id does,
:func:`rcql_sb3.data.minari_io.open_minari`), after which it is an ordinary Minari dataset:
``minari.load_dataset("rcql/hopper/medium-v0")`` works everywhere.
"""

from __future__ import annotations

from rcql_sb3.data.minari_io import SHIPPED_ROOT, ensure_dataset, shipped_dataset_path

__all__ = [
    "DEFAULT_DATASET_ID",
    "SHIPPED_ROOT",
    "ensure_dataset",
    "shipped_dataset_path",
]

# 30k transitions collected from the rl-zoo SAC Hopper agent, sampling its actions (D4RL's "medium"
# recipe); made with `python -m rcql_sb3.collect`, see README.md ("The two commands").
DEFAULT_DATASET_ID = "rcql/hopper/medium-v0"
