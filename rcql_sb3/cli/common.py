"""What the command-line tools share: one-line errors instead of tracebacks for user mistakes."""

from __future__ import annotations

import argparse
import json
import sys
import zipfile
from collections.abc import Callable, Sequence
from pathlib import Path


class CLIError(Exception):
    """A user mistake (bad flag value, unknown task, missing file): reported in one line, exit code 2."""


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
    except CLIError as e:
        print(f"{parser.prog}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return 130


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
