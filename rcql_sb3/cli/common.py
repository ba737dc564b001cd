"""What the command-line tools share: argparse errors in one line, user mistakes (the experiment
layer's :class:`~rcql_sb3.experiment.errors.UserError` and the like from below) in one line, exit 2,
and warnings in one line each."""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from rcql_sb3.experiment.errors import USER_ERRORS, UserError, interruption_summary

# The tools' name for a user mistake (the experiment layer raises it, the tools print it in one line).
CLIError = UserError


class OneLineArgumentParser(argparse.ArgumentParser):
    """
    ``argparse.ArgumentParser`` whose errors are one line (argparse prints the whole usage first).

    :param elsewhere: flags of rl-zoo's ``train.py`` that this tool does not take, with where their job
        is done here: an unrecognized one is named with that pointer
    """

    def __init__(self, *args: Any, elsewhere: dict[str, str] | None = None, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.elsewhere = dict(elsewhere or {})

    def error(self, message: str) -> None:  # type: ignore[override]
        if message.startswith("unrecognized arguments:"):
            given = [token.split("=", 1)[0] for token in message.split(":", 1)[1].split()]
            pointers: dict[str, list[str]] = {}
            for flag in dict.fromkeys(given):
                if flag in self.elsewhere:
                    pointers.setdefault(self.elsewhere[flag], []).append(flag)
            if pointers:
                message += " (" + "; ".join(f"{', '.join(f)}: {p}" for p, f in pointers.items()) + ")"
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


class NoteRepeated(argparse.Action):
    """
    argparse's ``store``, with a note on stderr when the option is given again: the last one wins (as in
    argparse and rl_zoo3), so a second ``-params`` drops the first one's settings without a word (e.g. a
    wrapper script's ``-params`` and the user's own).
    """

    def __init__(self, *args: object, **kwargs: object) -> None:
        super().__init__(*args, **kwargs)  # type: ignore[arg-type]
        self.given = False

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: object,
        option_string: str | None = None,
    ) -> None:
        if self.given:
            print(
                f"note: {option_string} is given more than once: the last one replaces the earlier ones; "
                f"give all of it after one {option_string}",
                file=sys.stderr,
            )
        self.given = True
        setattr(namespace, self.dest, values)


@contextlib.contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """
    Inside the block SIGTERM (``kill``, a batch scheduler ending a job) raises ``KeyboardInterrupt``, as
    Ctrl-C does: the run saves its model so far and is marked ``INTERRUPTED`` (so that it is not taken
    for a finished run) and its checkpoints stay resumable. Python's default for SIGTERM is to
    end at once, with no marker. SIGUSR1 stops a checkpointed run at its next gradient step with a
    checkpoint of that step, so that resuming loses nothing
    (:func:`rcql_sb3.stop_signal.stop_signal_checkpoints`); elsewhere it interrupts as SIGTERM does.
    """
    if threading.current_thread() is not threading.main_thread():  # only the main thread takes signals
        yield
        return

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt(f"signal {signum}")

    from rcql_sb3.stop_signal import stop_signal_checkpoints

    previous = signal.signal(signal.SIGTERM, interrupt)
    try:
        with stop_signal_checkpoints():
            yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_cli(
    parser: argparse.ArgumentParser,
    run: Callable[[argparse.Namespace], int],
    argv: Sequence[str] | None = None,
) -> int:
    """
    Parse ``argv`` and call ``run``; a user mistake becomes ``prog: error: ...`` on stderr and exit code 2,
    and each warning shown while it runs one ``prog: warning: ...`` line.

    :param parser: the tool's parser
    :param run: does the work, returns the exit code
    :param argv: arguments (default: ``sys.argv[1:]``)
    :return: the exit code
    """
    args = parser.parse_args(argv)
    formatwarning = warnings.formatwarning
    # Python's format names the file and repeats its source line, here the console script's
    # "sys.exit(main())"; a tool's user needs the message (records of warnings are not changed)
    warnings.formatwarning = lambda message, category, *_, **__: (
        f"{parser.prog}: {'warning' if category is UserWarning else category.__name__}: {message}\n"
    )
    try:
        return run(args)
    except USER_ERRORS as e:
        message = " ".join(str(e).split())  # one line, also for a multi-line message from below
        print(f"{parser.prog}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:
        # TrainingInterrupted says where the model so far is
        print(f"{parser.prog}: {interruption_summary(e, 'interrupted')}", file=sys.stderr)
        return 130
    finally:
        warnings.formatwarning = formatwarning
