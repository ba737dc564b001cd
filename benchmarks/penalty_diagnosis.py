"""Short runs that compare the two forms of the relaxed penalty with CQL on one dataset.

Why it exists: with the SPEC's first reading (``penalty_form="logits_mean"``) RCQL's Bellman error grew
without bound on bench/hopper/medium-v0 while CQL's stayed flat. These runs isolate the penalty
(``optimality_weighting=False``, so w ≡ 1) and log the critic's statistics every ``--log-interval``
steps, so the growth (or its absence) is visible long before a full benchmark run ends.

    python benchmarks/penalty_diagnosis.py --minari-path ../shared/minari --steps 1500

Each variant trains into ``<logs>/<variant>/`` (a run whose progress.csv already reaches ``--steps``
is reused, not retrained); the table is printed and written to ``--out`` as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import torch as th
from run_quality import train_curves  # benchmarks/ is on sys.path when run as a script

from rcql_sb3.experiment.records import git_commit, machine_info

# variant -> (zoo_configs algorithm, overrides)
VARIANTS = {
    "cql": ("cql", {}),
    "relax_logits_mean": ("rcql", {"optimality_weighting": False, "penalty_form": "logits_mean"}),
    "relax_weighted": ("rcql", {"optimality_weighting": False, "penalty_form": "weighted"}),
}
KEYS = ["bellman_error", "q_data", "q_ood_lse", "cql_penalty", "compensation", "k_mu", "k_policy", "k_data"]


def read_progress(run_root: Path) -> list[dict[str, float]]:
    """The train/ rows of the newest run under ``run_root``, one dict per log interval (empty if none)."""
    curves = train_curves(run_root, KEYS)
    return [
        {"step": step, **{k: curves[k][i] for k in KEYS if k in curves}}
        for i, step in enumerate(curves.get("step", []))
    ]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--minari-path", default=None, help="folder holding bench/... (e.g. ../shared/minari)"
    )
    parser.add_argument("--dataset", default="bench/hopper/medium-v0")
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--log-interval", type=int, default=500)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--logs", default="logs/penalty_diagnosis")
    parser.add_argument("--out", default="benchmarks/results/penalty_diagnosis.json")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    if args.minari_path:
        os.environ["MINARI_DATASETS_PATH"] = str(Path(args.minari_path).resolve())
    th.set_num_threads(args.threads)
    from rcql_sb3.experiment import run_training

    results = {}
    for variant in args.variants:
        algo, overrides = VARIANTS[variant]
        root = Path(args.logs) / variant
        rows = read_progress(root)
        if not rows or rows[-1]["step"] < args.steps:
            run_training(
                algo=algo,
                dataset=args.dataset,
                n_timesteps=args.steps,
                seed=args.seed,
                log_folder=str(root),
                hyperparams=dict(overrides),
                eval_freq=1000,
                eval_episodes=5,
                log_interval=args.log_interval,
                num_threads=args.threads,
                verbose=0,
            )
            rows = read_progress(root)
        results[variant] = {"algo": algo, "overrides": overrides, "rows": rows}
    commit = git_commit()  # the checkout of the rcql_sb3 that runs
    record = {
        "dataset": args.dataset,
        "steps": args.steps,
        "seed": args.seed,
        "commit": commit,
        "machine": machine_info(),
        "variants": results,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=2))
    print(f"{'variant':<20} {'step':>6} " + " ".join(f"{k:>13}" for k in KEYS))
    for variant, res in results.items():
        for row in res["rows"]:
            cells = " ".join(f"{row[k]:>13.3f}" if k in row else f"{'–':>13}" for k in KEYS)
            print(f"{variant:<20} {row['step']:>6} {cells}")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
