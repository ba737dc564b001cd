"""rcql-collect: D4RL-style datasets from random actions and saved agents, with the right metadata."""

from __future__ import annotations

import sys
from pathlib import Path

import gymnasium as gym
import h5py
import minari
import numpy as np
import pytest

from rcql_sb3.cli import collect
from rcql_sb3.cli.common import CLIError
from rcql_sb3.data import load_dataset
from rcql_sb3.evaluation import D4RL_REF_SCORES
from rcql_sb3.experiment import collect as collect_lib
from rcql_sb3.experiment.algos import detect_algo

ZOO = Path(__file__).resolve().parents[2] / "shared" / "zoo"
needs_zoo = pytest.mark.skipif(not ZOO.is_dir(), reason="../shared/zoo (rl-zoo agents) not present")


@pytest.fixture
def collect_root(tmp_path, monkeypatch):
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


def test_random_policy_dataset_has_right_sizes_and_metadata(collect_root, capsys):
    code = collect.main(
        [
            "--env",
            "Hopper-v5",
            "--policy",
            "random",
            "-n",
            "300",
            "--seed",
            "3",
            "--dataset-id",
            "test/hopper/random-v0",
        ]
    )
    assert code == 0
    out = capsys.readouterr().out
    assert "wrote test/hopper/random-v0" in out and "300 steps" in out

    dataset = minari.load_dataset("test/hopper/random-v0")
    assert dataset.total_steps == 300
    assert dataset.spec.env_spec.id == "Hopper-v5"
    meta = dataset.storage.metadata
    assert (meta["ref_min_score"], meta["ref_max_score"]) == D4RL_REF_SCORES["hopper"]
    episodes = list(dataset.iterate_episodes())
    assert sum(len(ep.actions) for ep in episodes) == 300
    for ep in episodes:
        assert ep.observations.shape == (len(ep.actions) + 1, 11)
        # every episode ends exactly once: terminated, time limit, or cut at the end of collection
        assert (ep.terminations | ep.truncations).sum() == 1 and (ep.terminations[-1] or ep.truncations[-1])
    assert np.all(np.abs(np.concatenate([ep.actions for ep in episodes])) <= 1.0)

    data = load_dataset("test/hopper/random-v0")
    assert data.observations.shape == (300, 11) and data.actions.shape == (300, 3)
    assert data.env_id == "Hopper-v5" and data.ref_min_score == D4RL_REF_SCORES["hopper"][0]
    assert data.terminations.sum() + data.truncations.sum() == len(episodes)

    # same id again: refused without --overwrite, with a one-line error
    code = collect.main(["--env", "Hopper-v5", "-n", "10", "--dataset-id", "test/hopper/random-v0"])
    assert code == 2 and "--overwrite" in capsys.readouterr().err


def test_collect_is_reproducible_and_refs_can_be_given(collect_root):
    kwargs = dict(env_id="Hopper-v5", policies=["random"], n_steps=[50], seed=7, verbose=0)
    first = collect_lib.collect_dataset("test/hopper/a-v0", ref_min_score=0.0, ref_max_score=10.0, **kwargs)
    second = collect_lib.collect_dataset("test/hopper/b-v0", compress=True, **kwargs)  # gzip changes no value
    a, b = load_dataset("test/hopper/a-v0"), load_dataset("test/hopper/b-v0")
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.observations, b.observations)
    np.testing.assert_array_equal(a.next_observations, b.next_observations)
    with h5py.File(collect_root / "test/hopper/b-v0/data/main_data.hdf5") as f:
        assert f["episode_0/observations"].compression == "gzip"
    assert (a.ref_min_score, a.ref_max_score) == (0.0, 10.0)
    assert first["mean_return"] == pytest.approx(second["mean_return"])
    assert first["normalized_score"] == pytest.approx(10.0 * first["mean_return"])


