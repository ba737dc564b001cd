"""User mistakes: the error the experiment layer raises for them, and the errors from below that are one."""

from __future__ import annotations

from rcql_sb3.data import DatasetError
from rcql_sb3.params import HyperparameterError, UnsupportedSpaceError


class UserError(Exception):
    """A user mistake (bad flag value, unknown task, missing file): its message says what was wrong and
    how to fix it, in one sentence. The command-line tools report it in one line, exit code 2."""


# Errors of the layers below that describe a user mistake in one sentence: reported like UserError.
# FloatingPointError is training diverging (check_finite), which names the step and what to change.
USER_ERRORS = (UserError, DatasetError, HyperparameterError, UnsupportedSpaceError, FloatingPointError)


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM) during a run once its folder exists: the model trained so far is saved, as
    rl_zoo3 saves it, and the message says where it is and how to go on. A ``KeyboardInterrupt``, so
    that whatever stops on Ctrl-C still stops."""
