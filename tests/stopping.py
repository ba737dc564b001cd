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


class Signal(BaseCallback):
    """Sends this process ``signum`` at gradient step ``step`` (as a batch scheduler or ``kill`` would)."""

    def __init__(self, step: int, signum: int) -> None:
        super().__init__()
        self.step, self.signum = step, signum

    def _on_step(self) -> bool:
        if self.model.num_timesteps == self.step:
            import os

            os.kill(os.getpid(), self.signum)
        return True
