"""The error of a checkpoint folder that cannot be resumed, in a module that imports neither torch nor
Stable-Baselines3: the command-line tools name it among the user errors they report in one line before
they import either (:mod:`rcql_sb3.checkpoint` re-exports it)."""

from __future__ import annotations


class CheckpointError(ValueError):
    """A checkpoint folder that cannot be resumed (a file missing, cut or unreadable, e.g. a partial
    copy): the message names the folder and what to delete to go on."""
