"""Offline → online fine-tuning (issue 18): does the offline start help, how deep is the dip at the switch?

On one dataset (default ``bench/hopper/medium-v0``), per seed:

- ``cql`` / ``rcql``: ``--offline-steps`` gradient steps offline (``zoo_configs/``, via ``rcql-train``'s
  ``run_training``), then ``--online-steps`` env steps of ``RCQL.finetune`` with the config's
  ``finetune:`` block (one gradient step per env step on half-offline, half-online batches);
- ``sac``: SB3's SAC (its defaults) from scratch for the same env steps.

Every run is evaluated every ``--eval-freq`` env steps with ``--eval-episodes`` episodes (D4RL-normalized
with the dataset's reference scores); env step 0 is the offline model's final evaluation (SAC: its
untrained policy). Each run writes ``<results>/<algo>__s<seed>.json`` (finished runs are skipped), and
the table of all result files is printed at the end (``--table-only`` prints it without running)::

    python benchmarks/bench_finetune.py --minari-path ../shared/minari

The offline phase checkpoints every ``--eval-freq`` gradient steps into ``<results>/checkpoints/``, the
online phase every ``--eval-freq`` env steps (into its ``finetune/``, with the online buffer and the
env's state), and a rerun resumes the run where it stopped: a stop loses at most the steps since the
last checkpoint. The model of every evaluation stays in the run folder under ``--logs``
(``rl_model_<N>_steps.zip``, the online ones in ``finetune/``), so that the curve's points can be
evaluated again with more episodes than the protocol's 5.

The change at the switch, per run: the first online evaluation minus the offline model's at the switch
(env step 0), and the lowest online score minus it (the deepest dip, biased low: the minimum of several
noisy evaluations); negative is a dip. SAC has no offline model, so no switch: its columns are "–".
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import torch as th

from rcql_sb3.experiment.records import git_commit, json_values, machine_info

ALGOS = ("cql", "rcql", "sac")


def scores_of(evaluations: Path) -> tuple[list[int], list[float], list[float]]:
    """(timesteps, mean normalized score, mean return) of an ``evaluations.npz``."""
    data = np.load(evaluations)
    return (
        data["timesteps"].tolist(),
        data["normalized_scores"].mean(axis=1).tolist(),
        data["results"].mean(axis=1).tolist(),
    )


def run_offline_online(algo: str, args: argparse.Namespace, seed: int) -> dict:
    """Offline training, then fine-tuning, through rcql-train's ``run_training``."""
    from rcql_sb3.experiment import parse_params, run_training

    result = run_training(
        algo=algo,
        dataset=args.dataset,
        n_timesteps=args.offline_steps,
        seed=seed,
        log_folder=str(Path(args.logs) / f"{algo}__s{seed}"),
        hyperparams=parse_params(args.hyperparams),
        conf_file=Path(args.zoo) / f"{algo}.yml" if args.zoo else None,
        eval_freq=args.eval_freq,
        eval_episodes=args.eval_episodes,
        device=args.device,
        verbose=0,
        checkpoint_dir=checkpoint_dir(args, algo, seed),
        checkpoint_freq=args.eval_freq,
        # the model of every evaluation, kept in the run folder (rl_model_<N>_steps.zip; online in
        # finetune/): a 5-episode evaluation swings by ±25 points on Hopper, so the curve's points can be
        # evaluated again with more episodes afterwards
        save_freq=args.eval_freq,
        finetune_steps=args.online_steps,
    )
    offline_t, offline_scores, offline_returns = scores_of(Path(result["evaluations_path"]))
    online_t, online_scores, online_returns = scores_of(Path(result["finetune"]["evaluations_path"]))
    return {
        "offline_curve": {"timesteps": offline_t, "normalized_scores": offline_scores},
        "env_steps": [0, *online_t],
        "normalized_scores": [offline_scores[-1], *online_scores],
        "mean_returns": [offline_returns[-1], *online_returns],
        "offline_train_time_s": result["train_time_s"],
        "online_train_time_s": result["finetune"]["train_time_s"],
        # steps over the whole offline phase, pre-training included (seconds of it: offline_pretrain_time_s)
        "offline_steps_per_second": result["steps_per_second"],
        "offline_pretrain_time_s": result["pretrain_time_s"],
        "online_steps_per_second": args.online_steps / result["finetune"]["train_time_s"],
        "resumed_from": result["resumed_from"],
        "online_resumed_from": result["finetune"]["resumed_from"],
        "stretches": result["stretches"],
        "hyperparams": json_values(result["hyperparams"]),
        "resolved_hyperparams": result["resolved_hyperparams"],
        "run_path": result["run_path"],
    }


