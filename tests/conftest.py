"""Shared pytest fixtures: tiny offline datasets built on the fly.

Fixtures (all session-scoped, built once per test session, in a temporary directory):

- ``minari_root``: a temporary Minari dataset root. Requesting any dataset fixture sets
  ``MINARI_DATASETS_PATH`` to it for the rest of the session (restored at the end), so
  ``rcql_sb3.data.load_dataset(id)`` and ``minari.load_dataset(id)`` find the tiny datasets.
- ``tiny_dataset_id``: ``"rcqltest/hopper/tiny-v0"``, a Minari id usable with ``load_dataset``:
  5 episodes of Hopper-v5 with uniform random actions (seeded), at most 100 steps each, so most
  end by termination and an episode that reaches 100 steps is truncated. Metadata has
  ``ref_min_score=-20.272305`` and ``ref_max_score=3234.3`` (D4RL's Hopper references).
- ``tiny_truncated_dataset_id``: ``"rcqltest/hopper/tiny-truncated-v0"``, 5 episodes capped at
  15 steps, so most end by truncation (time limit); same ref scores.
- ``tiny_d4rl_mapping``: the data of ``tiny_dataset_id`` as a D4RL-style dict of numpy arrays:
  ``observations``, ``actions``, ``rewards``, ``terminals``, ``timeouts``, ``next_observations``
  plus the metadata keys ``env_id``, ``ref_min_score``, ``ref_max_score``. A fresh copy per call,
  so tests may modify it.
- ``tiny_episodes``: the raw episodes of ``tiny_dataset_id`` (list of dicts, the input of
  ``write_minari_dataset``); tests must not modify them.
- ``benchmark_script``: ``benchmark_script("run_quality")`` imports ``benchmarks/run_quality.py``
  (the benchmarks are scripts, not a package) as a fresh module.

An autouse session fixture also points ``RCQL_SB3_CACHE_DIR`` at a temporary directory, so the
cluster cache of the tests never touches ``~/.cache``, and another runs the session in a temporary
working directory: MuJoCo writes its warnings (e.g. the deprecated ``settotalmass`` of gymnasium's
Hopper XML, on every ``gym.make``) to ``MUJOCO_LOG.TXT`` in the working directory, which must not
land in the checkout.
"""

from __future__ import annotations

import copy
import importlib.util
import os
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

HOPPER_REF_MIN = -20.272305
HOPPER_REF_MAX = 3234.3
TINY_ID = "rcqltest/hopper/tiny-v0"
TINY_TRUNCATED_ID = "rcqltest/hopper/tiny-truncated-v0"


def make_random_episodes(
    env_id: str, n_episodes: int, max_steps: int, seed: int
) -> list[dict[str, np.ndarray]]:
    """Episodes of uniform random actions, truncated at ``max_steps`` (the dataset's time limit)."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    episodes = []
    for e in range(n_episodes):
        obs, _ = env.reset(seed=seed + e)
        observations, actions, rewards, terms, truncs = [obs], [], [], [], []
        for t in range(max_steps):
            action = env.action_space.sample()
            obs, reward, terminated, truncated, _ = env.step(action)
            truncated = truncated or (t == max_steps - 1 and not terminated)
            observations.append(obs)
            actions.append(action)
            rewards.append(reward)
            terms.append(terminated)
            truncs.append(truncated)
            if terminated or truncated:
                break
        episodes.append(
            {
                "observations": np.asarray(observations),
                "actions": np.asarray(actions),
                "rewards": np.asarray(rewards, dtype=np.float64),
                "terminations": np.asarray(terms, dtype=bool),
                "truncations": np.asarray(truncs, dtype=bool),
                "seed": seed + e,
            }
        )
    env.close()
    return episodes


def episodes_to_d4rl(episodes: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The D4RL layout of episodes (with next_observations, as D4RL's qlearning_dataset gives)."""
    return {
        "observations": np.concatenate([ep["observations"][:-1] for ep in episodes]),
        "actions": np.concatenate([ep["actions"] for ep in episodes]),
        "rewards": np.concatenate([ep["rewards"] for ep in episodes]),
        "terminals": np.concatenate([ep["terminations"] for ep in episodes]),
        "timeouts": np.concatenate([ep["truncations"] for ep in episodes]),
        "next_observations": np.concatenate([ep["observations"][1:] for ep in episodes]),
    }


