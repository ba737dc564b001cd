"""Benchmark of the offline data layer: load + cluster time and peak memory, first load and cached.

Cases (each measured in a fresh subprocess, so its peak RSS is its own):

- every Minari dataset under ``--minari-path`` (e.g. the shared ``bench/*/*`` tiers);
- a synthetic 1M x 17 dataset (HalfCheetah-shaped: 17-d states, 6-d actions, 1000-step
  episodes of smooth latent trajectories plus noise), also giving the buffer's memory ratio
  against the raw float32 size of (obs, next_obs, action, reward, done).

Plus a neighbour-library comparison (k = 50 neighbours of every point, 2 threads), recall
measured against exact neighbours of a 2000-query sample, and a cluster-quality comparison of
exact against approximate neighbours on one real dataset.

Usage::

    python benchmarks/bench_data.py --minari-path ../shared/minari
    python benchmarks/bench_data.py --minari-path ../shared/minari --compare none   # skip the slow comparison
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

K = 50
N_THREADS = 2


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def synthetic_states(
    n_episodes: int = 1000, ep_len: int = 1000, obs_dim: int = 17, latent: int = 6, seed: int = 0
):
    """Smooth trajectories: per-episode oscillators in a 6-d latent space, mapped to 17-d, plus noise."""
    rng = np.random.default_rng(seed)
    n = n_episodes * ep_len
    t = np.arange(ep_len, dtype=np.float32)[None, :, None]
    freq = rng.uniform(0.01, 0.2, size=(n_episodes, 1, latent)).astype(np.float32)
    phase = rng.uniform(0, 2 * np.pi, size=(n_episodes, 1, latent)).astype(np.float32)
    amp = rng.uniform(0.5, 2.0, size=(n_episodes, 1, latent)).astype(np.float32)
    z = amp * np.sin(freq * t + phase)
    z += np.cumsum(rng.normal(0, 0.02, size=(n_episodes, ep_len, latent)).astype(np.float32), axis=1)
    mix = rng.normal(size=(latent, obs_dim)).astype(np.float32)
    x = np.tanh(z.reshape(n, latent) @ mix * 0.5) * 3
    x += 0.05 * rng.normal(size=(n, obs_dim)).astype(np.float32)
    return x.astype(np.float32), ep_len


def synthetic_mapping(n_episodes: int = 1000, ep_len: int = 1000, act_dim: int = 6) -> dict:
    states, ep_len = synthetic_states(n_episodes, ep_len)
    n = len(states)
    rng = np.random.default_rng(1)
    # s' is the next row within an episode; the last step of each episode is a time-limit cut.
    next_obs = np.empty_like(states)
    next_obs[:-1] = states[1:]
    next_obs[ep_len - 1 :: ep_len] = states[ep_len - 1 :: ep_len]
    return {
        "observations": states,
        "next_observations": next_obs,
        "actions": rng.uniform(-1, 1, size=(n, act_dim)).astype(np.float32),
        "rewards": rng.normal(size=n).astype(np.float32),
        "terminals": np.zeros(n, dtype=bool),
        "timeouts": (np.arange(n) % ep_len) == ep_len - 1,
    }


def normalise(x: np.ndarray) -> np.ndarray:
    return ((x - x.mean(0)) / np.maximum(x.std(0), 1e-3)).astype(np.float32)


def real_states(minari_path: str, env: str) -> np.ndarray:
    """All shared tiers of one env, concatenated."""
    os.environ["MINARI_DATASETS_PATH"] = minari_path
    from rcql_sb3.data import load_dataset

    parts = []
    root = Path(minari_path) / "bench" / env
    for d in sorted(p.name for p in root.iterdir() if (p / "data").exists()):
        parts.append(load_dataset(f"bench/{env}/{d}").observations)
    return np.concatenate(parts)


# ------------------------------------------------------------------------------------------------
# workers (run in a subprocess each)
# ------------------------------------------------------------------------------------------------
def worker_dataset(args) -> dict:
    from rcql_sb3.buffers import StaticReplayBuffer
    from rcql_sb3.data import load_dataset

    base = rss_mb()
    if args.dataset == "synthetic":
        t0 = time.perf_counter()
        source = synthetic_mapping()
        gen_s = time.perf_counter() - t0
        from gymnasium import spaces

        kwargs = {"action_space": spaces.Box(-1.0, 1.0, (6,), dtype=np.float32)}
    else:
        os.environ["MINARI_DATASETS_PATH"] = args.minari_path
        source, gen_s, kwargs = args.dataset, 0.0, {}
    before = rss_mb()
    t0 = time.perf_counter()
    data = load_dataset(source, **kwargs)
    t_load = time.perf_counter() - t0
    del source
    t0 = time.perf_counter()
    buf = StaticReplayBuffer.from_dataset(data, cache_dir=args.cache_dir, device="cpu")
    t_build = time.perf_counter() - t0
    n, obs_dim, act_dim = buf.size(), buf.obs_shape[0], buf.action_dim
    raw = n * 4 * (2 * obs_dim + act_dim + 1 + 1)
    sizes = np.bincount(buf.cluster_ids)
    del data
    return {
        "dataset": args.dataset,
        "cached": args.cached,
        "n": n,
        "obs_dim": obs_dim,
        "act_dim": act_dim,
        "generate_s": round(gen_s, 2),
        "load_s": round(t_load, 2),
        "build_and_cluster_s": round(t_build, 2),
        "total_s": round(t_load + t_build, 2),
        "peak_rss_mb": round(peak_rss_mb(), 1),
        "rss_after_imports_mb": round(base, 1),
        "rss_before_load_mb": round(before, 1),
        "rss_end_mb": round(rss_mb(), 1),
        "buffer_bytes_mb": round(buf.nbytes / 2**20, 1),
        "raw_float32_mb": round(raw / 2**20, 1),
        "memory_ratio": round(buf.nbytes / raw, 3),
        "clusters": int(len(sizes)),
        "mean_cluster_size": round(float(sizes.mean()), 2),
        "max_cluster_size": int(sizes.max()),
        "singleton_clusters": int((sizes == 1).sum()),
    }


def _exact_sample(x: np.ndarray, queries: np.ndarray) -> np.ndarray:
    import faiss

    index = faiss.IndexFlatL2(x.shape[1])
    index.add(x)
    return index.search(x[queries], K)[1]


def worker_library(args) -> dict:
    """One neighbour-search library on one state set: k = 50 neighbours of every point."""
    if args.states == "synthetic":
        x = normalise(synthetic_states()[0])
    else:
        x = normalise(real_states(args.minari_path, args.states))
    n = len(x)
    rng = np.random.default_rng(0)
    sample = np.sort(rng.choice(n, size=2000, replace=False))
    exact = _exact_sample(x, sample)
    method = args.library
    note = ""
    t0 = time.perf_counter()
    if method == "sklearn-kdtree":
        from sklearn.neighbors import KDTree

        tree = KDTree(x)
        t_build = time.perf_counter() - t0
        # Exact tree search is too slow to run on every point here: time 2% of the queries (2 threads)
        # and extrapolate linearly. The sample is 20 contiguous blocks, not scattered points, so it
        # keeps the locality a full in-order pass has (consecutive states of a trajectory are close).
        from joblib import Parallel, delayed

        block = max(100, n // 1000)
        starts = np.sort(rng.choice(n // block, size=20, replace=False)) * block
        q = np.concatenate([np.arange(st, st + block) for st in starts])
        t1 = time.perf_counter()
        chunks = np.array_split(q, 2 * N_THREADS)
        Parallel(n_jobs=N_THREADS, prefer="threads")(delayed(tree.query)(x[c], k=K) for c in chunks)
        t_query = (time.perf_counter() - t1) * n / len(q)
        total = t_build + t_query
        found = tree.query(x[sample], k=K)[1]
        note = f"query time extrapolated from {len(q)} queries in 20 contiguous blocks"
    elif method == "pynndescent":
        import pynndescent

        # Warm the numba cache on a tiny input first, so the timing excludes JIT compilation.
        _ = pynndescent.NNDescent(x[:2000], n_neighbors=K, random_state=0, n_jobs=N_THREADS).neighbor_graph
        t0 = time.perf_counter()
        index = pynndescent.NNDescent(x, n_neighbors=K, random_state=0, n_jobs=N_THREADS, low_memory=True)
        found = index.neighbor_graph[0][sample]
        total = time.perf_counter() - t0
        note = "NNDescent graph, numba JIT warmed up beforehand"
    elif method == "faiss-hnsw":
        import faiss

        faiss.omp_set_num_threads(N_THREADS)
        index = faiss.IndexHNSWFlat(x.shape[1], 32)
        index.hnsw.efConstruction = 64
        index.add(x)
        index.hnsw.efSearch = 96
        allres = index.search(x, K)[1]
        found = allres[sample]
        total = time.perf_counter() - t0
        note = "M=32 efConstruction=64 efSearch=96"
    elif method.startswith("faiss-ivf"):
        from rcql_sb3.clustering import knn_search

        nprobe = int(method.split("np")[-1]) if "np" in method else 8
        ind, _ = knn_search(x, K, method="faiss-ivf", nprobe=nprobe, n_threads=N_THREADS)
        found = ind[sample]
        total = time.perf_counter() - t0
        note = f"IndexIVFFlat nlist=4*sqrt(N) nprobe={nprobe} (rcql_sb3.clustering.knn_search)"
    else:
        raise ValueError(method)
    recall = float(np.mean([len(np.intersect1d(a, b)) / K for a, b in zip(exact, found, strict=True)]))
    return {
        "library": method,
        "states": args.states,
        "n": n,
        "dim": int(x.shape[1]),
        "k": K,
        "seconds": round(total, 1),
        "recall_at_50": round(recall, 4),
        "peak_rss_mb": round(peak_rss_mb(), 1),
        "note": note,
    }


def worker_quality(args) -> dict:
    """Clusters from exact vs approximate (IVF) neighbours on one real dataset."""
    os.environ["MINARI_DATASETS_PATH"] = args.minari_path
    from rcql_sb3.clustering import cluster_states
    from rcql_sb3.data import load_dataset

    x = normalise(load_dataset(args.dataset).observations)
    out = {"dataset": args.dataset, "n": len(x)}
    for method in ("faiss-exact", "faiss-ivf"):
        t0 = time.perf_counter()
        labels = cluster_states(x, 50, method=method, use_cache=False)
        secs = time.perf_counter() - t0
        k = labels.max() + 1
        sizes = np.bincount(labels)
        centroid = np.stack([np.bincount(labels, x[:, j], k) for j in range(x.shape[1])], 1) / sizes[:, None]
        dev = np.linalg.norm(x - centroid[labels], axis=1)
        out[method] = {
            "seconds": round(secs, 1),
            "clusters": int(k),
            "mean_size": round(float(sizes.mean()), 2),
            "max_size": int(sizes.max()),
            "singletons": int((sizes == 1).sum()),
            "mean_distance_to_cluster_centroid": round(float(dev.mean()), 4),
        }
    return out


# ------------------------------------------------------------------------------------------------
# driver
# ------------------------------------------------------------------------------------------------
def run_worker(kind: str, **kwargs) -> dict:
    cmd = [sys.executable, __file__, "--worker", kind]
    for key, value in kwargs.items():
        if value is True:
            cmd.append(f"--{key.replace('_', '-')}")
        elif value is not None and value is not False:
            cmd += [f"--{key.replace('_', '-')}", str(value)]
    load_before = os.getloadavg()[0]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        print(proc.stderr[-3000:], file=sys.stderr)
        return {"error": proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else "failed", **kwargs}
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    # The machine is shared: the 1-minute load average says how contended the timing was.
    result["loadavg_1min_before_after"] = [round(load_before, 2), round(os.getloadavg()[0], 2)]
    return result


def list_datasets(minari_path: str) -> list[str]:
    root = Path(minari_path)
    ids = [
        str(p.parent.relative_to(root))
        for p in sorted(root.glob("*/*/*/data"))
        if (p / "metadata.json").exists()
    ]
    return ids


def print_table(title: str, rows: list[dict], cols: list[str]) -> None:
    print(f"\n{title}")
    widths = [max(len(c), *(len(str(r.get(c, ""))) for r in rows)) for c in cols]
    print("  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True)))
    for r in rows:
        print("  ".join(str(r.get(c, "")).ljust(w) for c, w in zip(cols, widths, strict=True)))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--minari-path", default=None, help="Minari root holding the datasets to time")
    parser.add_argument("--out", default="benchmarks/results/data_load.json")
    parser.add_argument(
        "--compare",
        default="faiss-ivf-np8,faiss-ivf-np16,faiss-hnsw,pynndescent,sklearn-kdtree",
        help="neighbour libraries to compare on 1M x 17 ('none': skip, 'keep': keep the rows in --out)",
    )
    parser.add_argument(
        "--compare-real", default="halfcheetah", help="shared env whose tiers are also compared"
    )
    parser.add_argument("--no-synthetic", action="store_true")
    parser.add_argument(
        "--compare-only",
        action="store_true",
        help="rerun only the --compare libraries and replace their rows in the existing --out JSON",
    )
    # worker arguments
    parser.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--dataset", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--cache-dir", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--cached", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--library", default=None, help=argparse.SUPPRESS)
    parser.add_argument("--states", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.worker:
        result = {"dataset": worker_dataset, "library": worker_library, "quality": worker_quality}[
            args.worker
        ](args)
        print(json.dumps(result))
        return

    if args.compare_only:
        out = Path(args.out)
        results = json.loads(out.read_text())
        state_sets = ["synthetic"] + ([args.compare_real] if args.minari_path and args.compare_real else [])
        for states in state_sets:
            for lib in args.compare.split(","):
                row = run_worker("library", library=lib, states=states, minari_path=args.minari_path)
                rows = results["library_comparison"]
                rows[:] = [r for r in rows if not (r.get("library") == lib and r.get("states") == states)] + [
                    row
                ]
                print(json.dumps(row), flush=True)
        out.write_text(json.dumps(results, indent=2) + "\n")
        print(f"updated {out}")
        return

    import platform

    results: dict = {
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(), "threads": N_THREADS},
        "datasets": [],
        "library_comparison": [],
        "cluster_quality": None,
    }
    cases = list_datasets(args.minari_path) if args.minari_path else []
    if not args.no_synthetic:
        cases.append("synthetic")
    with tempfile.TemporaryDirectory(prefix="rcql_bench_cache_") as cache:
        for ds in cases:
            for cached in (False, True):
                row = run_worker(
                    "dataset", dataset=ds, minari_path=args.minari_path, cache_dir=cache, cached=cached
                )
                row["cached"] = cached
                results["datasets"].append(row)
                print(json.dumps(row), flush=True)
    print_table(
        "load + cluster (2 cores)",
        results["datasets"],
        [
            "dataset",
            "cached",
            "n",
            "load_s",
            "build_and_cluster_s",
            "total_s",
            "peak_rss_mb",
            "memory_ratio",
            "mean_cluster_size",
            "max_cluster_size",
        ],
    )

    if args.compare == "keep":
        previous = json.loads(Path(args.out).read_text())
        results["library_comparison"] = previous.get("library_comparison", [])
        results["cluster_quality"] = previous.get("cluster_quality")
    libraries = [] if args.compare in ("none", "keep") else args.compare.split(",")
    state_sets = ["synthetic"]
    if args.minari_path and args.compare_real and libraries:
        state_sets.append(args.compare_real)
    for states in state_sets:
        for lib in libraries:
            row = run_worker("library", library=lib, states=states, minari_path=args.minari_path)
            results["library_comparison"].append(row)
            print(json.dumps(row), flush=True)
    if results["library_comparison"]:
        print_table(
            "neighbour search, k=50 for every point",
            results["library_comparison"],
            ["library", "states", "n", "seconds", "recall_at_50", "peak_rss_mb", "note"],
        )

    if args.compare != "keep" and args.minari_path and f"bench/{args.compare_real}/medium-v0" in cases:
        results["cluster_quality"] = run_worker(
            "quality", dataset=f"bench/{args.compare_real}/medium-v0", minari_path=args.minari_path
        )
        print("\ncluster quality, exact vs IVF neighbours:", json.dumps(results["cluster_quality"], indent=1))

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"\nwrote {out}")


if __name__ == "__main__":
    main()
