"""rcql-sb3: Relaxed Conservative Q-Learning for offline RL on Stable-Baselines3."""

__version__ = "0.1.0"

from rcql_sb3.bc import BC  # noqa: E402
from rcql_sb3.buffers import StaticReplayBuffer  # noqa: E402
from rcql_sb3.data import DatasetInfo, TransitionData, load_dataset  # noqa: E402
from rcql_sb3.rcql import RCQL  # noqa: E402

__all__ = ["BC", "RCQL", "DatasetInfo", "StaticReplayBuffer", "TransitionData", "load_dataset"]
