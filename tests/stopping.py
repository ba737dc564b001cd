"""A callback that stops training the way a kill does (for the resume tests)."""

from __future__ import annotations

from stable_baselines3.common.callbacks import BaseCallback


class Kill(BaseCallback):
    """Raises KeyboardInterrupt at gradient step ``step``: no saving, no evaluation at the end."""

    def __init__(self, step: int) -> None:
        super().__init__()
        self.step = step

    def _on_step(self) -> bool:
        if self.model.num_timesteps == self.step:
            raise KeyboardInterrupt
        return True
