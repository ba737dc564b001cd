"""Evaluate the final policies of the finished 100k runs again, with many more episodes.

The 100k comparison (``run_quality.py``, issue 14) evaluates every 5,000 steps with 10 episodes. On
Hopper an episode either hops to the time limit (~90 normalized points) or falls early (~35), so one
evaluation's mean moves by ±15 points with the luck of the starts, and the verdict's "last three
evaluations" carries that noise. This script runs each finished run's final model (the zip in the run
folder its record names) for ``--episodes`` more episodes from fresh, seeded starts, so that the
difference between two final policies can be told from evaluation noise: per run mean ± standard error,
the share of episodes that reach the time limit, and RCQL − CQL per seed with its standard error.

It does not replace the protocol's numbers (RESULTS.md's verdict uses the in-training evaluations, as
the issue asks); it says how much of a difference in them is the policies and how much the episodes.

    python benchmarks/reevaluate.py --results benchmarks/results/long --episodes 100 \\
        --out benchmarks/results/long_reevaluation.json

Run folders live under the ignored ``logs/``: on a fresh checkout there are no models, and the script
keeps the entries of ``--out`` it cannot recompute.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
# Far from the seeds that training evaluations use (the run's seed and its eval env's), so the starts
# are fresh ones.
EVAL_SEED = 1_000_003


def final_model(record: dict) -> Path | None:
    """The final model zip of a finished run (``<run_path>/<task>.zip``), or None when it is not here."""
    from rcql_sb3.experiment.folder import task_name

    path = Path(record["run_path"]) / f"{task_name(record['task'])}.zip"
    return path if path.is_file() else None


def evaluate_run(record: dict, path: Path, episodes: int) -> dict:
    """``episodes`` deterministic episodes of one run's final model, seeded with ``EVAL_SEED``."""
    import gymnasium as gym

    from rcql_sb3.cli.evaluate import load_model
    from rcql_sb3.evaluation import evaluate_model, model_dataset_info

    model = load_model(path, None, "cpu")  # the class is read from the zip
    env = gym.make(model_dataset_info(model).env_id)
    limit = env.spec.max_episode_steps
    env.reset(seed=EVAL_SEED)
    started = time.perf_counter()
    result = evaluate_model(model, env, n_eval_episodes=episodes, deterministic=True)
    env.close()
    scores = np.asarray(result["normalized_scores"], dtype=float)
    return {
        "algo": record["algo"],
        "task": record["task"],
        "seed": record["seed"],
        "step": record["timesteps"][-1],
        "model": str(path),
        "episodes": episodes,
        "eval_seed": EVAL_SEED,
        "normalized_scores": scores.tolist(),
        "mean": float(scores.mean()),
        "std": float(scores.std()),
        "sem": float(scores.std(ddof=1) / math.sqrt(len(scores))),
        "time_limit_share": float(np.mean(np.asarray(result["lengths"]) >= limit)),
        "in_training_final": record["final_score"],
        "in_training_last3": record["last3_score"],
        "seconds": round(time.perf_counter() - started, 1),
    }


def differences(runs: list[dict]) -> list[dict]:
    """RCQL − CQL of the re-evaluated finals, per task and seed where both are there."""
    by_key = {(r["algo"], r["task"], r["seed"]): r for r in runs}
    rows = []
    for (algo, task, seed), cql in sorted(by_key.items()):
        rcql = by_key.get(("rcql", task, seed))
        if algo != "cql" or rcql is None:
            continue
        rows.append(
            {
                "task": task,
                "seed": seed,
                "rcql_minus_cql": rcql["mean"] - cql["mean"],
                "sem": math.hypot(rcql["sem"], cql["sem"]),
                "in_training_final": rcql["in_training_final"] - cql["in_training_final"],
                "in_training_last3": rcql["in_training_last3"] - cql["in_training_last3"],
            }
        )
    return rows


def table(runs: list[dict], diffs: list[dict]) -> str:
    lines = [
        "| dataset | algo | seed | step | episodes | final, re-evaluated | reach time limit "
        "| final, in training (10 ep.) | last-3, in training |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(runs, key=lambda r: (r["task"], r["algo"], r["seed"])):
        lines.append(
            f"| {r['task']} | {r['algo']} | {r['seed']} | {r['step']} | {r['episodes']} | "
            f"{r['mean']:.1f} ± {r['sem']:.1f} | {100 * r['time_limit_share']:.0f}% | "
            f"{r['in_training_final']:.1f} | {r['in_training_last3']:.1f} |"
        )
    if diffs:
        lines += [
            "",
            "| dataset | seed | RCQL − CQL, re-evaluated finals | in training: finals "
            "| in training: last-3 |",
            "|---|---|---|---|---|",
        ]
        for d in diffs:
            lines.append(
                f"| {d['task']} | {d['seed']} | {d['rcql_minus_cql']:+.1f} ± {d['sem']:.1f} | "
                f"{d['in_training_final']:+.1f} | {d['in_training_last3']:+.1f} |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", type=Path, default=HERE / "results" / "long", help="run records")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per final model")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "long_reevaluation.json")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 leaves a core to the runs)")
    args = parser.parse_args(argv)
    if args.episodes < 2:
        parser.error("--episodes must be at least 2 (a standard error needs two)")
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import torch as th

    th.set_num_threads(args.threads)

    kept = {}
    if args.out.is_file():
        kept = {(r["algo"], r["task"], r["seed"]): r for r in json.loads(args.out.read_text())["runs"]}
    runs = []
    for path in sorted(args.results.glob("*.json")):
        record = json.loads(path.read_text())
        key = (record["algo"], record["task"], record["seed"])
        if record["algo"] == "bc" or "run_path" not in record:
            continue
        old = kept.get(key)
        if old is not None and old["step"] == record["timesteps"][-1] and old["episodes"] == args.episodes:
            runs.append(old)  # already done for this record
            continue
        model = final_model(record)
        if model is None:
            if old is not None:
                runs.append(old)
            print(f"{path.name}: no final model at {record['run_path']} (kept: {old is not None})")
            continue
        print(f"{path.name}: {args.episodes} episodes of {model}", flush=True)
        runs.append(evaluate_run(record, model, args.episodes))
    diffs = differences(runs)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    temporary = args.out.with_suffix(".tmp")
    temporary.write_text(json.dumps({"runs": runs, "differences": diffs}, indent=1) + "\n")
    temporary.replace(args.out)
    print(table(runs, diffs))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
