"""Tests of rcql_sb3.clustering: cluster cap, partition, blob separation, cache."""

from __future__ import annotations

import numpy as np
import pytest

from rcql_sb3 import clustering
from rcql_sb3.clustering import cluster_states, default_cache_dir


def _check_partition(labels: np.ndarray, n: int, cap: int) -> np.ndarray:
    assert labels.shape == (n,) and labels.dtype == np.int64
    sizes = np.bincount(labels)
    # Contiguous ids 0..K-1, every one used, every point in exactly one cluster.
    assert labels.min() == 0 and (sizes > 0).all()
    assert sizes.sum() == n
    assert sizes.max() <= cap
    return sizes


@pytest.mark.parametrize("method", ["faiss-exact", "faiss-ivf", "sklearn"])
def test_cap_holds_and_every_state_is_clustered(method, tmp_path):
    rng = np.random.default_rng(0)
    states = rng.normal(size=(3000, 6)).astype(np.float32)
    labels = cluster_states(states, cluster_size=12, cache_dir=tmp_path, method=method)
    sizes = _check_partition(labels, 3000, 12)
    # The cap binds: the greedy pass fills clusters, it does not only make tiny ones.
    assert sizes.max() == 12
    assert sizes.mean() > 3


def test_duplicate_states_fill_clusters_to_the_cap(tmp_path):
    # All distances are 0 (so is the filter's threshold): duplicates must still group, 50 at a time.
    states = np.ones((120, 4), dtype=np.float32)
    sizes = _check_partition(cluster_states(states, cluster_size=50, cache_dir=tmp_path), 120, 50)
    assert sorted(sizes.tolist()) == [20, 50, 50]


def _blobs(sizes, dim=5, spread=0.1, gap=10.0, seed=0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(len(sizes), dim))
    centres *= gap / np.linalg.norm(centres[:, None] - centres[None], axis=-1).max()
    # Push centres at least `gap` apart along a fresh axis each.
    offsets = np.zeros((len(sizes), dim))
    offsets[np.arange(len(sizes)), np.arange(len(sizes)) % dim] = gap * (1 + np.arange(len(sizes)))
    pts = [
        c + o + rng.normal(scale=spread, size=(m, dim))
        for c, o, m in zip(centres, offsets, sizes, strict=True)
    ]
    blob = np.repeat(np.arange(len(sizes)), sizes)
    return np.concatenate(pts).astype(np.float32), blob


def _mixed_clusters(labels, blob):
    return sum(len(np.unique(blob[labels == c])) > 1 for c in np.unique(labels))


def test_planted_blobs_never_mix(tmp_path):
    # Blobs smaller than cluster_size: every neighbour list reaches into the other blob, so only
    # the average-distance filter keeps them apart.
    states, blob = _blobs([30, 30])
    labels = cluster_states(states, cluster_size=50, cache_dir=tmp_path)
    _check_partition(labels, 60, 50)
    assert _mixed_clusters(labels, blob) == 0
    # ...and it is the filter that does it: without it, blobs do mix.
    loose = cluster_states(states, cluster_size=50, cache_dir=tmp_path, filter_scale=100.0)
    assert _mixed_clusters(loose, blob) > 0


def test_many_planted_blobs_never_mix(tmp_path):
    states, blob = _blobs([40, 25, 60, 33, 120], dim=8)
    labels = cluster_states(states, cluster_size=50, cache_dir=tmp_path)
    _check_partition(labels, len(states), 50)
    assert _mixed_clusters(labels, blob) == 0


def test_orphans_are_attached(tmp_path):
    rng = np.random.default_rng(2)
    states = rng.uniform(size=(4000, 3)).astype(np.float32)
    sizes = _check_partition(cluster_states(states, cluster_size=20, cache_dir=tmp_path), 4000, 20)
    # The greedy pass alone leaves single-state clusters; the attachment pass folds them in.
    assert (sizes == 1).sum() <= 0.005 * 4000


