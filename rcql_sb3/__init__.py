"""rcql-sb3: Relaxed Conservative Q-Learning for offline RL on Stable-Baselines3."""

from __future__ import annotations

from typing import TYPE_CHECKING

from rcql_sb3.lazy import lazy_exports

__version__ = "0.1.0"

__all__ = ["BC", "RCQL", "DatasetInfo", "StaticReplayBuffer", "TransitionData", "load_dataset"]

__getattr__, __dir__ = lazy_exports(
    __name__,
    {
        "BC": "rcql_sb3.bc",
        "RCQL": "rcql_sb3.rcql",
        "DatasetInfo": "rcql_sb3.data",
        "StaticReplayBuffer": "rcql_sb3.buffers",
        "TransitionData": "rcql_sb3.data",
        "load_dataset": "rcql_sb3.data",
    },
)

if TYPE_CHECKING:
    from rcql_sb3.bc import BC
    from rcql_sb3.buffers import StaticReplayBuffer
    from rcql_sb3.data import DatasetInfo, TransitionData, load_dataset
    from rcql_sb3.rcql import RCQL
