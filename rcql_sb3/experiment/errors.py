"""User mistakes: the error the experiment layer raises for them, and the errors from below that are one."""

from __future__ import annotations

from rcql_sb3.checkpoint_errors import CheckpointError
from rcql_sb3.data import DatasetError
from rcql_sb3.params import HyperparameterError, UnsupportedSpaceError


class UserError(Exception):
    """A user mistake (bad flag value, unknown task, missing file): its message says what was wrong and
    how to fix it, in one sentence. The command-line tools report it in one line, exit code 2."""


# Errors of the layers below that describe a user mistake in one sentence: reported like UserError.
# FloatingPointError is training diverging (check_finite), which names the step and what to change.
# CheckpointError is a damaged checkpoint folder, which it names with what to delete.
USER_ERRORS = (
    UserError,
    DatasetError,
    HyperparameterError,
    UnsupportedSpaceError,
    FloatingPointError,
    CheckpointError,
)


def yaml_error(path: object, error: Exception) -> UserError:
    """
    A YAML syntax error of ``path`` in one line, each part with where PyYAML found it ("while parsing a
    flow sequence at line 3, column 9: expected ',' or ']', but got '<stream end>' at line 4, column
    1"): PyYAML's own message spreads that over several lines, whose first alone says neither.
    """

    def at(text: object, mark: object) -> str:
        return f"{text} at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else str(text)

    parts = [
        at(text, getattr(error, f"{part}_mark", None))
        for part in ("context", "problem")
        if (text := getattr(error, part, None))
    ]
    return UserError(f"cannot parse {path}: {': '.join(parts) if parts else str(error).splitlines()[0]}")


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM) during a run once its folder exists: the model trained so far is saved, as
    rl_zoo3 saves it, and the message says where it is and how to go on. A ``KeyboardInterrupt``, so
    that whatever stops on Ctrl-C still stops."""


def interruption_summary(error: KeyboardInterrupt, default: str) -> str:
    """
    :return: the one line an interruption says of itself where it names what it interrupted (a
        :class:`TrainingInterrupted`, a stop inside the behavior pre-training), else ``default`` (a bare
        Ctrl-C, a signal's "signal 15")
    """
    said = " ".join(str(error).split())
    return said if said.startswith("interrupted") else default