def test_bad_collect_input(collect_root, capsys):
    assert (
        collect.main(["--env", "Hopper-v5", "--policy", "nothing.zip", "-n", "5", "--dataset-id", "tt/x-v0"])
        == 2
    )
    assert "no model at nothing.zip" in capsys.readouterr().err
    assert collect.main(["--env", "Hopper-v5", "--policy", "random", "random", "-n", "1", "2", "3",
                         "--dataset-id", "tt/x-v0"]) == 2  # fmt: skip
    assert "one per policy" in capsys.readouterr().err
    assert collect.main(["--env", "NoSuchEnv-v0", "-n", "5", "--dataset-id", "tt/x-v0"]) == 2
    assert "NoSuchEnv-v0" in capsys.readouterr().err
    # an agent of another env: one line comparing the spaces, not the networks' shape mismatch
    from stable_baselines3 import SAC

    SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8]}, device="cpu").save(
        collect_root.parent / "pend"
    )
    argv = [
        "--env",
        "Hopper-v5",
        "--policy",
        str(collect_root.parent / "pend.zip"),
        "-n",
        "5",
        "--dataset-id",
        "tt/x-v0",
    ]
    assert collect.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "observation space of shape (3,), Hopper-v5's has shape (11,)" in err
    assert not (collect_root / "tt").exists()
    (collect_root.parent / "notzip.zip").write_text("x")  # with --algo, nothing else looked inside it
    argv = ["--env", "Hopper-v5", "--policy", str(collect_root.parent / "notzip.zip"), "--algo", "sac"]
    assert collect.main([*argv, "-n", "5", "--dataset-id", "tt/x-v0"]) == 2
    assert "is not a Stable-Baselines3 model zip" in capsys.readouterr().err


def test_random_is_an_untrained_sac_policy_sampled_and_uniform_is_uniform():
    """D4RL's random tier: a randomly initialised SAC policy, seeded and sampled, so its actions depend
    on the state; ``uniform`` draws from the action space."""
    from stable_baselines3 import SAC

    env = gym.make("Hopper-v5")
    env.observation_space.seed(0)
    states = [env.observation_space.sample().clip(-3, 3) for _ in range(20)]
    random_policy = collect_lib.make_behavior_policy("random", 10, env, seed=4)
    got = [random_policy.act(s, False) for s in states]
    reference = SAC("MlpPolicy", env, buffer_size=1, seed=4, device="cpu")  # reseeds torch: same draws
    np.testing.assert_array_equal(got, [reference.predict(s, deterministic=False)[0] for s in states])
    means = np.array([reference.predict(s, deterministic=True)[0] for s in states])
    assert means.std(axis=0).min() > 1e-3  # state-dependent
    uniform = collect_lib.make_behavior_policy("uniform", 10, env, seed=4)
    got = [uniform.act(s, False) for s in states]
    env.action_space.seed(4)
    np.testing.assert_array_equal(got, [env.action_space.sample() for _ in states])
    assert (random_policy.name, random_policy.algo, uniform.name, uniform.algo) == (
        "random", "random", "uniform", "uniform"
    )  # fmt: skip


def test_episode_cut_at_policy_switch_is_truncated():
    env = gym.make("Pendulum-v1")  # never terminates, 200-step time limit
    policies = [collect_lib.make_behavior_policy("random", n, env, seed=0) for n in (250, 30)]
    episodes = collect_lib.collect_episodes(env, policies, verbose=0)
    assert [len(ep["actions"]) for ep in episodes] == [200, 50, 30]
    assert all(ep["truncations"][-1] and not ep["terminations"].any() for ep in episodes)


@needs_zoo
def test_rl_zoo_agents_load_and_are_detected():
    assert detect_algo(ZOO / "sac-Hopper.zip") == "sac"
    assert detect_algo(ZOO / "tqc-Hopper.zip") == "tqc"
    assert detect_algo(ZOO / "ppo-Hopper.zip") == "ppo"
    assert collect_lib.find_vecnormalize(ZOO / "ppo-Hopper.zip") == ZOO / "ppo-Hopper.vecnorm.pkl"
    assert collect_lib.find_vecnormalize(ZOO / "sac-Hopper.zip") is None
    vec_normalize = collect_lib.load_vecnormalize(ZOO / "ppo-Hopper.vecnorm.pkl")
    assert vec_normalize.obs_rms.mean.shape == (11,)
    assert sys.modules.get("gym") is not gym  # the unpickling alias is removed again
    with pytest.raises(CLIError):
        detect_algo(ZOO / "ppo-Hopper.vecnorm.pkl")


@needs_zoo
def test_mixture_of_zoo_agents_and_random(collect_root):
    summary = collect_lib.collect_dataset(
        "test/hopper/mix-v0",
        "Hopper-v5",
        policies=[str(ZOO / "sac-Hopper.zip"), str(ZOO / "ppo-Hopper.zip"), "random"],
        n_steps=[200],
        verbose=0,
    )
    data = load_dataset("test/hopper/mix-v0")
    assert summary["n_steps"] == len(data.rewards) == 200  # split over three policies: 67, 67, 66
    meta = minari.load_dataset("test/hopper/mix-v0").storage.metadata
    assert "sac" in meta["algorithm_name"] and "ppo" in meta["algorithm_name"]
    assert "sac-Hopper.zip: 67" in meta["description"] and "random: 66" in meta["description"]


