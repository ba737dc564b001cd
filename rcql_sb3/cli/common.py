"""What the command-line tools share: one-line errors instead of tracebacks for user mistakes, and the
``FAILED`` marker of run folders whose training did not finish."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import traceback
import zipfile
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from rcql_sb3.data import DatasetError
from rcql_sb3.params import HyperparameterError, UnsupportedSpaceError

# Written into a run folder when its training raised or was interrupted: the error's first line, then
# the traceback. rcql-evaluate, rcql-plot and the benchmark runner skip such runs.
FAILED_FILE = "FAILED"


class CLIError(Exception):
    """A user mistake (bad flag value, unknown task, missing file): reported in one line, exit code 2."""


# Errors of the layers below that describe a user mistake in one sentence: reported like CLIError.
# FloatingPointError is training diverging (check_finite), which names the step and what to change.
USER_ERRORS = (CLIError, DatasetError, HyperparameterError, UnsupportedSpaceError, FloatingPointError)


class OneLineArgumentParser(argparse.ArgumentParser):
    """``argparse.ArgumentParser`` whose errors are one line (argparse prints the whole usage first)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def run_cli(
    parser: argparse.ArgumentParser,
    run: Callable[[argparse.Namespace], int],
    argv: Sequence[str] | None = None,
) -> int:
    """
    Parse ``argv`` and call ``run``; a ``CLIError`` becomes ``prog: error: ...`` on stderr and exit code 2.

    :param parser: the tool's parser
    :param run: does the work, returns the exit code
    :param argv: arguments (default: ``sys.argv[1:]``)
    :return: the exit code
    """
    args = parser.parse_args(argv)
    try:
        return run(args)
    except USER_ERRORS as e:
        message = " ".join(str(e).split())  # one line, also for a multi-line message from below
        print(f"{parser.prog}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130


def run_failure(run_path: str | Path) -> str | None:
    """
    :param run_path: a run folder
    :return: the first line of its ``FAILED`` marker (the error), or None when it has none
    """
    path = Path(run_path) / FAILED_FILE
    if not path.is_file():
        return None
    lines = path.read_text(errors="replace").splitlines()
    return lines[0].strip() if lines and lines[0].strip() else "failed"


@contextlib.contextmanager
def marks_failure(run_path: str | Path) -> Iterator[None]:
    """
    Write ``run_path/FAILED`` (the error and its traceback) when the block raises or is interrupted,
    then re-raise, so that a half-written run folder is never taken for a finished one.

    :param run_path: the run folder, already created
    """
    try:
        yield
    except BaseException as e:
        summary = "interrupted (KeyboardInterrupt)" if isinstance(e, KeyboardInterrupt) else None
        summary = summary or f"{type(e).__name__}: {' '.join(str(e).split())}".rstrip(": ")
        with contextlib.suppress(OSError):  # the original error matters more than the marker
            details = "".join(traceback.format_exception(type(e), e, e.__traceback__))
            (Path(run_path) / FAILED_FILE).write_text(f"{summary}\n\n{details}")
        raise


# Algorithms whose zips can be loaded, by rl-zoo name. Our own RCQL/BC are loaded lazily (layer 3).
SB3_ALGOS = ("a2c", "ddpg", "dqn", "ppo", "sac", "td3")
CONTRIB_ALGOS = ("ars", "crossq", "qrdqn", "recurrentppo", "tqc", "trpo")
OWN_ALGOS = ("rcql", "bc")
KNOWN_ALGOS = SB3_ALGOS + CONTRIB_ALGOS + OWN_ALGOS


def get_algo_class(algo: str) -> type:
    """
    :param algo: rl-zoo algorithm name (``sac``, ``tqc``, ``ppo``, ..., ``rcql``, ``bc``)
    :return: the algorithm class
    """
    algo = algo.lower()
    if algo in SB3_ALGOS:
        import stable_baselines3

        return getattr(stable_baselines3, algo.upper())
    if algo in CONTRIB_ALGOS:
        import sb3_contrib

        names = {"crossq": "CrossQ", "qrdqn": "QRDQN", "recurrentppo": "RecurrentPPO"}
        return getattr(sb3_contrib, names.get(algo, algo.upper()))
    if algo == "rcql":
        from rcql_sb3.rcql import RCQL

        return RCQL
    if algo == "bc":
        from rcql_sb3.bc import BC

        return BC
    raise CLIError(f"unknown algorithm '{algo}': use one of {', '.join(KNOWN_ALGOS)}")


def detect_algo(path: str | Path) -> str:
    """
    Guess the algorithm of a saved model from the policy class recorded in its zip.

    :param path: model zip
    :return: rl-zoo algorithm name
    """
    try:
        with zipfile.ZipFile(path) as archive:
            data = json.loads(archive.read("data"))
    except (OSError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as e:
        raise CLIError(f"{path} is not a Stable-Baselines3 model zip ({e})") from e
    module = str(data.get("policy_class", {}).get("__module__", ""))
    parts = module.split(".")
    if parts[0] == "rcql_sb3":
        init = str(data.get("policy_class", {}).get("__init__", ""))
        return "bc" if "BC" in init.split(".")[0] else "rcql"
    for name in parts:
        if name in KNOWN_ALGOS:
            return name
    # ActorCriticPolicy lives in common.policies for A2C, PPO and TRPO: tell them apart by their fields
    if "cg_max_steps" in data:
        return "trpo"
    if "clip_range" in data:
        return "ppo"
    if "gae_lambda" in data:
        return "a2c"
    raise CLIError(f"cannot tell which algorithm saved {path}: pass --algo")
