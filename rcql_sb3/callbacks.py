"""Callbacks of RCQL: the periodic behavior-policy refit and stored-Q refresh (Alg. 1 lines 2, 8–9)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from stable_baselines3.common.callbacks import BaseCallback


def iter_callbacks(callback: Any) -> Iterator[BaseCallback]:
    """
    Every SB3 callback in ``callback`` as ``learn`` takes it (one, a list, a ``CallbackList``), with the
    children of each (an ``EvalCallback``'s ``callback_on_new_best`` and ``callback_after_eval``,
    ``EveryNTimesteps``' callback): for refusing one that cannot work before training starts.
    """
    stack = list(callback) if isinstance(callback, (list, tuple)) else [callback]
    while stack:
        current = stack.pop()
        if not isinstance(current, BaseCallback):
            continue  # None, or a plain function (SB3 wraps it in a ConvertCallback)
        yield current
        listed = getattr(current, "callbacks", None)
        stack.extend(listed if isinstance(listed, (list, tuple)) else [])
        # an EvalCallback keeps callback_on_new_best apart from its EventCallback.callback
        stack.extend(
            getattr(current, name, None)
            for name in ("callback", "callback_after_eval", "callback_on_new_best")
        )


class BehaviorRefitCallback(BaseCallback):
    """
    Every ``refit_freq`` gradient steps: copy π_ψ into the frozen π_β' and refresh the stored Q.

    RCQL attaches this callback itself at the start of ``learn``; users never add it. It expects the
    model to provide ``sync_behavior_target()`` (which also re-derives C with ``relax_log_c="auto"``),
    ``refresh_stored_q(batch_size=...)`` and the switches ``relaxation``/``optimality_weighting``.

    The stored Q is ``min_j Q̄_j(s, a)`` of the target critics on every dataset sample (the thesis's
    "target Q values stored in the replay buffer in batches"); the optimality weights are recomputed
    from it by the buffer (cluster-normalised, see ``StaticReplayBuffer.set_stored_q``).

    :param refit_freq: Gradient steps between refits (``behavior_refit_freq``, 1000 in the thesis);
        env steps (``num_timesteps``) while fine-tuning online.
    :param batch_size: Batch size of the stored-Q pass over the dataset.
    :param verbose: Verbosity level.
    """

    def __init__(self, refit_freq: int = 1000, batch_size: int = 65536, verbose: int = 0) -> None:
        super().__init__(verbose)
        if refit_freq < 1:
            raise ValueError(f"refit_freq must be >= 1, got {refit_freq}")
        self.refit_freq = refit_freq
        self.batch_size = batch_size
        self.n_refits = 0

    def refit(self) -> None:
        """Do one refit now (also called by RCQL after pre-training)."""
        model = self.model
        if model.relaxation or model.optimality_weighting:
            model.sync_behavior_target()
            if model.relaxation:
                model.record_train("relax_log_c", model.log_c)
        if model.optimality_weighting:
            q = model.refresh_stored_q(batch_size=self.batch_size)
            model.record_train("stored_q_mean", float(q.mean()))
        self.n_refits += 1

    def _init_callback(self) -> None:
        self._refit_block = self.model.num_timesteps // self.refit_freq

    def _on_step(self) -> bool:
        # Count model steps, not callback calls, so a continued run (reset_num_timesteps=False) keeps
        # the same refit schedule; and refit when a multiple of refit_freq is passed, not only hit:
        # with n parallel envs (fine-tuning) num_timesteps moves n at a time.
        block = self.model.num_timesteps // self.refit_freq
        if block > self._refit_block:
            self._refit_block = block
            self.refit()
        return True
