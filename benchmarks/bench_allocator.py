"""What glibc's default malloc settings cost a training step, against ``retain_freed_memory()``.

Each measurement is a fresh process (malloc's settings are per process) running
``RCQL._train_step`` at one thread with ``bench_throughput.py``'s models (batch 256, 2×256):

- ``default``: glibc's settings (``RCQL_SB3_RETAIN_FREED_MEMORY=0``): the step's large activations
  are returned to the kernel when freed and page-faulted back in at the next step;
- ``retain``: ``rcql_sb3.allocator.retain_freed_memory()`` (what ``learn()`` calls), which keeps
  them in the heap.

The two alternate in every round; each ratio is the median of same-round ratios, in wall-clock and
in process CPU time (which counts the kernel's time spent on the page faults, and leaves out time
spent waiting for a core when other runs share the machine). Page faults per step and peak resident
memory are reported too.

    python benchmarks/bench_allocator.py --tasks hopper halfcheetah --out benchmarks/results/allocator.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
MODES = ("default", "retain")


def child(mode: str, variant: str, task: str, steps: int) -> None:
    """One timed process: build the model, warm up, time ``steps`` gradient steps."""
    import torch as th

    from rcql_sb3.allocator import retain_freed_memory

    sys.path.insert(0, str(HERE))
    from bench_throughput import BATCH, DIMS, make_model, synthetic_dataset

    applied = retain_freed_memory() if mode == "retain" else False
    th.set_num_threads(1)
    obs_dim, act_dim = DIMS[task]
    model = make_model(variant, obs_dim, act_dim, synthetic_dataset(obs_dim, act_dim), "cpu")
    buffer = model.replay_buffer
    for _ in range(5):  # first steps build caches (and compile a -c variant)
        model._train_step(buffer.sample(BATCH))
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    cpu_start, start = time.process_time(), time.perf_counter()
    for _ in range(steps):
        model._train_step(buffer.sample(BATCH))
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    usage = resource.getrusage(resource.RUSAGE_SELF)
    print(
        json.dumps(
            {
                "applied": applied,
                "steps_per_s": steps / wall,
                "cpu_steps_per_s": steps / cpu,
                "faults_per_step": (usage.ru_minflt - faults) / steps,
                "max_rss_mib": usage.ru_maxrss / 1024,  # KiB on Linux
            }
        )
    )


def run_child(mode: str, variant: str, task: str, steps: int) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", TORCHINDUCTOR_COMPILE_THREADS="1")
    env["RCQL_SB3_RETAIN_FREED_MEMORY"] = "1" if mode == "retain" else "0"
    command = [sys.executable, __file__, "--child", mode, variant, task, str(steps)]
    done = subprocess.run(command, env=env, stdout=subprocess.PIPE, text=True, check=False)
    if done.returncode:
        raise RuntimeError(f"the {mode} process of {variant} on {task} failed (exit code {done.returncode})")
    result = json.loads(done.stdout.strip().splitlines()[-1])
    if result["applied"] != (mode == "retain"):
        raise RuntimeError(f"{mode}: retain_freed_memory() applied={result['applied']} (not glibc?)")
    return result


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        mode, variant, task, steps = sys.argv[2:6]
        child(mode, variant, task, int(steps))
        return
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--variants",
        nargs="+",
        default=["cql-fp32", "rcql-fp32", "cql-fp32-c", "rcql-fp32-c"],
        help="bench_throughput.py variants",
    )
    parser.add_argument("--tasks", nargs="+", default=["hopper", "halfcheetah"])
    parser.add_argument("--steps", type=int, default=30, help="timed steps per process")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--out", default=str(HERE / "results" / "allocator.json"))
    args = parser.parse_args()
    from rcql_sb3.experiment.records import write_timing_record

    load_at_start = os.getloadavg()
    started = time.perf_counter()
    runs = {(task, v, m): [] for task in args.tasks for v in args.variants for m in MODES}
    for _ in range(args.rounds):
        for task in args.tasks:
            for variant in args.variants:
                for mode in MODES:
                    runs[task, variant, mode].append(run_child(mode, variant, task, args.steps))
    results = []
    print(
        f"{'task':12s} {'variant':12s} {'faults/step':>17s} {'steps/s':>11s} {'× wall':>7s} {'× cpu':>6s}"
        f" {'RSS MiB':>11s}"
    )
    for task in args.tasks:
        for variant in args.variants:
            base, new = runs[task, variant, "default"], runs[task, variant, "retain"]

            def ratio(key: str, base=base, new=new) -> float:
                return statistics.median(n[key] / b[key] for b, n in zip(base, new, strict=True))

            def median(rows: list[dict], key: str) -> float:
                return statistics.median(r[key] for r in rows)

            row = {
                "task": task,
                "variant": variant,
                "default": base,
                "retain": new,
                "wall_ratio": ratio("steps_per_s"),
                "cpu_ratio": ratio("cpu_steps_per_s"),
            }
            results.append(row)
            print(
                f"{task:12s} {variant:12s}"
                f" {median(base, 'faults_per_step'):8.0f} → {median(new, 'faults_per_step'):6.0f}"
                f" {median(base, 'cpu_steps_per_s'):5.2f}→{median(new, 'cpu_steps_per_s'):5.2f}"
                f" {row['wall_ratio']:7.3f} {row['cpu_ratio']:6.3f}"
                f" {median(base, 'max_rss_mib'):5.0f}→{median(new, 'max_rss_mib'):5.0f}"
            )
    record = write_timing_record(
        args.out, results, started, load_at_start, steps=args.steps, rounds=args.rounds, threads=1
    )
    print(f"wrote {args.out} ({record['wall_s']:.0f} s); steps/s in the table are CPU-time rates")


if __name__ == "__main__":
    main()
