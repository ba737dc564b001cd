"""rcql-sb3: Relaxed Conservative Q-Learning for offline RL on Stable-Baselines3."""

__version__ = "0.1.0"
