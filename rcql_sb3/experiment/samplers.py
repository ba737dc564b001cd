"""The sampler of an ``--optimize`` study: Optuna's TPE or random sampler, seeded per trial.

Imported only once Optuna is known to be installed (:func:`rcql_sb3.experiment.search.import_optuna`).
"""

from __future__ import annotations

import warnings
from typing import Any

import optuna
from optuna.samplers import BaseSampler

SAMPLERS = ("tpe", "random")


class TrialSeededSampler(BaseSampler):
    """
    A sampler that is seeded anew for every trial, with ``seed`` + the trial's number.

    A study's processes share one storage, which numbers the trials: two processes that join the
    study at the same moment would, with one seed each, propose the same parameters (they see the same
    trials and draw the same numbers), while trial numbers are never shared. So a trial's proposal
    depends only on the study's seed, the trial's number and the trials before it, not on which
    process asks or when it joined: a study run in one process proposes what the same study run in
    several calls one after another proposes.

    :param kind: ``tpe`` (Optuna's ``TPESampler``, with ``constant_liar``: concurrent trials count as
        bad ones, so simultaneous workers spread out) or ``random``
    :param seed: the study's seed
    :param n_startup_trials: random trials before TPE models the results
    """

    def __init__(self, kind: str = "tpe", seed: int = 0, n_startup_trials: int = 5) -> None:
        if kind not in SAMPLERS:
            raise ValueError(f"unknown sampler {kind!r}: use one of {', '.join(SAMPLERS)}")
        self.kind, self.seed, self.n_startup_trials = kind, int(seed), int(n_startup_trials)
        self._inner = self._make(self.seed)

    def _make(self, seed: int) -> BaseSampler:
        if self.kind == "random":
            return optuna.samplers.RandomSampler(seed=seed)
        with warnings.catch_warnings():  # constant_liar is experimental before Optuna 4
            warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
            return optuna.samplers.TPESampler(
                n_startup_trials=self.n_startup_trials, seed=seed, constant_liar=True
            )

    def before_trial(self, study: Any, trial: Any) -> None:
        self._inner = self._make(self.seed + trial.number)
        self._inner.before_trial(study, trial)

    def infer_relative_search_space(self, study: Any, trial: Any) -> dict[str, Any]:
        return self._inner.infer_relative_search_space(study, trial)

    def sample_relative(self, study: Any, trial: Any, search_space: dict[str, Any]) -> dict[str, Any]:
        return self._inner.sample_relative(study, trial, search_space)

    def sample_independent(self, study: Any, trial: Any, param_name: str, param_distribution: Any) -> Any:
        return self._inner.sample_independent(study, trial, param_name, param_distribution)

    def after_trial(self, study: Any, trial: Any, state: Any, values: Any) -> None:
        self._inner.after_trial(study, trial, state, values)

    def reseed_rng(self) -> None:
        self._inner.reseed_rng()
