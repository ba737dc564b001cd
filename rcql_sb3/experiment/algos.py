"""The algorithms a run can use: rl-zoo names to classes, and which algorithm saved a model zip."""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Any

from rcql_sb3.experiment.errors import UserError
from rcql_sb3.saved_zip import policy_class_of, read_saved_data

# --algo name -> (class name for get_algo_class, kwargs that define the algorithm, applied under the config)
ALGOS: dict[str, tuple[str, dict[str, Any]]] = {
    "rcql": ("rcql", {}),
    "cql": ("rcql", {"relaxation": False, "optimality_weighting": False}),
    "bc": ("bc", {}),
}

# Algorithms whose zips can be loaded, by rl-zoo name. Our own RCQL/BC are loaded lazily (layer 3).
SB3_ALGOS = ("a2c", "ddpg", "dqn", "ppo", "sac", "td3")
CONTRIB_ALGOS = ("ars", "crossq", "qrdqn", "recurrentppo", "tqc", "trpo")
OWN_ALGOS = ("rcql", "bc")
KNOWN_ALGOS = SB3_ALGOS + CONTRIB_ALGOS + OWN_ALGOS


def check_algo(algo: str) -> None:
    """Fail in one line for an ``--algo`` that is not rcql, cql or bc."""
    if algo not in ALGOS:
        raise UserError(f"unknown algorithm '{algo}': use one of {', '.join(ALGOS)}")


def constructor_defaults(algo: str) -> dict[str, Any]:
    """:return: the defaults of the constructor arguments of ``algo``'s class (:func:`get_algo_class`)."""
    import inspect

    signature = inspect.signature(get_algo_class(algo).__init__).parameters
    return {name: p.default for name, p in signature.items() if p.default is not inspect.Parameter.empty}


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
    raise UserError(f"unknown algorithm '{algo}': use one of {', '.join(KNOWN_ALGOS)}")


def read_model_zip(path: str | Path) -> dict:
    """
    :param path: model zip
    :return: its ``data`` entry (:func:`rcql_sb3.saved_zip.read_saved_data`), or a one-line
        :class:`UserError` where the file is not an SB3 model zip
    """
    try:
        return read_saved_data(path)
    except (OSError, KeyError, ValueError, zipfile.BadZipFile) as e:
        raise UserError(f"{path} is not a Stable-Baselines3 model zip ({e})") from e


def detect_algo(path: str | Path) -> str:
    """
    Guess the algorithm of a saved model from the policy class recorded in its zip.

    :param path: model zip
    :return: rl-zoo algorithm name
    """
    data = read_model_zip(path)
    module = str(data.get("policy_class", {}).get("__module__", ""))
    parts = module.split(".")
    if parts[0] == "rcql_sb3":
        saved = policy_class_of(data)
        return "bc" if saved is not None and "BC" in saved[1] else "rcql"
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
    raise UserError(f"cannot tell which algorithm saved {path}: pass --algo")