def checkpoint_dir(args: argparse.Namespace, algo: str, seed: int) -> Path:
    """Where a run checkpoints, its online phase in ``finetune/`` (deleted once its record is written)."""
    return Path(args.results) / "checkpoints" / f"{algo}__s{seed}"


def run_sac(args: argparse.Namespace, seed: int) -> dict:
    """SB3's SAC from scratch in the dataset's env, evaluated like the fine-tuned runs."""
    from stable_baselines3 import SAC
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    from rcql_sb3.data import minari_dataset_info, open_minari, recover_env
    from rcql_sb3.evaluation import NormalizedEvalCallback, evaluate_model

    info = minari_dataset_info(open_minari(args.dataset))
    ref_min, ref_max = info.ref_min_score, info.ref_max_score
    log_path = Path(args.logs) / f"sac__s{seed}"
    log_path.mkdir(parents=True, exist_ok=True)
    model = SAC("MlpPolicy", recover_env(args.dataset), seed=seed, device=args.device, verbose=0)
    start_env = Monitor(recover_env(args.dataset))
    start_env.reset(seed=seed)
    start = evaluate_model(model, start_env, args.eval_episodes, ref_min_score=ref_min, ref_max_score=ref_max)
    eval_env = DummyVecEnv([lambda: Monitor(recover_env(args.dataset))])
    eval_env.seed(seed)
    callback = NormalizedEvalCallback(
        eval_env,
        ref_min_score=ref_min,
        ref_max_score=ref_max,
        n_eval_episodes=args.eval_episodes,
        eval_freq=args.eval_freq,
        log_path=str(log_path),
        verbose=0,
        evaluate_at_end=True,
    )
    began = time.perf_counter()
    model.learn(args.online_steps, callback=callback)
    online_time = time.perf_counter() - began
    online_t, online_scores, online_returns = scores_of(log_path / "evaluations.npz")
    import stable_baselines3

    return {
        "env_steps": [0, *online_t],
        "normalized_scores": [start["mean_normalized_score"], *online_scores],
        "mean_returns": [start["mean_return"], *online_returns],
        "online_train_time_s": online_time,
        "online_steps_per_second": args.online_steps / online_time,
        # SB3's SAC defaults, as it ran (the CQL/RCQL records keep their resolved values alike)
        "resolved_hyperparams": {
            "learning_rate": model.learning_rate,
            "batch_size": model.batch_size,
            "buffer_size": model.buffer_size,
            "learning_starts": model.learning_starts,
            "tau": model.tau,
            "gamma": model.gamma,
            "train_freq": str(model.train_freq),
            "gradient_steps": model.gradient_steps,
            "ent_coef": str(model.ent_coef),
            "net_arch": str(model.policy_kwargs.get("net_arch", "SB3 default: [256, 256]")),
        },
        "stable_baselines3": stable_baselines3.__version__,
    }


def summarise(record: dict) -> dict:
    """
    The score at the switch (env step 0), the change to the first online evaluation, the deepest dip
    (lowest online score minus the switch's, and where), the mean online score and the final one. SAC
    has no switch: its change and dip are None.
    """
    scores = record["normalized_scores"]
    online = scores[1:]
    low = int(np.argmin(online)) + 1
    switched = record["algo"] != "sac"
    return {
        "switch_score": scores[0],
        "first_change": float(online[0] - scores[0]) if switched else None,
        "dip": float(min(online) - scores[0]) if switched else None,
        "dip_env_step": record["env_steps"][low] if switched else None,
        "online_mean": float(np.mean(online)),
        "final_score": scores[-1],
    }


def find_run_folder(logs: Path, record: dict) -> Path | None:
    """
    The run folder of a CQL/RCQL record: its ``run_path``, or where that is not here (a record written
    before it was kept, or on another machine) the one run folder under ``<logs>/<algo>__s<seed>/<algo>/``;
    None when neither is.
    """
    if record.get("run_path") and Path(record["run_path"]).is_dir():
        return Path(record["run_path"])
    found = sorted((logs / f"{record['algo']}__s{record['seed']}" / record["algo"]).glob("*/finetune"))
    return found[0].parent if len(found) == 1 else None


def curve_models(folder: Path, record: dict) -> list[tuple[int, Path]]:
    """
    (env step online, model zip) of a run's curve that are on disk: the offline model at the switch
    (0), each evaluation's ``finetune/rl_model_<N>_steps.zip`` (kept since ``save_freq``), the final one.
    """
    from rcql_sb3.experiment.folder import task_name

    task = task_name(record["dataset"])
    models = [(0, folder / f"{task}.zip")]
    models += [(n, folder / "finetune" / f"rl_model_{n}_steps.zip") for n in record["env_steps"][1:-1]]
    models.append((record["env_steps"][-1], folder / "finetune" / f"{task}.zip"))
    return [(n, path) for n, path in models if path.is_file()]


