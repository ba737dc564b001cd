"""How to spend the machine's two cores on long runs: one run on two threads, or two runs on one each.

The long runs of the benchmark (tuning trials, the 100k grid) are run one per core with one torch
thread each. This measures whether that is the better use of two cores than one run on two threads,
with ``RCQL._train_step`` at Hopper dimensions (``bench_throughput.py``'s models, batch 256):

- ``1x1``: one process, one thread, the other core idle;
- ``1x2``: one process, two threads;
- ``2x1``: two processes of one thread each, timed over the same seconds (they wait for each other
  after their warm-up steps).

``total`` is the steps per second of all processes together; ``vs 1x1`` divides it by the one-thread
rate of the same round. Every layout runs once per round, rounds interleaved, medians reported. The
numbers are only meaningful on an otherwise idle machine (pause other runs with ``kill -STOP``):
the load average at the start is saved with the results.

    python benchmarks/bench_layout.py --variants cql-fp32 rcql-fp32 --out benchmarks/results/layout.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
LAYOUTS = {"1x1": (1, 1), "1x2": (1, 2), "2x1": (2, 1)}  # name: (processes, threads each)


def child(threads: int, variant: str, task: str, seconds: float, ready: Path, peers: int) -> None:
    """One timed process: build the model, warm up, wait for its peers, step for ``seconds``."""
    import torch as th

    sys.path.insert(0, str(HERE))
    from bench_throughput import BATCH, DIMS, make_model, synthetic_dataset

    th.set_num_threads(threads)
    obs_dim, act_dim = DIMS[task]
    model = make_model(variant, obs_dim, act_dim, synthetic_dataset(obs_dim, act_dim), "cpu")
    buffer = model.replay_buffer
    for _ in range(3):  # first steps build caches (and compile a -c variant)
        model._train_step(buffer.sample(BATCH))
    (ready / str(os.getpid())).touch()
    deadline = time.monotonic() + 600
    while len(list(ready.iterdir())) < peers and time.monotonic() < deadline:
        time.sleep(0.05)
    steps, cpu_start, start = 0, time.process_time(), time.perf_counter()
    while time.perf_counter() - start < seconds:
        model._train_step(buffer.sample(BATCH))
        steps += 1
    wall = time.perf_counter() - start
    print(
        json.dumps(
            {
                "steps": steps,
                "steps_per_s": steps / wall,
                "cpu_steps_per_s": steps / (time.process_time() - cpu_start),
            }
        )
    )


def run_layout(name: str, variant: str, task: str, seconds: float) -> list[dict]:
    """Start the layout's processes together; :return: each process's rates."""
    processes, threads = LAYOUTS[name]
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
    with tempfile.TemporaryDirectory() as ready:
        command = [
            sys.executable,
            __file__,
            "--child",
            str(threads),
            variant,
            task,
            str(seconds),
            ready,
            str(processes),
        ]
        started = [
            subprocess.Popen(command, env=env, stdout=subprocess.PIPE, text=True) for _ in range(processes)
        ]
        outputs = [p.communicate()[0] for p in started]
    if any(p.returncode for p in started):
        raise RuntimeError(
            f"a {name} process of {variant} failed (exit codes {[p.returncode for p in started]})"
        )
    return [json.loads(out.strip().splitlines()[-1]) for out in outputs]


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        threads, variant, task, seconds, ready, peers = sys.argv[2:8]
        child(int(threads), variant, task, float(seconds), Path(ready), int(peers))
        return
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--variants", nargs="+", default=["cql-fp32", "rcql-fp32"], help="bench_throughput.py variants"
    )
    parser.add_argument("--task", default="hopper", choices=("hopper", "halfcheetah"))
    parser.add_argument("--seconds", type=float, default=15.0, help="timed seconds per process and layout")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--out", default=str(HERE / "results" / "layout.json"))
    args = parser.parse_args()
    from rcql_sb3.experiment.records import write_timing_record

    load_at_start = os.getloadavg()
    rows = {(v, name): [] for v in args.variants for name in LAYOUTS}
    started = time.perf_counter()
    for _ in range(args.rounds):
        for variant in args.variants:
            for name in LAYOUTS:
                rows[variant, name].append(run_layout(name, variant, args.task, args.seconds))
    results = []
    print(f"{'variant':12s} {'layout':6s} {'per run':>8s} {'total':>7s} {'vs 1x1':>7s}")
    for (variant, name), rounds in rows.items():
        totals = [sum(r["steps_per_s"] for r in procs) for procs in rounds]
        singles = [procs[0]["steps_per_s"] for procs in rows[variant, "1x1"]]
        ratio = statistics.median(t / s for t, s in zip(totals, singles, strict=True))
        per_run = statistics.median(r["steps_per_s"] for procs in rounds for r in procs)
        print(f"{variant:12s} {name:6s} {per_run:8.2f} {statistics.median(totals):7.2f} {ratio:7.2f}")
        results.append(
            {
                "variant": variant,
                "layout": name,
                "per_run_steps_per_s": per_run,
                "total_steps_per_s": statistics.median(totals),
                "total_vs_1x1": ratio,
                "rounds": rounds,
            }
        )
    record = write_timing_record(
        args.out, results, started, load_at_start, task=args.task, seconds=args.seconds
    )
    print(f"wrote {args.out} ({record['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
