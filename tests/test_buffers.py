"""Tests of rcql_sb3.buffers.StaticReplayBuffer."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples

from rcql_sb3 import buffers as buffers_module
from rcql_sb3.buffers import RCQLReplayBufferSamples, StaticReplayBuffer
from rcql_sb3.data import DatasetError, load_dataset


@pytest.fixture(scope="module")
def tiny_buffer(tiny_dataset_id):
    return StaticReplayBuffer.from_dataset(tiny_dataset_id, cluster_size=8)


def _mapping(n=400, obs_dim=5, act_dim=2, seed=0, episode_len=50):
    rng = np.random.default_rng(seed)
    timeouts = np.zeros(n, dtype=bool)
    timeouts[episode_len - 1 :: episode_len] = True
    terms = np.zeros(n, dtype=bool)
    terms[episode_len // 2] = True  # first episode ends early, by termination
    timeouts[episode_len // 2] = False
    # one chain of states: each transition starts where the one before it ended
    states = rng.normal(size=(n + 1, obs_dim)).astype(np.float32) * np.arange(1, obs_dim + 1)
    return {
        "observations": states[:-1],
        "actions": rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "terminals": terms,
        "timeouts": timeouts,
        "next_observations": states[1:].copy(),
    }


def test_is_an_sb3_replay_buffer_of_the_whole_dataset(tiny_buffer, tiny_dataset_id):
    data = load_dataset(tiny_dataset_id)
    assert isinstance(tiny_buffer, ReplayBuffer)
    assert tiny_buffer.size() == len(data) == tiny_buffer.buffer_size
    assert tiny_buffer.observations.shape == (len(data), 1, 11)
    assert tiny_buffer.actions.shape == (len(data), 1, 3)
    assert tiny_buffer.rewards.shape == (len(data), 1) and tiny_buffer.dones.shape == (len(data), 1)
    assert tiny_buffer.observations.dtype == np.float32
    info = tiny_buffer.dataset_info
    assert info.env_id == "Hopper-v5" and info.dataset_id == tiny_dataset_id
    assert info.ref_min_score == pytest.approx(-20.272305) and info.n_transitions == len(data)


def test_static_buffer_refuses_add_and_reset(tiny_buffer):
    with pytest.raises(RuntimeError, match="cannot be added"):
        tiny_buffer.add(None, None, None, None, None, [])
    with pytest.raises(RuntimeError, match="cannot be added"):
        tiny_buffer.extend([], [], [], [], [], [])
    with pytest.raises(RuntimeError, match="cannot be reset"):
        tiny_buffer.reset()
    with pytest.raises(TypeError, match="from_dataset"):
        StaticReplayBuffer(1000, spaces.Box(-1, 1, (3,)), spaces.Box(-1, 1, (1,)))


def test_actions_are_scaled_from_the_bounds():
    mapping = _mapping(act_dim=2)
    low, high = np.array([0.0, -1.0], np.float32), np.array([2.0, 3.0], np.float32)
    mapping["actions"] = (mapping["actions"] + 1) / 2 * (high - low) + low  # raw actions in [low, high]
    buf = StaticReplayBuffer.from_dataset(mapping, action_space=spaces.Box(low, high), cluster_size=None)
    expected = 2 * (mapping["actions"] - low) / (high - low) - 1
    np.testing.assert_allclose(buf.actions[:, 0], expected, atol=1e-6)
    assert buf.actions.min() >= -1 and buf.actions.max() <= 1


def test_done_only_for_terminations_truncations_bootstrap():
    mapping = _mapping()
    buf = StaticReplayBuffer.from_dataset(mapping, action_space=spaces.Box(-1, 1, (2,)), cluster_size=None)
    np.testing.assert_array_equal(buf.dones[:, 0], mapping["terminals"].astype(np.float32))
    np.testing.assert_array_equal(buf.timeouts[:, 0], mapping["timeouts"])
    trunc = np.flatnonzero(mapping["timeouts"])
    term = np.flatnonzero(mapping["terminals"])
    batch = buf.get_samples(th.as_tensor(np.r_[trunc, term]))
    assert batch.dones[: len(trunc)].sum() == 0  # time-limit ends bootstrap
    assert (batch.dones[len(trunc) :] == 1).all()
    # Neither kind of episode end has a next action.
    assert (batch.next_action_mask == 0).all() and (batch.next_actions == 0).all()


def test_truncated_minari_dataset_bootstraps(tiny_truncated_dataset_id):
    buf = StaticReplayBuffer.from_dataset(tiny_truncated_dataset_id, cluster_size=None)
    data = load_dataset(tiny_truncated_dataset_id)
    assert data.truncations.any()
    np.testing.assert_array_equal(buf.dones[:, 0], data.terminations)
    assert buf.dones[data.truncations].sum() == 0


def test_normalisation_statistics():
    mapping = _mapping()
    mapping["observations"][:, 2] = 7.0  # a constant dimension: std must be floored
    mapping["next_observations"][:, 2] = 7.0
    buf = StaticReplayBuffer.from_dataset(mapping, action_space=spaces.Box(-1, 1, (2,)), cluster_size=None)
    obs = mapping["observations"].astype(np.float64)
    np.testing.assert_allclose(buf.obs_mean, obs.mean(axis=0), rtol=1e-5, atol=1e-6)
    expected_std = obs.std(axis=0)
    expected_std[2] = 1e-3
    np.testing.assert_allclose(buf.obs_std, expected_std, rtol=1e-5)
    assert buf.obs_mean.dtype == np.float32 and buf.obs_std.dtype == np.float32


def test_sample_is_sb3_compatible_and_reproducible(tiny_buffer):
    th.manual_seed(0)
    a = tiny_buffer.sample(32)
    th.manual_seed(0)
    b = tiny_buffer.sample(32)
    assert isinstance(a, RCQLReplayBufferSamples)
    assert RCQLReplayBufferSamples._fields[:6] == ReplayBufferSamples._fields
    obs, actions, next_obs, dones, rewards, discounts = a[:6]
    assert obs.shape == (32, 11) and actions.shape == (32, 3) and next_obs.shape == (32, 11)
    assert dones.shape == (32, 1) and rewards.shape == (32, 1) and discounts is None
    assert a.weights.shape == (32, 1) and (a.weights == 1).all()
    assert a.indices.dtype == th.int64 and a.next_actions.shape == (32, 3)
    assert th.equal(a.indices, b.indices) and th.equal(a.observations, b.observations)
    idx = a.indices.numpy()
    np.testing.assert_array_equal(obs.numpy(), tiny_buffer.observations[idx, 0])
    np.testing.assert_array_equal(rewards.numpy(), tiny_buffer.rewards[idx])
    th.manual_seed(1)
    assert not th.equal(tiny_buffer.sample(32).indices, a.indices)


def test_next_actions_follow_the_episode(tiny_buffer):
    idx = th.arange(tiny_buffer.size())
    batch = tiny_buffer.get_samples(idx)
    nxt = tiny_buffer.next_indices
    has = nxt >= 0
    np.testing.assert_array_equal(batch.next_action_mask[:, 0].numpy(), has.astype(np.float32))
    np.testing.assert_array_equal(batch.next_actions[has].numpy(), tiny_buffer.actions[nxt[has], 0])
    # Within an episode, s' of one transition is s of the next.
    np.testing.assert_array_equal(batch.next_observations[has].numpy(), tiny_buffer.observations[nxt[has], 0])


def test_iter_batches_covers_the_dataset_in_order(tiny_buffer):
    seen = []
    for sl, obs, actions in tiny_buffer.iter_batches(batch_size=37):
        assert obs.shape[0] == actions.shape[0] == sl.stop - sl.start
        np.testing.assert_array_equal(obs.numpy(), tiny_buffer.observations[sl, 0])
        seen.extend(range(sl.start, sl.stop))
    assert seen == list(range(tiny_buffer.size()))


def _reference_weights(q, cluster_ids, tau):
    w = np.empty_like(q, dtype=np.float64)
    for c in np.unique(cluster_ids):
        m = cluster_ids == c
        e = np.exp(q[m] / tau)
        w[m] = e / e.mean()
    return w


def test_weights_match_the_formula_and_average_one_per_cluster():
    mapping = _mapping(n=600)
    buf = StaticReplayBuffer.from_dataset(mapping, action_space=spaces.Box(-1, 1, (2,)), cluster_size=10)
    assert buf.num_clusters < buf.size()  # real clusters, not singletons
    q = np.random.default_rng(1).normal(scale=3.0, size=buf.size())
    buf.set_stored_q(q, temperature=2.0, clip=None)
    np.testing.assert_allclose(buf.weights, _reference_weights(q, buf.cluster_ids, 2.0), rtol=1e-5)
    means = np.bincount(buf.cluster_ids, weights=buf.weights) / np.bincount(buf.cluster_ids)
    np.testing.assert_allclose(means, 1.0, rtol=1e-5)
    assert buf.has_stored_q and buf.weights.std() > 0.1
    np.testing.assert_allclose(buf.stored_q, q, rtol=1e-6)
    batch = buf.get_samples(th.arange(5))
    np.testing.assert_allclose(batch.weights[:, 0].numpy(), buf.weights[:5])


def test_weights_are_stable_for_large_q_over_tau():
    mapping = _mapping(n=600)
    buf = StaticReplayBuffer.from_dataset(mapping, action_space=spaces.Box(-1, 1, (2,)), cluster_size=10)
    q = np.random.default_rng(2).normal(scale=1e4, size=buf.size()) + 1e6
    buf.set_stored_q(q, temperature=1e-2, clip=None)  # q / tau ~ 1e8: naive exp overflows
    assert np.isfinite(buf.weights).all()
    means = np.bincount(buf.cluster_ids, weights=buf.weights) / np.bincount(buf.cluster_ids)
    np.testing.assert_allclose(means, 1.0, rtol=1e-5)
    # The best sample of each cluster takes all the weight: w = cluster size.
    best = np.zeros(buf.num_clusters, dtype=np.int64)
    order = np.lexsort((q, buf.cluster_ids))
    last = np.r_[buf.cluster_ids[order][1:] != buf.cluster_ids[order][:-1], True]
    best[buf.cluster_ids[order][last]] = order[last]
    np.testing.assert_allclose(buf.weights[best], np.bincount(buf.cluster_ids), rtol=1e-5)


def test_weights_clip_and_argument_checks(tiny_dataset_id):
    tiny_buffer = StaticReplayBuffer.from_dataset(tiny_dataset_id, cluster_size=8)
    q = np.linspace(-50, 50, tiny_buffer.size())
    tiny_buffer.set_stored_q(q, temperature=1.0, clip=2.5)
    assert tiny_buffer.weights.max() <= 2.5 and tiny_buffer.weights.max() == pytest.approx(2.5)
    assert tiny_buffer.weight_clip == 2.5
    tiny_buffer.set_stored_q(th.as_tensor(q), temperature=1.0, clip=None)
    assert tiny_buffer.weights.max() > 2.5
    with pytest.raises(ValueError, match="one per transition"):
        tiny_buffer.set_stored_q(q[:-1], 1.0, None)
    with pytest.raises(ValueError, match="NaN or inf"):
        tiny_buffer.set_stored_q(np.full(tiny_buffer.size(), np.nan), 1.0, None)
    with pytest.raises(ValueError, match="temperature"):
        tiny_buffer.set_stored_q(q, 0.0, None)
    for clip in (0.0, 0.5):  # below 1, the average sample of a cluster would be cut too
        with pytest.raises(ValueError, match="clip must be a number >= 1"):
            tiny_buffer.set_stored_q(q, 1.0, clip)
    tiny_buffer.set_stored_q(q, 1.0, 1.0)  # the smallest clip: only down-weighting
    assert tiny_buffer.weights.max() == 1.0 and tiny_buffer.weights.min() < 1.0


def test_no_clustering_keeps_weights_at_one():
    buf = StaticReplayBuffer.from_dataset(_mapping(), action_space=spaces.Box(-1, 1, (2,)), cluster_size=None)
    buf.set_stored_q(np.random.default_rng(0).normal(size=buf.size()) * 10, 1.0, None)
    np.testing.assert_allclose(buf.weights, 1.0)


def test_mapping_and_minari_give_the_same_buffer(tiny_dataset_id, tiny_d4rl_mapping, tiny_buffer):
    other = StaticReplayBuffer.from_dataset(tiny_d4rl_mapping, cluster_size=8)
    for name in (
        "observations",
        "next_observations",
        "actions",
        "rewards",
        "dones",
        "timeouts",
        "next_indices",
    ):
        np.testing.assert_array_equal(getattr(other, name), getattr(tiny_buffer, name), err_msg=name)
    np.testing.assert_array_equal(other.cluster_ids, tiny_buffer.cluster_ids)
    np.testing.assert_array_equal(other.obs_mean, tiny_buffer.obs_mean)
    np.testing.assert_array_equal(other.obs_std, tiny_buffer.obs_std)
    assert other.dataset_info.env_id == tiny_buffer.dataset_info.env_id


def test_bad_input_fails_before_anything_is_built(monkeypatch):
    def boom(*args, **kwargs):
        raise AssertionError("clustering started on invalid data")

    monkeypatch.setattr(buffers_module, "cluster_states", boom)
    mapping = _mapping()
    mapping["rewards"][3] = np.nan
    with pytest.raises(DatasetError, match="rewards contain NaN"):
        StaticReplayBuffer.from_dataset(mapping, action_space=spaces.Box(-1, 1, (2,)))
    with pytest.raises(DatasetError, match="shape"):
        StaticReplayBuffer.from_dataset(
            _mapping(), observation_space=spaces.Box(-1, 1, (4,)), action_space=spaces.Box(-1, 1, (2,))
        )


def test_sb3_style_construction(tiny_dataset_id, tiny_buffer):
    # What an SB3 off-policy algorithm does with replay_buffer_class / replay_buffer_kwargs.
    buf = StaticReplayBuffer(
        1_000_000,
        tiny_buffer.observation_space,
        tiny_buffer.action_space,
        device="cpu",
        n_envs=1,
        optimize_memory_usage=False,
        dataset=tiny_dataset_id,
        cluster_size=8,
    )
    assert buf.size() == tiny_buffer.size()
    with pytest.raises(ValueError, match="n_envs"):
        StaticReplayBuffer(10, None, None, n_envs=2, dataset=tiny_dataset_id)


def test_pickle_roundtrip_and_shared_memory(tiny_dataset_id):
    buf = StaticReplayBuffer.from_dataset(tiny_dataset_id, cluster_size=8, device="cpu")
    # On CPU the tensors are the numpy arrays: data stored once.
    assert buf._obs_t.data_ptr() == buf.observations.__array_interface__["data"][0]
    assert buf.weights_tensor.data_ptr() == buf.weights.__array_interface__["data"][0]
    buf.set_stored_q(np.arange(buf.size(), dtype=np.float64), 5.0, 3.0)
    payload = pickle.dumps(buf)
    assert len(payload) < 2 * buf.nbytes
    clone = pickle.loads(payload)
    np.testing.assert_array_equal(clone.weights, buf.weights)
    assert clone.has_stored_q and clone.weight_temperature == 5.0
    th.manual_seed(3)
    a = clone.sample(16)
    th.manual_seed(3)
    b = buf.sample(16)
    assert th.equal(a.observations, b.observations) and th.equal(a.weights, b.weights)
    clone.set_stored_q(np.zeros(clone.size()), 1.0, None)
    assert (clone.sample(4).weights == 1).all()
    clone.device = "cpu"  # SB3's load_replay_buffer assigns the device
    assert clone.sample(2).observations.device.type == "cpu"


def test_memory_is_within_twice_the_raw_size():
    n, obs_dim, act_dim = 20_000, 17, 6
    rng = np.random.default_rng(0)
    states = rng.normal(size=(n + 1, obs_dim)).astype(np.float32)
    mapping = {
        "observations": states[:-1],
        "actions": rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "terminals": np.zeros(n, dtype=bool),
        "timeouts": (np.arange(n) % 1000) == 999,
        "next_observations": states[1:].copy(),
    }
    buf = StaticReplayBuffer.from_dataset(
        mapping, action_space=spaces.Box(-1, 1, (act_dim,)), cluster_size=None
    )
    raw = n * 4 * (2 * obs_dim + act_dim + 1 + 1)
    assert buf.nbytes <= 2 * raw
    # The observations are the caller's float32 array, not a copy.
    assert np.shares_memory(buf.observations, mapping["observations"])
