"""What a saved SB3 model zip says about itself, read without loading it (standard library only)."""

from __future__ import annotations

import io
import json
import pathlib
import zipfile
from typing import Any


def read_saved_data(source: str | pathlib.Path | io.BufferedIOBase) -> dict[str, Any]:
    """
    :param source: the zip (its path, or an open file)
    :return: its ``data`` entry: SB3's JSON of the model's attributes
    :raises OSError, KeyError, ValueError, zipfile.BadZipFile: where it is not an SB3 model zip
    """
    with zipfile.ZipFile(source) as archive:
        return json.loads(archive.read("data"))


def policy_class_of(data: dict[str, Any]) -> tuple[str, str] | None:
    """:return: (module, class name) of the policy in :func:`read_saved_data`'s dict; None if not recorded."""
    policy = data.get("policy_class", {})
    # SB3 writes a class's methods as "<function RCQLPolicy.__init__ at 0x...>"
    init = str(policy.get("__init__", ""))
    name = init.split()[1].split(".")[0] if init.startswith("<function ") else None
    module = policy.get("__module__")
    return (str(module), name) if module and name else None


def saved_policy_class(path: str | pathlib.Path | io.BufferedIOBase) -> tuple[str, str] | None:
    """
    :param path: a model zip as SB3's ``load`` takes it (a path with or without ``.zip``, or a file)
    :return: (module, class name) of the policy the zip was saved with; None if it cannot be read
    """
    position = path.tell() if isinstance(path, io.BufferedIOBase) else None
    try:
        if isinstance(path, io.BufferedIOBase):
            path.seek(0)
            source: Any = path
        else:
            source = pathlib.Path(path)
            if not source.is_file():
                source = source.with_name(source.name + ".zip")
        return policy_class_of(read_saved_data(source))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None
    finally:
        if position is not None:  # a file is left where it was, for SB3's load to read it
            path.seek(position)


def saved_space_shapes(data: dict[str, Any]) -> dict[str, tuple[int, ...] | None]:
    """
    :param data: :func:`read_saved_data`'s dict
    :return: the shapes of the model's ``observation`` and ``action`` spaces, read from the JSON SB3
        writes beside each pickled space (``shape``, ``_shape`` in newer versions), so also for zips
        whose pickles need the old ``gym``; None where the zip does not say
    """
    shapes: dict[str, tuple[int, ...] | None] = {}
    for kind in ("observation", "action"):
        space = data.get(f"{kind}_space")
        shape = (space.get("_shape") or space.get("shape")) if isinstance(space, dict) else None
        shapes[kind] = tuple(int(n) for n in shape) if isinstance(shape, list) else None
    return shapes