@pytest.fixture(scope="session", autouse=True)
def _isolated_cluster_cache(tmp_path_factory):
    old = os.environ.get("RCQL_SB3_CACHE_DIR")
    os.environ["RCQL_SB3_CACHE_DIR"] = str(tmp_path_factory.mktemp("rcql_cache"))
    yield
    if old is None:
        os.environ.pop("RCQL_SB3_CACHE_DIR", None)
    else:
        os.environ["RCQL_SB3_CACHE_DIR"] = old


@pytest.fixture(scope="session", autouse=True)
def _temporary_working_directory(tmp_path_factory):
    import rcql_sb3

    old_cwd, old_path = os.getcwd(), os.environ.get("PYTHONPATH")
    # subprocesses (python -m rcql_sb3.train) import the same rcql_sb3 as this process, wherever they run
    source_root = os.path.dirname(os.path.dirname(os.path.abspath(rcql_sb3.__file__)))
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (source_root, old_path) if p)
    os.chdir(tmp_path_factory.mktemp("cwd"))
    yield
    os.chdir(old_cwd)
    if old_path is None:
        os.environ.pop("PYTHONPATH", None)
    else:
        os.environ["PYTHONPATH"] = old_path


@pytest.fixture(scope="session")
def minari_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("minari")
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    yield root
    if old is None:
        os.environ.pop("MINARI_DATASETS_PATH", None)
    else:
        os.environ["MINARI_DATASETS_PATH"] = old


@pytest.fixture(scope="session")
def tiny_episodes():
    return make_random_episodes("Hopper-v5", n_episodes=5, max_steps=100, seed=0)


@pytest.fixture(scope="session")
def tiny_dataset_id(minari_root, tiny_episodes):
    from rcql_sb3.data import write_minari_dataset

    write_minari_dataset(
        TINY_ID,
        tiny_episodes,
        "Hopper-v5",
        ref_min_score=HOPPER_REF_MIN,
        ref_max_score=HOPPER_REF_MAX,
        algorithm_name="uniform random",
        author="rcql-sb3 tests",
        description="5 random Hopper-v5 episodes, at most 100 steps",
        data_path=minari_root,
    )
    return TINY_ID


@pytest.fixture(scope="session")
def tiny_truncated_dataset_id(minari_root):
    from rcql_sb3.data import write_minari_dataset

    episodes = make_random_episodes("Hopper-v5", n_episodes=5, max_steps=15, seed=100)
    write_minari_dataset(
        TINY_TRUNCATED_ID,
        episodes,
        "Hopper-v5",
        ref_min_score=HOPPER_REF_MIN,
        ref_max_score=HOPPER_REF_MAX,
        data_path=minari_root,
    )
    return TINY_TRUNCATED_ID


@pytest.fixture
def tiny_d4rl_mapping(tiny_dataset_id, tiny_episodes):
    mapping = episodes_to_d4rl(copy.deepcopy(tiny_episodes))
    mapping.update(env_id="Hopper-v5", ref_min_score=HOPPER_REF_MIN, ref_max_score=HOPPER_REF_MAX)
    return mapping


@pytest.fixture
def benchmark_script():
    def load(name: str):
        path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module  # as an import would (dataclasses look their module up there)
        spec.loader.exec_module(module)
        return module

    return load


@pytest.fixture
def tiny_rcql(tiny_dataset_id):
    """A factory of small RCQL models on the tiny dataset (keyword arguments override)."""

    def make(**kwargs):
        import gymnasium as gym

        from rcql_sb3 import RCQL

        settings = dict(
            batch_size=16,
            n_action_samples=2,
            behavior_pretrain_steps=2,
            policy_kwargs=dict(net_arch=[16]),
            seed=0,
            device="cpu",
        )
        return RCQL("MlpPolicy", gym.make("Hopper-v5"), dataset=tiny_dataset_id, **{**settings, **kwargs})

    return make