def test_small_inputs(tmp_path):
    one = cluster_states(np.zeros((1, 3)), cache_dir=tmp_path)
    assert one.tolist() == [0]
    few = cluster_states(np.arange(8, dtype=np.float32).reshape(4, 2), cluster_size=50, cache_dir=tmp_path)
    _check_partition(few, 4, 50)
    alone = cluster_states(np.random.default_rng(0).normal(size=(30, 2)), cluster_size=1, cache_dir=tmp_path)
    assert np.array_equal(np.sort(alone), np.arange(30))


def test_deterministic_without_cache(tmp_path):
    states = np.random.default_rng(3).normal(size=(2000, 5)).astype(np.float32)
    a = cluster_states(states, cluster_size=10, use_cache=False)
    b = cluster_states(states, cluster_size=10, use_cache=False)
    assert np.array_equal(a, b)
    assert not any(tmp_path.iterdir())


def test_cache_is_hit_on_second_call(tmp_path, monkeypatch):
    states = np.random.default_rng(4).normal(size=(1500, 4)).astype(np.float32)
    first = cluster_states(states, cluster_size=16, cache_dir=tmp_path)
    files = list(tmp_path.iterdir())
    assert len(files) == 1 and files[0].suffix == ".npy"  # no temporary files left behind

    def no_search(*args, **kwargs):
        raise AssertionError("neighbour search ran although the result is cached")

    monkeypatch.setattr(clustering, "knn_search", no_search)
    second = cluster_states(states.copy(), cluster_size=16, cache_dir=tmp_path)
    assert np.array_equal(first, second)
    # Other states or other parameters are a cache miss.
    with pytest.raises(AssertionError, match="neighbour search ran"):
        cluster_states(states, cluster_size=17, cache_dir=tmp_path)
    changed = states.copy()
    changed[0, 0] += 1e-3
    with pytest.raises(AssertionError, match="neighbour search ran"):
        cluster_states(changed, cluster_size=16, cache_dir=tmp_path)


def test_corrupt_cache_file_is_recomputed(tmp_path):
    states = np.random.default_rng(5).normal(size=(500, 3)).astype(np.float32)
    first = cluster_states(states, cluster_size=10, cache_dir=tmp_path)
    (path,) = tmp_path.iterdir()
    path.write_bytes(b"not a numpy file")
    with pytest.warns(UserWarning, match="unreadable cluster cache"):
        again = cluster_states(states, cluster_size=10, cache_dir=tmp_path)
    assert np.array_equal(first, again)


def test_default_cache_dir_follows_env(monkeypatch, tmp_path):
    monkeypatch.setenv("RCQL_SB3_CACHE_DIR", str(tmp_path))
    assert default_cache_dir() == tmp_path / "clusters"
    states = np.random.default_rng(6).normal(size=(200, 3)).astype(np.float32)
    cluster_states(states, cluster_size=10)
    assert len(list((tmp_path / "clusters").iterdir())) == 1
    monkeypatch.delenv("RCQL_SB3_CACHE_DIR")
    assert str(default_cache_dir()).endswith(".cache/rcql_sb3/clusters")


@pytest.mark.parametrize(
    "states,kwargs,fragment",
    [
        (np.zeros(10), {}, "2-D array"),
        (np.zeros((0, 3)), {}, "empty"),
        (np.array([[0.0, np.nan], [1.0, 1.0]]), {}, "NaN or inf"),
        (np.zeros((10, 2)), {"cluster_size": 0}, "positive integer"),
        (np.zeros((10, 2)), {"filter_scale": -1.0}, "filter_scale"),
        (np.zeros((10, 2)), {"method": "annoy"}, "Unknown neighbour-search method"),
        (np.zeros((10, 2)), {"cluster_size": 10, "n_neighbors": 5}, "at least cluster_size"),
    ],
)
def test_bad_input_is_rejected(states, kwargs, fragment, tmp_path):
    with pytest.raises(ValueError, match=fragment):
        cluster_states(states, cache_dir=tmp_path, **kwargs)