@pytest.mark.parametrize(
    "dataset_id, message",
    [
        ("nohyphen", "is not a Minari dataset id"),
        ("tt/pendulum/noversion", "is not a Minari dataset id"),
        ("../victim-v0", "is not a Minari dataset id"),
        ("/abs/victim-v0", "is not a Minari dataset id"),
        ("tt/pen dulum/x-v0", "is not a Minari dataset id"),
        ("tt//x-v0", "is not a Minari dataset id"),
        ("tt/old-v0/inner-v0", "would lie inside the dataset 'tt/old-v0'"),
        ("tt/ns-v1", "is a folder of other datasets"),
    ],
)
def test_dataset_ids_are_checked_before_anything_is_collected(dataset_id, message, collect_root, capsys,
                                                                monkeypatch):  # fmt: skip
    collect_lib.collect_dataset("tt/old-v0", "Pendulum-v1", policies=["uniform"], n_steps=[5], verbose=0)
    victim = collect_root.parent / "victim-v0"  # a folder beside the root, shaped like a dataset
    (victim / "data").mkdir(parents=True)
    (victim / "notes.txt").write_text("keep me")
    (collect_root / "tt" / "ns-v1" / "a-v0" / "data").mkdir(parents=True)  # a namespace that ends in -v1
    before = sorted(p for p in collect_root.parent.rglob("*"))

    def no_collection(*args, **kwargs):
        raise AssertionError("collected before checking the id")

    monkeypatch.setattr(collect_lib, "collect_episodes", no_collection)
    argv = [
        "--env",
        "Pendulum-v1",
        "--policy",
        "uniform",
        "-n",
        "5",
        "--dataset-id",
        dataset_id,
        "--overwrite",
    ]
    assert collect.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("rcql-collect: error: ") and message in err and len(err.strip().splitlines()) == 1
    assert sorted(p for p in collect_root.parent.rglob("*")) == before  # nothing made, nothing removed
    assert (victim / "notes.txt").read_text() == "keep me"


def test_overwrite_keeps_the_old_dataset_until_the_new_one_is_complete(collect_root, monkeypatch):
    kwargs = dict(env_id="Pendulum-v1", policies=["uniform"], verbose=0)
    collect_lib.collect_dataset("tt/p-v0", n_steps=[20], **kwargs)
    (collect_root / ".rcql-staging-999999999-1" / "t").mkdir(parents=True)  # a killed writer's leftovers
    create = minari.create_dataset_from_buffers

    def interrupted(dataset_id, buffers, **create_kwargs):
        create(dataset_id, buffers, **create_kwargs)  # the new data file is written, then the stop
        raise KeyboardInterrupt

    monkeypatch.setattr(minari, "create_dataset_from_buffers", interrupted)
    with pytest.raises(KeyboardInterrupt):
        collect_lib.collect_dataset("tt/p-v0", n_steps=[30], overwrite=True, **kwargs)
    assert load_dataset("tt/p-v0").observations.shape[0] == 20  # the old one, whole
    assert not list(collect_root.glob(".rcql-staging-*"))  # this write's staging and the stale one
    monkeypatch.setattr(minari, "create_dataset_from_buffers", create)
    collect_lib.collect_dataset("tt/p-v0", n_steps=[30], overwrite=True, compress=True, **kwargs)
    assert load_dataset("tt/p-v0").observations.shape[0] == 30
    assert minari.load_dataset("tt/p-v0").total_steps == 30 and not list(collect_root.glob(".rcql-staging-*"))


def test_one_step_total_is_split_over_the_policies_with_its_remainder(collect_root, capsys):
    argv = ["--env", "Pendulum-v1", "--policy", "uniform", "random", "--dataset-id"]
    assert collect.main([*argv, "tt/split-v0", "-n", "3"]) == 0
    assert "3 steps" in capsys.readouterr().out
    assert collect.main([*argv, "tt/one-v0", "-n", "1"]) == 2
    assert "-n/--n-steps 1 is split over 2 policies: give at least one step each" in capsys.readouterr().err
