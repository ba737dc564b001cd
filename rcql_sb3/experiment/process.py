"""Which process holds a piece of shared work (a study's trial, a benchmark run's lock), and whether it
still lives: ``<pid> <host> <boot id>``, so that a token from another machine or an earlier boot
with the same host name and a reused pid is not taken for a live one."""

from __future__ import annotations

import os
import platform
from pathlib import Path


def boot_id() -> str:
    """:return: this boot's id (``-`` where the system has none)."""
    try:
        return Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        return "-"


def process_token() -> str:
    """:return: this process as ``<pid> <host> <boot id>``."""
    return f"{os.getpid()} {platform.node()} {boot_id()}"


def token_alive(token: str) -> bool | None:
    """
    :param token: a :func:`process_token` (a token without the boot id, of older locks, is read as
        this boot's)
    :return: whether its process lives; None for a process of another host (it cannot be asked)
    """
    pid, host, boot = (token.split() + ["", "", ""])[:3]
    if host != platform.node():
        return None
    if boot not in (boot_id(), "") or not pid.isdigit():
        return False
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's live process
        return True
    return True
