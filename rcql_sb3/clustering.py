"""State clusters for the optimality weights (SPEC "Clusters").

RCQL compares the stored Q value of a dataset sample with the stored Q values of the samples in
its *cluster*: a small group of dataset states that are close in (normalised) state space. The
thesis ("Practical Implementation Details") describes the grouping only as "nearest neighbours,
then a secondary filtering based on the average distance within each cluster, at most 50
members". This module implements the following exact reading of it.

Algorithm
---------
Input: ``states`` (N, d), already normalised by the caller (the buffer divides by the dataset's
per-dimension std), ``cluster_size`` = n (default 50), ``filter_scale`` = f (default 1.5),
``n_neighbors`` = m (default n).

1. **Neighbour search.** For every state s, find its m nearest states (Euclidean distance,
   s itself included) with faiss (see "Neighbour search" below for the index).
2. **Average-distance filter.** r(s) = mean distance from s to its n - 1 nearest other states
   (the average distance inside the candidate cluster of s). A neighbour j of s is
   *admissible* for the cluster of s only if d(s, j) <= f * r(s). This cuts the far tail of a
   neighbour list that runs across a gap into another region of the state space, so a cluster
   does not span two separated groups of states unless the near group is tiny: with n = 50, a
   group of m states at typical mutual distance a whose lists spill into a group at distance D
   is cut off when D > f (m - 1) a / (49 - f (50 - m)), e.g. D > 2.3 a for m = 30, f = 1.5
   (groups of m <= 17 can be joined at f = 1.5).
3. **Greedy seeding, densest first.** Visit the states in increasing order of r(s) (ties by
   index). A visited state that is not yet in a cluster becomes a *seed*: its cluster is the
   seed plus its admissible, still unassigned neighbours, nearest first, at most n members in
   all. Every state is visited, so every state ends up in exactly one cluster.
4. **Orphan attachment.** A seed that found no admissible free neighbour forms a cluster of
   one (an orphan; its weight would always be 1). Each orphan joins the cluster of its nearest
   admissible neighbour whose cluster is not an orphan and still has room (< n members);
   neighbours are tried nearest first, competing orphans are served in order of distance.
5. **Orphan regrouping.** Orphans still alone (e.g. many exact duplicates of one state, whose
   neighbour lists all name the same n states) are clustered again among themselves by steps
   1, 3 and 4, each keeping the threshold f * r(s) of its full-data neighbourhood, so orphans
   far apart stay apart; up to 3 rounds, stopping when a round groups nothing.
6. Cluster ids are renumbered contiguously 0..K-1 in order of creation.

Why f = 1.5: with f = 1 only the nearer ~40% of a 17-d neighbour list is admissible and the
cap never binds on real data (400k HalfCheetah states: max cluster 31, mean 5.5); with f = 1.5
nearly every neighbour inside a continuous region is admissible (mean 9.1, max 50; f = 2 and 3
give the same clusters) while lists that cross a gap are still cut. Clusters are smaller than
n on average because neighbour lists overlap: later seeds find part of their list taken.
``n_neighbors = 3 * n`` roughly doubles the mean size (18 on the same data) at about 1.5x the
search time and a looser fit.

Cost: the neighbour search dominates; the greedy pass is a Python loop over *seeds* (about
N / mean cluster size iterations, each a handful of numpy operations on one neighbour row);
the filter and the orphan passes are vectorised numpy over (N, m) arrays, in chunks. About 1 s
for 1M states.

Neighbour search
----------------
Measured with ``benchmarks/bench_data.py`` (results in ``benchmarks/results/data_load.json``) on
this project's 2-core CPU machine, shared with other jobs (1-minute load average 3-4 during
these runs), k = 50 neighbours of every point, 2 threads; recall@50 against exact brute force on
2000 sampled queries. "Synthetic" is 1M x 17 smooth trajectories (6-d latent oscillators mapped
to 17-d, plus noise); "HalfCheetah" is the 400k states of the four shared HalfCheetah tiers.

=============================================  ==============  ================
library / index                                1M synthetic    400k HalfCheetah
=============================================  ==============  ================
faiss IndexIVFFlat nlist=4 sqrt(N), nprobe=8   41.5 s, 0.956   15.3 s, 0.892
faiss IndexIVFFlat nlist=4 sqrt(N), nprobe=16  52.6 s, 0.994   20.2 s, 0.955
faiss IndexHNSWFlat M=32, efSearch=96          161.7 s, 1.000  81.6 s, 0.998
pynndescent NNDescent (numba JIT warm)         99.4 s, 1.000   67.9 s, 0.999
scikit-learn KDTree, exact (extrapolated)      ~366 s, 1.000   ~1003 s, 1.000
=============================================  ==============  ================

(On a quiet machine the IVF nprobe=8 search of 1M points takes about 18 s; pynndescent's first
call in a fresh environment also compiles for about 60 s; the KDTree times extrapolate a timed
2% of the queries.) Exact trees are far too slow in 17 dimensions and pynndescent / HNSW miss
the 60 s budget at 1M, so the index is **faiss IVF-Flat** (inverted lists over a k-means coarse
quantizer, exact float32 distances inside the probed lists, nprobe = 8), with exact brute force
(``faiss.IndexFlatL2``) below ``exact_below`` = 50k points. Approximate neighbours barely change
the clusters: on the 100k states of ``bench/halfcheetah/medium-v0``, exact vs IVF neighbours give
10934 vs 10849 clusters, mean size 9.15 vs 9.22, mean distance to the cluster centroid 0.2608 vs
0.2618 (+0.4%); the filter and the cap hold exactly either way. Without faiss installed the
search falls back to scikit-learn (exact, slow for large N). faiss-cpu must therefore be a
dependency of the package.

Caching
-------
The ids are cached on disk, keyed by a blake2b hash of the states' bytes, shape and dtype, the
parameters and the algorithm version, in ``cache_dir`` (default ``$RCQL_SB3_CACHE_DIR/clusters``,
``RCQL_SB3_CACHE_DIR`` defaulting to ``~/.cache/rcql_sb3``). Files are written to a temporary
name and renamed, so a crash never leaves a truncated cache file; an unreadable file is
recomputed.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

from rcql_sb3.stacklevel import user_stacklevel

__all__ = ["cluster_states", "default_cache_dir", "knn_search", "ALGORITHM_VERSION"]

# Bump when the algorithm changes, so stale cache files are not reused.
ALGORITHM_VERSION = 2

_CHUNK = 65536
_ORPHAN_ROUNDS = 3


def default_cache_dir() -> Path:
    """
    Directory of the cluster cache: ``$RCQL_SB3_CACHE_DIR/clusters``, where
    ``RCQL_SB3_CACHE_DIR`` defaults to ``~/.cache/rcql_sb3``.

    :return: the cache directory (not created)
    """
    base = os.environ.get("RCQL_SB3_CACHE_DIR")
    if not base:
        base = os.path.join(os.path.expanduser("~"), ".cache", "rcql_sb3")
    return Path(base) / "clusters"


def _faiss():
    try:
        import faiss
    except ImportError:
        return None
    return faiss


def knn_search(
    states: np.ndarray,
    k: int,
    method: str = "auto",
    nprobe: int = 8,
    exact_below: int = 50_000,
    n_threads: int | None = None,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """
    k nearest neighbours (Euclidean) of every state among all states, itself included.

    :param states: (N, d) float32 array
    :param k: number of neighbours per state (clipped to N)
    :param method: ``"auto"`` (faiss IVF above ``exact_below`` points, faiss exact below; scikit-learn
        when faiss is missing), ``"faiss-ivf"``, ``"faiss-exact"`` or ``"sklearn"`` (exact)
    :param nprobe: inverted lists probed per query by the IVF index
    :param exact_below: ``"auto"`` uses exact search for fewer points than this
    :param n_threads: threads for faiss / scikit-learn (None: library default)
    :param seed: seed of the IVF k-means training
    :return: ``(indices, distances)``, both (N, k): int32 indices (-1 where the index found fewer
        than k neighbours) and float32 distances (inf there), each row sorted by distance
    """
    x = np.ascontiguousarray(states, dtype=np.float32)
    n, d = x.shape
    k = min(k, n)
    method = resolve_method(method, n, exact_below)
    indices = np.empty((n, k), dtype=np.int32)
    distances = np.empty((n, k), dtype=np.float32)
    if method == "sklearn":
        from sklearn.neighbors import NearestNeighbors

        nn = NearestNeighbors(n_neighbors=k, n_jobs=n_threads).fit(x)
        for start in range(0, n, _CHUNK):
            dist, ind = nn.kneighbors(x[start : start + _CHUNK])
            indices[start : start + _CHUNK] = ind
            distances[start : start + _CHUNK] = dist
        return indices, distances

    faiss = _faiss()
    old_threads = faiss.omp_get_max_threads()
    if n_threads is not None:
        faiss.omp_set_num_threads(n_threads)
    try:
        if method == "faiss-exact":
            index = faiss.IndexFlatL2(d)
        else:
            nlist = max(1, min(int(4 * np.sqrt(n)), n // 39))
            quantizer = faiss.IndexFlatL2(d)
            index = faiss.IndexIVFFlat(quantizer, d, nlist)
            index.cp.seed = seed
            # 40 training points per list is plenty for the coarse quantizer and keeps training cheap.
            rng = np.random.default_rng(seed)
            train = x[np.sort(rng.choice(n, size=min(n, 40 * nlist), replace=False))]
            index.train(train)
            index.nprobe = min(nprobe, nlist)
        index.add(x)
        for start in range(0, n, _CHUNK):
            dist2, ind = index.search(x[start : start + _CHUNK], k)
            indices[start : start + _CHUNK] = ind
            np.sqrt(np.maximum(dist2, 0.0), out=distances[start : start + _CHUNK])
    finally:
        faiss.omp_set_num_threads(old_threads)
    distances[indices < 0] = np.inf
    return indices, distances


def resolve_method(method: str, n: int, exact_below: int = 50_000) -> str:
    """
    The neighbour-search method ``"auto"`` stands for, given the number of points.

    :param method: ``"auto"``, ``"faiss-ivf"``, ``"faiss-exact"`` or ``"sklearn"``
    :param n: number of points
    :param exact_below: ``"auto"`` uses exact search for fewer points than this
    :return: the concrete method
    """
    valid = ("auto", "faiss-ivf", "faiss-exact", "sklearn")
    if method not in valid:
        raise ValueError(f"Unknown neighbour-search method {method!r}; use one of {valid}.")
    if method == "auto":
        if _faiss() is None:
            if n > 200_000:
                warnings.warn(
                    f"faiss is not installed: clustering {n} states with scikit-learn's exact search "
                    "will take long. `pip install faiss-cpu` makes it fast.",
                    stacklevel=user_stacklevel(),
                )
            return "sklearn"
        return "faiss-exact" if n < exact_below else "faiss-ivf"
    if method.startswith("faiss") and _faiss() is None:
        raise ImportError(f"method={method!r} needs faiss: `pip install faiss-cpu`.")
    return method


def _mean_neighbour_distance(indices: np.ndarray, distances: np.ndarray, n_ref: int) -> np.ndarray:
    """r(s): mean distance from s to its ``n_ref - 1`` nearest other states, in chunks."""
    n = len(indices)
    mean_dist = np.empty(n, dtype=np.float64)
    for start in range(0, n, _CHUNK):
        ind = indices[start : start + _CHUNK, :n_ref]
        dist = distances[start : start + _CHUNK, :n_ref]
        rows = np.arange(start, start + len(ind))[:, None]
        # The search returns the point itself (distance 0) among its neighbours; it must not pull
        # the average down.
        other = (ind >= 0) & (ind != rows)
        count = other.sum(axis=1)
        total = np.where(other, dist, 0.0).sum(axis=1, dtype=np.float64)
        mean_dist[start : start + _CHUNK] = np.divide(total, count, out=np.zeros(len(ind)), where=count > 0)
    return mean_dist


def _admissible(indices: np.ndarray, distances: np.ndarray, threshold: np.ndarray) -> np.ndarray:
    """Neighbour j of s may join the cluster of s: j is another state and d(s, j) <= threshold(s)."""
    n, k = indices.shape
    admissible = np.empty((n, k), dtype=bool)
    for start in range(0, n, _CHUNK):
        ind = indices[start : start + _CHUNK]
        rows = np.arange(start, start + len(ind))[:, None]
        admissible[start : start + _CHUNK] = (
            (ind >= 0)
            & (ind != rows)
            & (distances[start : start + _CHUNK] <= threshold[start : start + _CHUNK, None])
        )
    return admissible


def _cluster_once(
    indices: np.ndarray,
    distances: np.ndarray,
    threshold: np.ndarray,
    order_key: np.ndarray,
    cluster_size: int,
) -> np.ndarray:
    admissible = _admissible(indices, distances, threshold)
    labels = _greedy_clusters(indices, admissible, order_key, cluster_size)
    return _attach_orphans(labels, indices, distances, admissible, cluster_size)


def _greedy_clusters(
    indices: np.ndarray, admissible: np.ndarray, mean_dist: np.ndarray, cluster_size: int
) -> np.ndarray:
    n = len(indices)
    labels = np.full(n, -1, dtype=np.int64)
    assigned = np.zeros(n, dtype=np.uint8)
    # memoryview reads of single elements are ~10x cheaper than numpy scalar indexing, and it
    # shares memory with `assigned`, so vectorised writes below are seen by the loop.
    assigned_view = memoryview(assigned)
    order = np.argsort(mean_dist, kind="stable")
    n_clusters = 0
    cap = cluster_size - 1
    for seed in order.tolist():
        if assigned_view[seed]:
            continue
        row = indices[seed]
        members = row[admissible[seed] & (assigned[row] == 0)][:cap]
        assigned[members] = 1
        assigned_view[seed] = 1
        labels[members] = n_clusters
        labels[seed] = n_clusters
        n_clusters += 1
    return labels


def _attach_orphans(
    labels: np.ndarray,
    indices: np.ndarray,
    distances: np.ndarray,
    admissible: np.ndarray,
    cluster_size: int,
) -> np.ndarray:
    n_clusters = int(labels.max()) + 1
    sizes = np.bincount(labels, minlength=n_clusters)
    orphan_clusters = sizes == 1
    pending = np.flatnonzero(orphan_clusters[labels])
    if len(pending) == 0:
        return labels
    k = indices.shape[1]
    for rank in range(k):
        if len(pending) == 0:
            break
        cand = indices[pending, rank]
        ok = admissible[pending, rank]
        target = np.where(ok, labels[np.maximum(cand, 0)], -1)
        ok &= target >= 0
        ok[ok] &= ~orphan_clusters[target[ok]]
        ok[ok] &= sizes[target[ok]] < cluster_size
        if not ok.any():
            continue
        who = pending[ok]
        tgt = target[ok]
        dist = distances[who, rank]
        # Several orphans may compete for the last free places of a cluster: the nearest win.
        order = np.lexsort((dist, tgt))
        who, tgt = who[order], tgt[order]
        first = np.r_[True, tgt[1:] != tgt[:-1]]
        group_start = np.maximum.accumulate(np.where(first, np.arange(len(tgt)), 0))
        pos_in_group = np.arange(len(tgt)) - group_start
        take = pos_in_group < (cluster_size - sizes[tgt])
        labels[who[take]] = tgt[take]
        np.add.at(sizes, tgt[take], 1)
        done = np.zeros(len(labels), dtype=bool)
        done[who[take]] = True
        pending = pending[~done[pending]]
    return labels


def _relabel(labels: np.ndarray) -> np.ndarray:
    # Greedy ids grow in order of creation, so sorted unique ids keep that order; this only
    # closes the gaps left by attached orphans.
    return np.unique(labels, return_inverse=True)[1].astype(np.int64).reshape(-1)


def _cache_key(states: np.ndarray, params: dict) -> str:
    h = hashlib.blake2b(digest_size=20)
    h.update(
        json.dumps(
            {"v": ALGORITHM_VERSION, "shape": states.shape, "dtype": str(states.dtype), **params},
            sort_keys=True,
        ).encode()
    )
    h.update(memoryview(np.ascontiguousarray(states)).cast("B"))
    return h.hexdigest()


def _load_cached(path: Path, n: int) -> np.ndarray | None:
    try:
        labels = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError):
        return None
    if labels.shape != (n,) or labels.dtype != np.int64 or (n and (labels.min() < 0)):
        return None
    return labels


def _save_atomic(path: Path, labels: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.save(f, labels, allow_pickle=False)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def cluster_states(
    states: np.ndarray,
    cluster_size: int = 50,
    cache_dir: str | os.PathLike | None = None,
    filter_scale: float = 1.5,
    n_neighbors: int | None = None,
    method: str = "auto",
    nprobe: int = 8,
    use_cache: bool = True,
    n_threads: int | None = None,
    seed: int = 0,
    verbose: int = 0,
) -> np.ndarray:
    """
    Group the states into clusters of at most ``cluster_size`` nearby states (algorithm in the
    module docstring). Every state gets exactly one cluster id.

    :param states: (N, d) states, already normalised by the caller (e.g. divided by the dataset std)
    :param cluster_size: maximum number of members of a cluster (the thesis uses 50)
    :param cache_dir: directory of the on-disk cache (default: :func:`default_cache_dir`)
    :param filter_scale: a neighbour j joins the cluster of s only if d(s, j) <= filter_scale * (mean
        distance of s to its cluster_size - 1 nearest neighbours)
    :param n_neighbors: neighbours searched per state (default ``cluster_size``, the thesis's "closest n
        data points"); more lets late seeds fill their clusters from a wider list, at a higher search cost.
        The filter's mean distance always uses the ``cluster_size - 1`` nearest.
    :param method: neighbour search, see :func:`knn_search`
    :param nprobe: inverted lists probed by the faiss IVF index (more: slower, closer to exact)
    :param use_cache: read and write the on-disk cache
    :param n_threads: threads for the neighbour search (None: library default, all cores)
    :param seed: seed of the IVF training sample
    :param verbose: 1 prints timings
    :return: (N,) int64 cluster ids, contiguous 0..K-1
    """
    states = np.asarray(states)
    if states.ndim != 2:
        raise ValueError(f"states must be a 2-D array (N, state_dim), got shape {states.shape}.")
    if len(states) == 0:
        raise ValueError("Cannot cluster an empty set of states.")
    if not isinstance(cluster_size, (int, np.integer)) or cluster_size < 1:
        raise ValueError(f"cluster_size must be a positive integer, got {cluster_size!r}.")
    if not np.isfinite(filter_scale) or filter_scale <= 0:
        raise ValueError(f"filter_scale must be a positive number, got {filter_scale!r}.")
    states = np.ascontiguousarray(states, dtype=np.float32)
    if not np.isfinite(states).all():
        raise ValueError("states contain NaN or inf; clean the dataset before clustering.")
    n = len(states)
    n_neighbors = cluster_size if n_neighbors is None else int(n_neighbors)
    if n_neighbors < cluster_size:
        raise ValueError(f"n_neighbors ({n_neighbors}) must be at least cluster_size ({cluster_size}).")
    resolved = resolve_method(method, n)
    params = {
        "cluster_size": int(cluster_size),
        "n_neighbors": n_neighbors,
        "filter_scale": float(filter_scale),
        "method": resolved,
        "nprobe": int(nprobe) if resolved == "faiss-ivf" else None,
        "seed": int(seed) if resolved == "faiss-ivf" else None,
    }
    path = None
    if use_cache:
        t0 = time.perf_counter()
        path = Path(cache_dir if cache_dir is not None else default_cache_dir()) / (
            _cache_key(states, params) + ".npy"
        )
        if path.exists():
            labels = _load_cached(path, n)
            if labels is not None:
                if verbose:
                    print(f"clusters: cache hit {path} ({time.perf_counter() - t0:.2f} s)")
                return labels
            warnings.warn(f"Ignoring unreadable cluster cache file {path}; recomputing.", stacklevel=2)

    t0 = time.perf_counter()
    if cluster_size == 1 or n == 1:
        labels = np.arange(n, dtype=np.int64)
    else:
        indices, distances = knn_search(
            states, n_neighbors, method=resolved, nprobe=nprobe, n_threads=n_threads, seed=seed
        )
        t1 = time.perf_counter()
        mean_dist = _mean_neighbour_distance(indices, distances, cluster_size)
        threshold = filter_scale * mean_dist
        labels = _cluster_once(indices, distances, threshold, mean_dist, cluster_size)
        del indices, distances
        for _ in range(_ORPHAN_ROUNDS):
            # Orphans left with no free neighbour in their lists (e.g. many duplicates of one state,
            # whose neighbour lists all name the same 50) are regrouped among themselves, each still
            # under the threshold of its full-data neighbourhood, so far-apart orphans stay apart.
            sizes = np.bincount(labels)
            orphans = np.flatnonzero(sizes[labels] == 1)
            if len(orphans) < 2:
                break
            sub_ind, sub_dist = knn_search(
                states[orphans], n_neighbors, method=method, nprobe=nprobe, n_threads=n_threads, seed=seed
            )
            sub = _cluster_once(sub_ind, sub_dist, threshold[orphans], mean_dist[orphans], cluster_size)
            if sub.max() + 1 == len(orphans):
                break
            labels[orphans] = labels.max() + 1 + sub
        labels = _relabel(labels)
        if verbose:
            print(
                f"clusters: search {t1 - t0:.1f} s, grouping {time.perf_counter() - t1:.1f} s, "
                f"{labels.max() + 1} clusters"
            )
    if path is not None:
        _save_atomic(path, labels)
    return labels
