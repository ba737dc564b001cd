"""Tests of rcql_sb3.data: loading Minari datasets and D4RL mappings, validation, writing."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import gymnasium as gym
import minari
import numpy as np
import pytest
from gymnasium import spaces

from rcql_sb3.data import (
    DatasetError,
    DatasetInfo,
    dataset_env_id,
    dataset_path,
    load_dataset,
    recover_env,
    write_minari_dataset,
)

REPO_ROOT = Path(__file__).resolve().parents[1]


def shared_minari_root() -> Path | None:
    candidates = []
    if os.environ.get("RCQL_SB3_SHARED"):
        shared = Path(os.environ["RCQL_SB3_SHARED"])
        candidates += [shared / "minari", shared]
    candidates.append(REPO_ROOT.parent / "shared" / "minari")
    for root in candidates:
        if (root / "bench" / "hopper" / "medium-v0" / "data").exists():
            return root
    return None


def test_minari_id_gives_flat_transitions(tiny_dataset_id, tiny_episodes):
    data = load_dataset(tiny_dataset_id)
    lengths = [len(ep["rewards"]) for ep in tiny_episodes]
    assert len(data) == sum(lengths)
    assert data.num_episodes == len(tiny_episodes)
    assert data.observations.dtype == np.float32 and data.observations.shape == (sum(lengths), 11)
    np.testing.assert_allclose(
        data.observations[: lengths[0]], tiny_episodes[0]["observations"][:-1], rtol=1e-6
    )
    np.testing.assert_allclose(
        data.next_observations[: lengths[0]], tiny_episodes[0]["observations"][1:], rtol=1e-6
    )
    np.testing.assert_allclose(data.actions[-lengths[-1] :], tiny_episodes[-1]["actions"], rtol=1e-6)
    assert data.env_id == "Hopper-v5"
    assert data.dataset_id == tiny_dataset_id
    assert data.ref_min_score == pytest.approx(-20.272305)
    assert data.ref_max_score == pytest.approx(3234.3)
    ends = np.cumsum(lengths) - 1
    assert np.array_equal(np.flatnonzero(data.next_indices < 0), ends)
    inner = np.setdiff1d(np.arange(len(data)), ends)
    assert np.array_equal(data.next_indices[inner], inner + 1)
    np.testing.assert_array_equal(
        data.terminations, np.concatenate([ep["terminations"] for ep in tiny_episodes])
    )
    np.testing.assert_array_equal(
        data.truncations, np.concatenate([ep["truncations"] for ep in tiny_episodes])
    )


def test_minari_object_and_id_agree(tiny_dataset_id):
    a = load_dataset(tiny_dataset_id)
    b = load_dataset(minari.load_dataset(tiny_dataset_id))
    for name in ("observations", "actions", "rewards", "next_observations", "terminations", "truncations"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


def test_truncation_and_termination_are_kept_apart(tiny_truncated_dataset_id):
    ds = minari.load_dataset(tiny_truncated_dataset_id)
    data = load_dataset(tiny_truncated_dataset_id)
    ends = np.flatnonzero(data.next_indices < 0)
    assert len(ends) == ds.total_episodes
    # Every episode ends with exactly one flag, and nowhere else.
    assert np.array_equal(np.flatnonzero(data.terminations | data.truncations), ends)
    assert not (data.terminations & data.truncations).any()
    episodes = list(ds.iterate_episodes())
    n_trunc = sum(bool(ep.truncations[-1]) and not bool(ep.terminations[-1]) for ep in episodes)
    n_term = sum(bool(ep.terminations[-1]) for ep in episodes)
    assert data.truncations.sum() == n_trunc and data.terminations.sum() == n_term
    assert n_trunc >= 1  # the fixture's 15-step cap truncates episodes


def test_mapping_with_next_observations_equals_minari(tiny_dataset_id, tiny_d4rl_mapping):
    a = load_dataset(tiny_dataset_id)
    b = load_dataset(tiny_d4rl_mapping)
    for name in (
        "observations",
        "actions",
        "rewards",
        "next_observations",
        "terminations",
        "truncations",
        "next_indices",
    ):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert b.env_id == "Hopper-v5" and b.ref_max_score == pytest.approx(3234.3)


def test_mapping_without_next_observations_drops_unknown_successors():
    # Two episodes: a terminal one of 3 steps, then a time-limited one of 4 steps.
    obs = np.arange(7 * 2, dtype=np.float32).reshape(7, 2)
    mapping = {
        "observations": obs,
        "actions": np.zeros((7, 1), dtype=np.float32),
        "rewards": np.arange(7, dtype=np.float32),
        "terminals": np.array([0, 0, 1, 0, 0, 0, 0], dtype=bool),
        "timeouts": np.array([0, 0, 0, 0, 0, 0, 1], dtype=bool),
    }
    data = load_dataset(mapping, action_space=spaces.Box(-1, 1, (1,)))
    # The timeout step (index 6) has no known next observation and is dropped.
    np.testing.assert_array_equal(data.rewards, [0, 1, 2, 3, 4, 5])
    np.testing.assert_array_equal(data.next_observations[:2], obs[1:3])
    np.testing.assert_array_equal(data.next_observations[3:], obs[4:7])
    np.testing.assert_array_equal(data.terminations, [0, 0, 1, 0, 0, 0])
    # The shortened episode now ends at index 5, by a cut: it bootstraps from obs[6].
    np.testing.assert_array_equal(data.truncations, [0, 0, 0, 0, 0, 1])
    np.testing.assert_array_equal(data.next_indices, [1, 2, -1, 4, 5, -1])


def test_transition_data_roundtrip_and_info(tiny_dataset_id):
    data = load_dataset(tiny_dataset_id)
    again = load_dataset(data, observation_space=data.observation_space, action_space=data.action_space)
    np.testing.assert_array_equal(again.observations, data.observations)
    info = data.info
    assert isinstance(info, DatasetInfo) and info.n_transitions == len(data) > 0
    assert info.env_id == "Hopper-v5" and info.ref_min_score == data.ref_min_score
    assert info.n_episodes == data.num_episodes == 5 and '"id": "Hopper-v5"' in info.env_spec
    assert data.get_normalized_score(data.ref_max_score) == pytest.approx(100.0)


def test_missing_minari_id_names_id_root_and_command(minari_root):
    with pytest.raises(FileNotFoundError) as err:
        load_dataset("rcqltest/nothing/here-v0")
    msg = str(err.value)
    assert "rcqltest/nothing/here-v0" in msg
    assert str(minari_root) in msg and "MINARI_DATASETS_PATH" in msg
    assert "minari download rcqltest/nothing/here-v0" in msg
    # not an id at all: said so, not sent to `minari download`
    for malformed in ("hello world", "mujoco/hopper/medium"):
        with pytest.raises(DatasetError, match="is neither a Minari dataset id nor a dataset folder") as err:
            load_dataset(malformed)
        assert "minari download" not in str(err.value)


def test_the_shipped_dataset_opens_by_id_from_python_in_an_empty_root(tmp_path, monkeypatch):
    # no CLI run has copied it into this root before: the id alone must do, as the README says
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "empty"))
    data = load_dataset("rcql/hopper/medium-v0")
    assert len(data) == 30_000 and data.env_id == "Hopper-v5"
    assert (tmp_path / "empty" / "rcql" / "hopper" / "medium-v0" / "data" / "metadata.json").is_file()
    assert minari.load_dataset("rcql/hopper/medium-v0").total_steps == 30_000  # now Minari's own too


def _mapping(n=20, obs_dim=3, act_dim=2, seed=0):
    rng = np.random.default_rng(seed)
    terms = np.zeros(n, dtype=bool)
    terms[n // 2] = True
    timeouts = np.zeros(n, dtype=bool)
    timeouts[-1] = True
    obs = rng.normal(size=(n + 1, obs_dim)).astype(np.float32)
    return {
        "observations": obs[:-1],
        "actions": rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "terminals": terms,
        "timeouts": timeouts,
        "next_observations": obs[1:].copy(),  # one chain: each step starts where the last one ended
    }


BOX2 = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)


@pytest.mark.parametrize(
    "key,value,fragment",
    [
        ("rewards", np.nan, "rewards contain NaN or inf"),
        ("observations", np.inf, "observations contain NaN or inf"),
        ("next_observations", -np.inf, "next_observations contain NaN or inf"),
        ("actions", np.nan, "actions contain NaN or inf"),
    ],
)
def test_nan_and_inf_are_rejected(key, value, fragment):
    mapping = _mapping()
    mapping[key][7] = value
    with pytest.raises(DatasetError, match=fragment) as err:
        load_dataset(mapping, action_space=BOX2)
    assert "first at index 7" in str(err.value)


def test_empty_dataset_is_rejected():
    mapping = {k: v[:0] for k, v in _mapping().items()}
    with pytest.raises(DatasetError, match="empty"):
        load_dataset(mapping, action_space=BOX2)


def test_unequal_lengths_are_rejected():
    mapping = _mapping()
    mapping["rewards"] = mapping["rewards"][:-3]
    with pytest.raises(DatasetError, match="unequal lengths") as err:
        load_dataset(mapping, action_space=BOX2)
    assert "rewards: 17" in str(err.value) and "observations: 20" in str(err.value)


def test_non_box_spaces_are_not_supported_yet(minari_root):
    with pytest.raises(
        DatasetError, match=r"action space is Discrete\(3\): Discrete action spaces are not supported yet"
    ):
        load_dataset(_mapping(), action_space=spaces.Discrete(3))
    with pytest.raises(
        DatasetError,
        match="observation space is Dict.*Dict observation spaces are not supported yet.*"
        "Flatten the observations .* as a D4RL-style dict of arrays",
    ):
        load_dataset(
            _mapping(), observation_space=spaces.Dict({"x": spaces.Box(-1, 1, (3,))}), action_space=BOX2
        )
    # A Minari dataset with a Discrete action space (CartPole) is refused before its data is read.
    from minari.data_collector import EpisodeBuffer

    env = gym.make("CartPole-v1")
    obs, _ = env.reset(seed=0)
    observations, actions = [obs], []
    for _ in range(5):
        a = env.action_space.sample()
        obs, *_ = env.step(a)
        observations.append(obs)
        actions.append(a)
    buf = EpisodeBuffer(
        observations=np.array(observations),
        actions=np.array(actions),
        rewards=np.ones(5),
        terminations=np.zeros(5, dtype=bool),
        truncations=np.r_[np.zeros(4, dtype=bool), True],
        infos={},
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers("rcqltest/cartpole/discrete-v0", [buf], env=env)
    with pytest.raises(
        DatasetError, match="Minari dataset rcqltest/cartpole/discrete-v0's action space is Discrete"
    ):
        load_dataset("rcqltest/cartpole/discrete-v0")


def test_space_shape_mismatch_is_rejected(tiny_dataset_id):
    with pytest.raises(DatasetError, match=r"shape \(11,\) but the env's has \(12,\)"):
        load_dataset(tiny_dataset_id, observation_space=spaces.Box(-np.inf, np.inf, (12,), dtype=np.float64))


def test_space_bounds_mismatch_is_rejected_for_actions_and_a_warning_for_observations(tiny_dataset_id):
    with pytest.raises(DatasetError, match="action space bounds differ.*low at dims"):
        load_dataset(tiny_dataset_id, action_space=spaces.Box(-2.0, 1.0, (3,), dtype=np.float32))
    # observations are standardised with the data's statistics, never scaled by the bounds
    with pytest.warns(UserWarning, match="observation space bounds differ.*is it the env the dataset"):
        data = load_dataset(tiny_dataset_id, observation_space=spaces.Box(-1.0, 1.0, (11,), dtype=np.float64))
    assert len(data) > 0


def test_a_mapping_without_next_observations_is_checked_as_passed():
    # 10 rows of one time-limited episode; the last is dropped when next observations are derived,
    # and the errors still name the arrays as the caller passed them
    mapping = {
        "observations": np.zeros((10, 3)),
        "actions": np.zeros((10, 2)),
        "rewards": np.zeros(10),
        "terminals": np.zeros(10),
        "timeouts": np.eye(1, 10, 9)[0],
    }
    pendulum = gym.make("Pendulum-v1")
    with pytest.raises(
        DatasetError, match=r"actions have shape \(10, 2\) but the action space .* needs \(N, 1\)"
    ):
        load_dataset(
            mapping, observation_space=pendulum.observation_space, action_space=pendulum.action_space
        )
    mapping["actions"] = np.zeros((10, 1))
    mapping["rewards"][9] = np.nan  # the dropped row: refused like a NaN anywhere else
    with pytest.raises(DatasetError, match=r"rewards contain NaN or inf .* the first at index 9"):
        load_dataset(
            mapping, observation_space=pendulum.observation_space, action_space=pendulum.action_space
        )
    mapping["rewards"][9] = 0.0
    spaces_of = dict(observation_space=pendulum.observation_space, action_space=pendulum.action_space)
    assert len(load_dataset(mapping, **spaces_of)) == 9


def test_unflagged_episode_ends_of_a_mapping_become_timeouts():
    # two episodes of 3 steps, the first one's end without a flag: obs jump from 3 to 10
    obs = np.array([[0.0], [1.0], [2.0], [10.0], [11.0], [12.0]], dtype=np.float64)
    mapping = {
        "observations": obs,
        "next_observations": np.array([[1.0], [2.0], [3.0], [11.0], [12.0], [13.0]], dtype=np.float32),
        "actions": np.zeros((6, 1), dtype=np.float32),
        "rewards": np.zeros(6, dtype=np.float32),
        "terminals": np.zeros(6, dtype=bool),
        "timeouts": np.array([0, 0, 0, 0, 0, 1], dtype=bool),
    }
    with pytest.warns(UserWarning, match=r"1 transitions \(the first at index 2\) .*taken as episode ends"):
        data = load_dataset(mapping, action_space=spaces.Box(-1, 1, (1,)))
    np.testing.assert_array_equal(data.truncations, [0, 0, 1, 0, 0, 1])
    np.testing.assert_array_equal(data.next_indices, [1, 2, -1, 4, 5, -1])
    mapping["timeouts"][2] = True  # flagged: no warning
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        load_dataset(mapping, action_space=spaces.Box(-1, 1, (1,)))


@pytest.mark.parametrize(
    "refs, message",
    [
        ((5.0, 5.0), "has ref_min_score = ref_max_score = 5.0: no normalized score"),
        (("n/a", 10.0), "The dataset mapping has ref_min_score='n/a', not a finite number"),
        ((0.0, float("nan")), "has ref_max_score=nan, not a finite number"),
    ],
)
def test_unusable_reference_scores_are_refused_when_the_dataset_is_read(refs, message):
    mapping = {**_mapping(), "ref_min_score": refs[0], "ref_max_score": refs[1]}
    with pytest.raises(DatasetError, match=message):
        load_dataset(mapping, action_space=BOX2)


def test_only_one_reference_score_says_which_is_missing():
    with pytest.raises(DatasetError, match="has no ref_max_score for a normalized score"):
        DatasetInfo(dataset_id="x/y-v0", ref_min_score=1.0).normalized_score(5.0)


def test_a_path_or_a_typo_gets_its_own_message(tiny_dataset_id, minari_root, tmp_path):
    for path in (tmp_path, tmp_path / "main_data.hdf5"):
        with pytest.raises(FileNotFoundError, match="is not a Minari dataset folder: give the folder"):
            load_dataset(str(path))
    # an HDF5 file of its own (D4RL's) is pointed to the D4RL-style dict, a Minari data file opens
    d4rl_file = tmp_path / "hopper_medium-v2.hdf5"
    d4rl_file.write_bytes(b"")
    with pytest.raises(DatasetError, match="is an HDF5 file, not a Minari dataset folder. A D4RL file"):
        load_dataset(str(d4rl_file))
    data_file = dataset_path(tiny_dataset_id) / "data" / "main_data.hdf5"
    assert len(load_dataset(data_file)) == len(load_dataset(tiny_dataset_id))
    assert dataset_env_id(data_file) == "Hopper-v5"  # so RCQL(policy, None, dataset=data_file) has its env
    typo = tiny_dataset_id[:-4] + "X" + tiny_dataset_id[-3:]  # one letter off
    with pytest.raises(FileNotFoundError, match=f"Did you mean '{tiny_dataset_id}'"):
        load_dataset(typo)


def test_datasets_in_a_linked_folder_are_listed(tiny_dataset_id, minari_root, tmp_path):
    from rcql_sb3.data.minari_io import local_dataset_ids

    root = tmp_path / "root"
    root.mkdir()
    (root / "linked").symlink_to(minari_root, target_is_directory=True)  # a folder of datasets, linked
    (root / "linked" / "loop").symlink_to(minari_root, target_is_directory=True)  # and a link back
    try:
        assert f"linked/{tiny_dataset_id}" in local_dataset_ids(root)
        assert not any(i.startswith("linked/loop") for i in local_dataset_ids(root))
        assert tiny_dataset_id in local_dataset_ids(minari_root)
    finally:
        (root / "linked" / "loop").unlink()


def test_a_dataset_without_env_spec_asks_for_the_env(minari_root, tiny_episodes):
    from minari.data_collector import EpisodeBuffer

    ep = tiny_episodes[0]
    fields = ("observations", "actions", "rewards", "terminations", "truncations")
    buffer = EpisodeBuffer(**{k: ep[k] for k in fields}, infos={})
    env = gym.make("Hopper-v5")
    spaces_of = dict(observation_space=env.observation_space, action_space=env.action_space)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        minari.create_dataset_from_buffers("rcqltest/hopper/nospec-v0", [buffer], env=None, **spaces_of)
    with pytest.raises(DatasetError, match="does not name the env it was collected in .*--env ENV_ID"):
        recover_env("rcqltest/hopper/nospec-v0")


def test_infinite_action_bounds_are_rejected():
    with pytest.raises(DatasetError, match="infinite bounds"):
        load_dataset(_mapping(), action_space=spaces.Box(-np.inf, np.inf, (2,)))


def test_mapping_needs_an_action_space():
    with pytest.raises(DatasetError, match="action space.*action_space=env.action_space"):
        load_dataset(_mapping())


def test_mapping_with_conflicting_terminal_keys_is_rejected():
    mapping = _mapping()
    mapping["terminations"] = ~mapping["terminals"]
    with pytest.raises(DatasetError, match="both 'terminals' and 'terminations'"):
        load_dataset(mapping, action_space=BOX2)


def test_missing_key_is_named():
    mapping = _mapping()
    del mapping["rewards"]
    with pytest.raises(DatasetError, match="no 'rewards' array"):
        load_dataset(mapping, action_space=BOX2)
    mapping = _mapping()
    del mapping["timeouts"], mapping["next_observations"]
    with pytest.raises(DatasetError, match="neither 'timeouts' .* nor 'next_observations'"):
        load_dataset(mapping, action_space=BOX2)


def test_a_qlearning_dataset_mapping_without_timeouts_loads(tiny_dataset_id, tiny_d4rl_mapping):
    """d4rl.qlearning_dataset gives next_observations and terminals, no timeouts: its episode ends are
    found where the next observation is not the next transition's observation (was: refused)."""
    minari_form = load_dataset(tiny_dataset_id)
    mapping = {k: v for k, v in tiny_d4rl_mapping.items() if k != "timeouts"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "taken as episode ends": the ends it found
        data = load_dataset(mapping)
    np.testing.assert_array_equal(data.next_indices, minari_form.next_indices)
    np.testing.assert_array_equal(data.terminations, minari_form.terminations)
    # every time-limit end but the very last (nothing follows it to tell) is found
    np.testing.assert_array_equal(data.truncations[:-1], minari_form.truncations[:-1])


@pytest.mark.parametrize("bad", [0.3, np.nan, 2])
def test_episode_end_flags_other_than_0_or_1_are_refused(bad):
    """A cast to bool made any such value an episode end, silently (0.3: every step terminal)."""
    mapping = _mapping()
    mapping["terminals"] = mapping["terminals"].astype(np.float32)
    load_dataset(mapping, action_space=BOX2)  # float 0/1 flags are flags
    mapping["terminals"][4] = bad
    with pytest.raises(
        DatasetError, match=r"'terminals' must hold 0/1 .* 1 values are neither .* at index 4"
    ):
        load_dataset(mapping, action_space=BOX2)
    mapping = _mapping()
    mapping["timeouts"] = np.full(len(mapping["timeouts"]), 0.5)
    with pytest.raises(DatasetError, match="'timeouts' must hold 0/1"):
        load_dataset(mapping, action_space=BOX2)


def test_out_of_bounds_actions_are_clipped_with_a_warning():
    mapping = _mapping()
    mapping["actions"][3] = [1.5, -0.2]
    mapping["actions"][4] = [0.0, -3.0]
    with pytest.warns(UserWarning, match="2 action values .*clipped"):
        data = load_dataset(mapping, action_space=BOX2)
    np.testing.assert_allclose(data.actions[3], [1.0, -0.2], rtol=1e-6)
    np.testing.assert_array_equal(data.actions[4], [0.0, -1.0])
    assert mapping["actions"][3, 0] == 1.5  # the caller's array is not modified


def test_float_rounding_outside_bounds_is_clipped_silently():
    mapping = _mapping()
    mapping["actions"][3, 0] = np.nextafter(np.float32(1.0), np.float32(2.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        data = load_dataset(mapping, action_space=BOX2)
    assert data.actions.max() <= 1.0


def test_recover_env(tiny_dataset_id):
    data = load_dataset(tiny_dataset_id)
    for source in (tiny_dataset_id, data, minari.load_dataset(tiny_dataset_id), "Hopper-v5"):
        env = recover_env(source)
        assert env.spec.id == "Hopper-v5"
        env.close()
    with pytest.raises(DatasetError, match="env_id is None"):
        recover_env(load_dataset(_mapping(), action_space=BOX2))


def test_write_minari_dataset_metadata_and_errors(minari_root, tiny_episodes):
    ds = write_minari_dataset(
        "rcqltest/hopper/written-v0", tiny_episodes[:2], "Hopper-v5", ref_min_score=-1.5, ref_max_score=10.0
    )
    # Same keys as the shared benchmark datasets: ds.storage.metadata['ref_min_score'].
    assert ds.storage.metadata["ref_min_score"] == -1.5 and ds.storage.metadata["ref_max_score"] == 10.0
    assert minari.load_dataset("rcqltest/hopper/written-v0").total_episodes == 2
    with pytest.raises(FileExistsError, match="already exists"):
        write_minari_dataset("rcqltest/hopper/written-v0", tiny_episodes[:1], "Hopper-v5")
    bad = dict(tiny_episodes[0])
    bad["actions"] = bad["actions"][:-1]
    with pytest.raises(DatasetError, match="Episode 1: expected observations"):
        write_minari_dataset("rcqltest/hopper/bad-v0", [tiny_episodes[1], bad], "Hopper-v5")
    assert not (minari_root / "rcqltest" / "hopper" / "bad-v0").exists()


def test_write_to_explicit_root_leaves_env_alone(tmp_path, tiny_episodes, minari_root):
    before = os.environ.get("MINARI_DATASETS_PATH")
    ds = write_minari_dataset("x/hopper/elsewhere-v0", tiny_episodes[:1], "Hopper-v5", data_path=tmp_path)
    assert os.environ.get("MINARI_DATASETS_PATH") == before
    assert (tmp_path / "x" / "hopper" / "elsewhere-v0" / "data").exists()
    assert len(load_dataset(ds)) == len(tiny_episodes[0]["rewards"])


def test_shared_benchmark_dataset_loads(monkeypatch):
    root = shared_minari_root()
    if root is None:
        pytest.skip("shared Minari datasets not found (../shared/minari or $RCQL_SB3_SHARED)")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    data = load_dataset("bench/hopper/medium-v0")
    assert len(data) == 100_000
    assert data.env_id == "Hopper-v5"
    assert data.ref_min_score == pytest.approx(-20.272305) and data.ref_max_score == pytest.approx(3234.3)
    # Episodes end by termination or by the 1000-step limit; both kinds occur in this tier.
    assert data.terminations.any() and data.truncations.any()
    assert data.num_episodes == minari.load_dataset("bench/hopper/medium-v0").total_episodes


def test_the_readme_reads_a_d4rl_hdf5_file(tmp_path, monkeypatch):
    import re

    import h5py

    # a file in D4RL's layout: the top-level arrays, and the infos/ and metadata/ groups beside them
    n, rng = 300, np.random.default_rng(0)
    states = rng.normal(size=(n + 3, 11)).astype(np.float32)
    ends = np.arange(n) % 100 == 99
    with h5py.File(tmp_path / "hopper_medium-v2.hdf5", "w") as f:
        f["observations"] = states[:n]
        f["next_observations"] = states[1 : n + 1]
        f["actions"] = rng.uniform(-1, 1, size=(n, 3)).astype(np.float32)
        f["rewards"] = np.ones(n, dtype=np.float32)
        f["terminals"] = np.zeros(n, dtype=bool)
        f["timeouts"] = ends
        f["infos/qpos"] = np.zeros((n, 6))
        f["metadata/algorithm"] = "SAC"
    readme = (REPO_ROOT / "README.md").read_text()
    snippet = re.search(r"### D4RL's own files.*?```python\n(.*?)```", readme, re.S).group(1)
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # no unflagged episode ends, nothing clipped
        exec(compile(snippet, "README.md", "exec"), scope)
    model = scope["model"]
    assert model.dataset_info.dataset_id == "d4rl/hopper-medium-v2"
    assert (model.dataset_info.ref_min_score, model.dataset_info.ref_max_score) == (-20.272305, 3234.3)
    assert model.replay_buffer.size() == n and model.dataset_info.n_episodes == 3
    np.testing.assert_array_equal(model.replay_buffer.timeouts[:, 0], ends)
