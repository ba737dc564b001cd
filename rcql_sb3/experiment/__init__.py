"""The experiment layer, between the command-line tools and the algorithms: runs, grids, searches.

- :mod:`~rcql_sb3.experiment.config`: a run's hyperparameters (``zoo_configs``, ``-params``, checks) as a
  :class:`~rcql_sb3.experiment.config.RunSpec`;
- :mod:`~rcql_sb3.experiment.run`: one run in parts (dataset, env, model, callbacks) and
  :func:`~rcql_sb3.experiment.run.run_training`, the one-call API; :mod:`~rcql_sb3.experiment.folder`:
  its run folder; :mod:`~rcql_sb3.experiment.finetune`: its online fine-tuning phase;
- :mod:`~rcql_sb3.experiment.records`: the benchmark's JSON record of a run;
- :mod:`~rcql_sb3.experiment.grid`, :mod:`~rcql_sb3.experiment.runner`: grid files and running named
  jobs on Ray Tune; :mod:`~rcql_sb3.experiment.search`, :mod:`~rcql_sb3.experiment.study`,
  :mod:`~rcql_sb3.experiment.tune_search`: hyperparameter searches (Optuna, on Tune);
- :mod:`~rcql_sb3.experiment.collect`, :mod:`~rcql_sb3.experiment.replay_to_minari`: making datasets.

User mistakes raise :class:`~rcql_sb3.experiment.errors.UserError` (the tools print it in one line).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from rcql_sb3.lazy import lazy_exports

__all__ = [
    "ALGOS",
    "FAILED_FILE",
    "INTERRUPTED_FILE",
    "USER_ERRORS",
    "RunSpec",
    "UserError",
    "detect_algo",
    "find_model",
    "get_algo_class",
    "marks_failure",
    "parse_params",
    "resolve_hyperparams",
    "resolve_run",
    "run_failure",
    "run_interruption",
    "run_training",
    "task_name",
]

_MODULES = {
    "algos": ("ALGOS", "detect_algo", "get_algo_class"),
    "config": ("RunSpec", "parse_params", "resolve_hyperparams", "resolve_run", "task_name"),
    "errors": ("USER_ERRORS", "UserError"),
    "folder": (
        "FAILED_FILE",
        "INTERRUPTED_FILE",
        "find_model",
        "marks_failure",
        "run_failure",
        "run_interruption",
    ),
    "run": ("run_training",),
}
__getattr__, __dir__ = lazy_exports(
    __name__, {name: f"{__name__}.{module}" for module, names in _MODULES.items() for name in names}
)

if TYPE_CHECKING:
    from rcql_sb3.experiment.algos import ALGOS, detect_algo, get_algo_class
    from rcql_sb3.experiment.config import RunSpec, parse_params, resolve_hyperparams, resolve_run, task_name
    from rcql_sb3.experiment.errors import USER_ERRORS, UserError
    from rcql_sb3.experiment.folder import (
        FAILED_FILE,
        INTERRUPTED_FILE,
        find_model,
        marks_failure,
        run_failure,
        run_interruption,
    )
    from rcql_sb3.experiment.run import run_training
