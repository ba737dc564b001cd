"""Where a warning points: the user's line, not this package's or SB3's.

A fixed ``stacklevel`` is right for one call path only: the same check runs from the constructor (through
SB3's ``__init__`` and ``_setup_model``), from ``set_dataset``, from ``load`` or from a callback SB3
calls, so a fixed count points into SB3's files from one path and past the top of the stack from another.
Python 3.12's ``warnings.warn(skip_file_prefixes=...)`` does this; 3.11 has no such argument.
"""

from __future__ import annotations

import importlib.util
import os
import sys


def _package_dir(name: str) -> str | None:
    # find_spec, not import: SB3 imports torch, and the command-line tools import this module for --help
    spec = importlib.util.find_spec(name)
    if spec is None or spec.origin is None:
        return None
    return os.path.dirname(os.path.abspath(spec.origin)) + os.sep


#: files whose frames a warning skips: this package's and SB3's (its base classes call ours)
_INTERNAL = tuple(
    d for d in (_package_dir(__name__.rsplit(".", 1)[0]), _package_dir("stable_baselines3")) if d
)


def user_stacklevel() -> int:
    """
    :return: the ``stacklevel`` for a ``warnings.warn`` in the function calling this one that names the
        first frame outside this package and SB3 (the outermost frame where every one is inside, as when
        the command-line tools run).
    """
    frame = sys._getframe(1)  # the function that warns: stacklevel 1
    level = 1
    while frame.f_back is not None and os.path.abspath(frame.f_code.co_filename).startswith(_INTERNAL):
        frame = frame.f_back
        level += 1
    return level
