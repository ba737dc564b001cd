"""Where a warning points: the user's line, not this package's or SB3's.

A fixed ``stacklevel`` is right for one call path only: the same check runs from the constructor (through
SB3's ``__init__`` and ``_setup_model``), from ``set_dataset``, from ``load`` or from a callback SB3
calls, so a fixed count points into SB3's files from one path and past the top of the stack from another.
Python 3.12's ``warnings.warn(skip_file_prefixes=...)`` does this; 3.11 has no such argument.
"""

from __future__ import annotations

import os
import sys

import stable_baselines3

#: files whose frames a warning skips: this package's and SB3's (its base classes call ours)
_INTERNAL = tuple(
    os.path.dirname(os.path.abspath(module.__file__)) + os.sep
    for module in (sys.modules[__name__.rsplit(".", 1)[0]], stable_baselines3)
    if module.__file__ is not None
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