def reevaluate_record(record: dict, folder: Path, episodes: int) -> dict:
    """
    The curve's models evaluated again with ``episodes`` deterministic episodes each, from fresh seeded
    starts (``reevaluate.py``'s): per env step the mean normalized score and its standard error.
    """
    from reevaluate import evaluate_model_zip  # a sibling script: benchmarks/ is on sys.path

    rows = []
    for n, path in curve_models(folder, record):
        print(f"{record['algo']}__s{record['seed']}: {episodes} episodes of {path}", flush=True)
        rows.append((n, evaluate_model_zip(path, episodes)))
    return {
        "episodes": episodes,
        "env_steps": [n for n, _ in rows],
        "means": [row["mean"] for _, row in rows],
        "sems": [row["sem"] for _, row in rows],
        # the share of episodes that hop to the time limit: on Hopper a score is mostly how many do
        "time_limit_shares": [row["time_limit_share"] for _, row in rows],
    }


def reevaluation_table(results: Path) -> list[str]:
    """
    Markdown table of the records' re-evaluations (:func:`reevaluate_record`), one row per run: the
    mean ± standard error at each env step evaluated again, and the final one minus the switch's.
    """
    records = [json.loads(p.read_text()) for p in sorted(results.glob("*__s*.json"))]
    records = [r for r in records if r.get("reevaluation")]
    if not records:
        return []
    steps = sorted({n for r in records for n in r["reevaluation"]["env_steps"]})
    header = ["run", "episodes", *(f"{s // 1000}k" if s >= 1000 else str(s) for s in steps)]
    header.append("final − switch")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for r in records:
        again = r["reevaluation"]
        at = {n: (m, e) for n, m, e in zip(again["env_steps"], again["means"], again["sems"], strict=True)}
        cells = [f"{at[n][0]:.1f} ± {at[n][1]:.1f}" if n in at else "–" for n in steps]
        last, first = at.get(r["env_steps"][-1]), at.get(0)
        change = "–"
        if last is not None and first is not None:
            change = f"{last[0] - first[0]:+.1f} ± {np.hypot(last[1], first[1]):.1f}"
        lines.append(
            f"| {r['algo']} seed {r['seed']} | {again['episodes']} | " + " | ".join(cells) + f" | {change} |"
        )
    return lines


def finetune_table(results: Path) -> list[str]:
    """
    Markdown table: mean ± std over seeds (one seed: its value) of every algorithm's curve, the change
    at the switch (to the first online evaluation, and to the lowest), the mean online score and the
    final one.
    """
    records = [json.loads(p.read_text()) for p in sorted(results.glob("*__s*.json"))]
    if not records:
        return []
    steps = records[0]["env_steps"]
    header = [
        "algo", "seeds", *(f"{s // 1000}k" if s >= 1000 else str(s) for s in steps),
        "first online − switch", "lowest − switch", "mean online", "final",
    ]  # fmt: skip
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]

    def cell(values: list[float | None]) -> str:
        if any(v is None for v in values):
            return "–"
        if len(values) == 1:  # one seed has no spread: a "± 0.0" would claim one
            return f"{values[0]:.1f}"
        return f"{np.mean(values):.1f} ± {np.std(values):.1f}"

    for algo in ALGOS:
        own = [r for r in records if r["algo"] == algo and r["env_steps"] == steps]
        if not own:
            continue
        curves = np.array([r["normalized_scores"] for r in own])
        summaries = [summarise(r) for r in own]  # from the curve: records of older runs alike
        cells = [cell(list(column)) for column in curves.T]
        cells += [
            cell([s[k] for s in summaries]) for k in ("first_change", "dip", "online_mean", "final_score")
        ]
        lines.append(f"| {algo} | {len(own)} | " + " | ".join(cells) + " |")
    other = sorted(f"{r['algo']}__s{r['seed']}" for r in records if r["env_steps"] != steps)
    if other:  # another protocol: a table of their own, not averaged in here
        lines += ["", f"Not in this table (evaluated at other env steps): {', '.join(other)}."]
    return lines


def print_table(results: Path) -> None:
    """Print :func:`finetune_table` of the result files."""
    lines = finetune_table(results)
    print("\n".join(lines) if lines else f"no results in {results}")


