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

``--checkpoints`` re-evaluates checkpoint folders too (the runs' earlier steps, taken out of the git
history), beside the in-training evaluation of their step, to see whether a high or low evaluation
was the policy of that step or the luck of its 10 starts:

    git archive <commit> benchmarks/results/long/checkpoints | tar -x -C /tmp/old
    python benchmarks/reevaluate.py --checkpoints /tmp/old/benchmarks/results/long/checkpoints/*/step-*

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


def evaluate_model_zip(path: Path, episodes: int) -> dict:
    """``episodes`` deterministic episodes of one model zip, seeded with ``EVAL_SEED``."""
    import gymnasium as gym

    from rcql_sb3.evaluation import evaluate_model, model_dataset_info
    from rcql_sb3.experiment.algos import detect_algo, get_algo_class

    model = get_algo_class(detect_algo(path)).load(path, device="cpu")  # the class the zip names
    env = gym.make(model_dataset_info(model).env_id)
    limit = env.spec.max_episode_steps
    env.reset(seed=EVAL_SEED)
    started = time.perf_counter()
    result = evaluate_model(model, env, n_eval_episodes=episodes, deterministic=True)
    env.close()
    scores = np.asarray(result["normalized_scores"], dtype=float)
    return {
        "model": str(path),
        "episodes": episodes,
        "eval_seed": EVAL_SEED,
        "normalized_scores": scores.tolist(),
        "mean": float(scores.mean()),
        "std": float(scores.std()),
        "sem": float(scores.std(ddof=1) / math.sqrt(len(scores))),
        "time_limit_share": float(np.mean(np.asarray(result["lengths"]) >= limit)),
        "seconds": round(time.perf_counter() - started, 1),
    }


def evaluate_run(record: dict, path: Path, episodes: int) -> dict:
    """A finished run's final model (``path``), beside its record's in-training scores."""
    return {
        "algo": record["algo"],
        "task": record["task"],
        "seed": record["seed"],
        "step": record["timesteps"][-1],
        **evaluate_model_zip(path, episodes),
        "in_training_final": record["final_score"],
        "in_training_last3": record["last3_score"],
    }


def evaluate_checkpoint(folder: Path, episodes: int) -> dict:
    """
    The model of a checkpoint folder (``<run>/step-<N>/``, e.g. one taken out of the git history with
    ``git archive``), beside the in-training evaluation of that step when the checkpoint holds one.
    """
    import torch as th

    from rcql_sb3.checkpoint import META_FILE, MODEL_FILE, STATE_FILE

    meta = json.loads((folder / META_FILE).read_text())
    history = th.load(folder / STATE_FILE, weights_only=False).get("eval") or {}
    steps = list(history.get("evaluations_timesteps", []))
    at_step = None
    if steps and steps[-1] == meta["step"]:
        at_step = float(np.mean(history["evaluations_normalized"][-1]))
    return {
        "algo": folder.parent.name.split("__", 1)[0],
        "task": meta["dataset"],
        "seed": int(meta["seed"]),
        "step": int(meta["step"]),
        **evaluate_model_zip(folder / MODEL_FILE, episodes),
        "in_training": at_step,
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


def checkpoint_table(rows: list[dict]) -> str:
    lines = [
        "| dataset | algo | seed | step | episodes | re-evaluated | reach time limit "
        "| in training (10 ep.) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(rows, key=lambda r: (r["task"], r["algo"], r["seed"], r["step"])):
        at_step = "–" if r["in_training"] is None else f"{r['in_training']:.1f}"
        lines.append(
            f"| {r['task']} | {r['algo']} | {r['seed']} | {r['step']} | {r['episodes']} | "
            f"{r['mean']:.1f} ± {r['sem']:.1f} | {100 * r['time_limit_share']:.0f}% | {at_step} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--results", type=Path, default=HERE / "results" / "long", help="run records")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per final model")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "long_reevaluation.json")
    parser.add_argument(
        "--checkpoints",
        type=Path,
        nargs="*",
        default=[],
        help="checkpoint folders (<run>/step-<N>) to re-evaluate too, e.g. from the git history",
    )
    parser.add_argument("--checkpoint-episodes", type=int, default=30, help="episodes per checkpoint")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 leaves a core to the runs)")
    args = parser.parse_args(argv)
    if min(args.episodes, args.checkpoint_episodes) < 2:
        parser.error("--episodes and --checkpoint-episodes must be at least 2 (a standard error needs two)")
    os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
    import torch as th

    th.set_num_threads(args.threads)

    kept, kept_checkpoints = {}, {}
    if args.out.is_file():
        previous = json.loads(args.out.read_text())
        kept = {(r["algo"], r["task"], r["seed"]): r for r in previous["runs"]}
        kept_checkpoints = {
            (r["algo"], r["task"], r["seed"], r["step"]): r for r in previous.get("checkpoints", [])
        }
    paths = sorted(args.results.glob("*.json")) if args.results.is_dir() else []
    records = [(path, json.loads(path.read_text())) for path in paths]
    records = [(path, r) for path, r in records if r.get("algo") != "bc" and "run_path" in r]
    if not records and not args.checkpoints:
        parser.error(
            f"--results {args.results}: no CQL/RCQL run records (*.json) there; name a folder "
            "run_quality.py wrote, e.g. benchmarks/results/long or benchmarks/results/heldout"
        )
    # rewriting --out keeps only the runs of --results: refuse when it describes other runs altogether
    # (the held-out folder named with the 100k comparison's default --out, say)
    if records and kept and not set(kept) & {(r["algo"], r["task"], r["seed"]) for _, r in records}:
        parser.error(
            f"--out {args.out} holds the re-evaluations of {len(kept)} other runs, none of them in "
            f"{args.results}: rewriting it would drop them; name this folder's own --out (the held-out "
            "seed's is benchmarks/results/heldout_reevaluation.json)"
        )
    runs = [] if records else list(kept.values())  # checkpoints only: the final models' entries stay
    for path, record in records:
        key = (record["algo"], record["task"], record["seed"])
        old = kept.get(key)
        same_run = old is not None and (old["step"], old["in_training_final"], old["in_training_last3"]) == (
            record["timesteps"][-1],
            record["final_score"],
            record["last3_score"],
        )  # a rerun of the cell ends at the same step, but not with the same evaluations
        if same_run and old["episodes"] == args.episodes:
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
    for folder in args.checkpoints:
        print(f"{args.checkpoint_episodes} episodes of checkpoint {folder}", flush=True)
        row = evaluate_checkpoint(folder, args.checkpoint_episodes)
        kept_checkpoints[(row["algo"], row["task"], row["seed"], row["step"])] = row
    checkpoints = list(kept_checkpoints.values())
    diffs = differences(runs)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    temporary = args.out.with_suffix(".tmp")
    result = {"runs": runs, "differences": diffs, "checkpoints": checkpoints}
    temporary.write_text(json.dumps(result, indent=1) + "\n")
    temporary.replace(args.out)
    print(table(runs, diffs))
    if checkpoints:
        print()
        print(checkpoint_table(checkpoints))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
