"""Package exports that load on first use (PEP 562): what a package's ``__init__`` re-exports without
importing it. The exports pull in torch and Stable-Baselines3, seconds of imports, and the command-line
tools import these packages on their way to print ``--help``."""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any


def lazy_exports(
    package: str, exports: Mapping[str, str]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """
    :param package: the package's ``__name__``
    :param exports: each exported name -> the module that defines it
    :return: the package's module-level ``__getattr__`` and ``__dir__``
    """
    namespace = importlib.import_module(package).__dict__

    def __getattr__(name: str) -> Any:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        namespace[name] = value  # later lookups find it without calling this
        return value

    def __dir__() -> list[str]:
        return sorted({*namespace, *exports})

    return __getattr__, __dir__