def reevaluate_all(results: Path, logs: Path, episodes: int, threads: int) -> None:
    """``--reevaluate``: each finished CQL/RCQL record whose run folder is here, evaluated again."""
    th.set_num_threads(threads)
    for path in sorted(results.glob("*__s*.json")):
        record = json.loads(path.read_text())
        if record["algo"] == "sac":
            continue  # no models kept: SAC from scratch saved none
        old = record.get("reevaluation") or {}
        folder = find_run_folder(logs, record)
        if folder is None:
            print(f"{path.name}: no run folder under {logs} (kept: {bool(old)})")
            continue
        found = [n for n, _ in curve_models(folder, record)]
        if old.get("episodes") == episodes and old.get("env_steps") == found:
            continue  # done before
        record["reevaluation"] = reevaluate_record(record, folder, episodes)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(record, indent=2))
        tmp.replace(path)
    lines = reevaluation_table(results)
    print("\n".join(lines) if lines else f"no re-evaluated runs in {results}")


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--minari-path", default=None, help="folder holding bench/... (e.g. ../shared/minari)"
    )
    parser.add_argument("--dataset", default="bench/hopper/medium-v0")
    parser.add_argument(
        "--offline-steps", type=int, default=10_000, help="offline gradient steps (CQL, RCQL)"
    )
    parser.add_argument("--online-steps", type=int, default=20_000, help="env steps online (all three)")
    parser.add_argument("--eval-freq", type=int, default=2_000, help="evaluate every this many steps")
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), choices=ALGOS)
    parser.add_argument(
        "-params",
        "--hyperparams",
        nargs="+",
        default=None,
        metavar="KEY:VALUE",
        help="overrides of the zoo_configs entry for cql and rcql (e.g. for a smoke run)",
    )
    parser.add_argument("--results", default="benchmarks/results/finetune")
    parser.add_argument(
        "--zoo", default=None, help="folder of the <algo>.yml configs (default: the package's zoo_configs/)"
    )
    parser.add_argument("--logs", default="logs/bench_finetune")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (one run per core)")
    parser.add_argument("--table-only", action="store_true", help="print the table of the result files")
    parser.add_argument(
        "--reevaluate",
        type=int,
        default=None,
        metavar="EPISODES",
        help="instead of running: evaluate the finished CQL/RCQL runs' curve models again (those in "
        "--logs), EPISODES each, into their records",
    )
    args = parser.parse_args()
    if args.reevaluate is not None and args.reevaluate < 2:
        parser.error(f"--reevaluate {args.reevaluate}: at least 2 episodes (a standard error needs two)")
    if args.minari_path:
        os.environ["MINARI_DATASETS_PATH"] = str(Path(args.minari_path).resolve())
    results = Path(args.results)
    if args.table_only:
        print_table(results)
        return
    if args.reevaluate is not None:
        reevaluate_all(results, Path(args.logs), args.reevaluate, args.threads)
        return
    th.set_num_threads(args.threads)
    results.mkdir(parents=True, exist_ok=True)
    commit = git_commit()  # the checkout of the rcql_sb3 that runs
    machine = machine_info()
    for seed in args.seeds:
        for algo in args.algos:
            path = results / f"{algo}__s{seed}.json"
            if path.exists():
                print(f"{path.name}: done before, skipped")
                continue
            began = time.time()
            record = run_sac(args, seed) if algo == "sac" else run_offline_online(algo, args, seed)
            record.update(
                algo=algo,
                dataset=args.dataset,
                seed=seed,
                offline_steps=0 if algo == "sac" else args.offline_steps,
                online_steps=args.online_steps,
                eval_freq=args.eval_freq,
                eval_episodes=args.eval_episodes,
                overrides=args.hyperparams,
                wall_time_s=time.time() - began,
                commit=commit,
                machine=machine,
            )
            record["summary"] = summarise(record)
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(record, indent=2))
            tmp.replace(path)
            shutil.rmtree(checkpoint_dir(args, algo, seed), ignore_errors=True)  # the record holds it now
            s = record["summary"]
            dip = "" if s["dip"] is None else f", dip {s['dip']:.1f} at {s['dip_env_step']}"
            print(
                f"{path.name}: switch {s['switch_score']:.1f}{dip}, mean online {s['online_mean']:.1f}, "
                f"final {s['final_score']:.1f} ({record['wall_time_s']:.0f} s)"
            )
    print_table(results)


if __name__ == "__main__":
    from rcql_sb3.stop_signal import run_stoppable

    # SIGUSR1 (campaign.py --stop): either phase checkpoints its next step and stops
    run_stoppable(main)
