r"""Table-1-style quality grid: BC, CQL and RCQL (plus two ablations and RCQL in bf16) on the shared datasets.

One protocol for every run: the same gradient-step budget, evaluation every budget/10 steps with 10
episodes, the same networks, hyperparameters from ``zoo_configs/``. Each (algorithm, dataset, seed)
run writes ``<results>/<algo>__<task>__s<seed>.json`` as soon as it finishes; finished runs are
skipped, so the grid fills over several sessions:

    nohup python benchmarks/run_quality.py --minari-path ../shared/minari &

Every run also writes a resumable checkpoint (``rcql_sb3.checkpoint``) every ``--checkpoint-freq``
gradient steps into ``<results>/checkpoints/<run>/`` (git-ignored; only the newest is kept, and it is
deleted once the run's record is written). Rerunning the runner resumes every unfinished run from its
checkpoint with the same result as a run never stopped, so a stop loses at most the steps since the
last checkpoint, and none when it is SIGUSR1 (the run then checkpoints the step it is at and exits;
``campaign.py --stop`` sends it). To carry unfinished runs to a fresh checkout, commit the checkpoints:
``git add -f -A <results>/checkpoints``.

The 100k-step comparison (issue 14), one runner per core:

    nohup python benchmarks/run_quality.py --minari-path ../shared/minari --budget 100000 \
        --eval-freq 5000 --checkpoint-freq 5000 --precision fp32 --compile --results benchmarks/results/long \
        --tasks bench/hopper/medium-v0 bench/hopper/random-v0 --algos cql rcql rcql-untuned bc &

(``benchmarks/campaign.py`` runs it so, one worker per core. fp32: on a CPU without AVX-512-bf16, as
this round's, bf16 is emulated and much slower, FINDINGS section 7; the bf16 twin of issue 15 is
``--algos rcql-bf16 --tasks bench/hopper/medium-v0 --seeds 0``, which keeps its bf16.)

``python benchmarks/make_results.py`` turns the result files into ``benchmarks/RESULTS.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
import traceback
from pathlib import Path

try:
    import fcntl
except ImportError:  # Windows: takeovers are not serialised
    fcntl = None

import numpy as np
import torch as th

from rcql_sb3.experiment.algos import constructor_defaults
from rcql_sb3.experiment.process import process_token, token_alive
from rcql_sb3.experiment.records import episode_ends, git_commit, json_values, machine_info

# random-v0 is D4RL's recipe (an untrained SAC policy); uniform-v0 the uniform-action tier that was
# random-v0 before 2026-12-14 (the results made on it then are relabelled uniform-v0). On uniform
# data π_β = ρ, so k ≈ 0 at C = ρ and RCQL is nearly unpenalised SAC: a stress case.
TASKS = [
    "bench/hopper/uniform-v0",
    "bench/hopper/random-v0",
    "bench/hopper/medium-v0",
    "bench/hopper/medium-expert-v0",
    "bench/hopper/expert-v0",
    "bench/halfcheetah/uniform-v0",
    "bench/halfcheetah/random-v0",
    "bench/halfcheetah/medium-v0",
    "bench/halfcheetah/medium-expert-v0",
    "bench/halfcheetah/expert-v0",
]
ABLATION_TASKS = ["bench/hopper/uniform-v0", "bench/hopper/random-v0", "bench/hopper/medium-v0"]
# issue #6: bf16 autocast is compared with fp32 RCQL on these two
PRECISION_TASKS = ["bench/hopper/medium-v0", "bench/halfcheetah/medium-v0"]
# name -> (zoo_configs algorithm, hyperparameter overrides)
ALGOS = {
    "bc": ("bc", {}),
    "cql": ("cql", {}),
    "rcql": ("rcql", {}),
    "rcql-relax-only": ("rcql", {"optimality_weighting": False}),
    "rcql-weight-only": ("rcql", {"relaxation": False}),
    "rcql-bf16": ("rcql", {"precision": "bf16"}),
    # the zoo config's `default` entry, whatever the dataset's own (tuned) entry says
    "rcql-untuned": ("rcql", {"config_key": "default"}),
    # CQL's default eta = 5: is a diverging critic under the tuned eta what CQL does on the data?
    "cql-untuned": ("cql", {"config_key": "default"}),
}
RESTRICTED = {
    "rcql-relax-only": ABLATION_TASKS,
    "rcql-weight-only": ABLATION_TASKS,
    "rcql-bf16": PRECISION_TASKS,
}
MAIN_ALGOS = ["cql", "rcql", "bc"]


def lock_holder_alive(lock: Path) -> bool:
    """:return: whether ``lock`` exists and names a live process of this machine and boot."""
    try:
        return bool(token_alive(lock.read_text()))
    except OSError:
        return False


def claim(lock: Path) -> bool:
    """
    Claim a run for this process: several runners can share one results folder. A lock left by a
    runner that is no longer alive (killed, or a session that ended) is taken over.

    Two runners that find the same stale lock at once would both take it over, and a reader could
    see a lock created but not yet written (so, stale): the look and the write are one step under an
    exclusive ``flock`` of the folder's ``.lock.guard`` (where ``fcntl`` exists), and the lock is
    written whole (a complete file renamed into place).

    :return: whether this process now holds the lock
    """
    with open(lock.parent / ".lock.guard", "a") as guard:
        if fcntl is not None:
            fcntl.flock(guard, fcntl.LOCK_EX)  # released when the file is closed
        if lock_holder_alive(lock):
            return False
        partial = lock.with_suffix(f"{lock.suffix}.{os.getpid()}")
        partial.write_text(process_token() + "\n")
        partial.replace(lock)
        return True


def task_slug(task: str) -> str:
    return task.split("/", 1)[-1].replace("/", "-")


def grid(seeds: list[int], tasks: list[str], algos: list[str] | None = None) -> list[tuple[str, str, int]]:
    """
    Runs in the order they are worth having: seed-major, hopper first, the main algorithms first.

    :param seeds: the seeds
    :param tasks: the datasets
    :param algos: the algorithms; None: the main ones and the RESTRICTED ones, the latter on their own
        tasks only (an algorithm named here runs on every task given)
    """
    restrict = algos is None
    algos = [*MAIN_ALGOS, *RESTRICTED] if algos is None else algos
    runs = []
    for seed in seeds:
        for task in tasks:
            for algo in algos:
                if restrict and algo in RESTRICTED and task not in RESTRICTED[algo]:
                    continue
                runs.append((algo, task, seed))
    return runs


def monte_carlo_returns(
    rewards: np.ndarray, terminations: np.ndarray, next_indices: np.ndarray, gamma: float
):
    """Discounted return-to-go of every transition within its episode (truncated ends not bootstrapped)."""
    returns = np.zeros(len(rewards), dtype=np.float64)
    for i in range(len(rewards) - 1, -1, -1):
        nxt = next_indices[i]
        future = returns[nxt] if (nxt >= 0 and not terminations[i]) else 0.0
        returns[i] = rewards[i] + gamma * future
    return returns


def diagnostics(model_path: str, algo: str, task: str, n_samples: int = 20_000) -> dict:
    """Q on data vs Monte-Carlo returns of the dataset, and RCQL's k and weights at the end."""
    from rcql_sb3 import RCQL
    from rcql_sb3.data import load_dataset

    if algo == "bc":
        return {}
    data = load_dataset(task)
    model = RCQL.load(model_path, device="cpu", dataset=data)
    buffer = model.replay_buffer
    rng = np.random.default_rng(0)
    idx = th.as_tensor(rng.choice(buffer.size(), size=min(n_samples, buffer.size()), replace=False))
    batch = buffer.get_samples(idx)
    with th.no_grad():
        q = model.critic.q_all(batch.observations, batch.actions).min(dim=0).values.squeeze(-1).numpy()
        k = model.relaxation_factor(batch.observations, batch.actions.unsqueeze(1)).squeeze(-1).numpy()
        mean, log_std, _ = model.actor.get_action_dist_params(batch.observations)
        pi_actions = th.tanh(mean).unsqueeze(1)
        k_pi = model.relaxation_factor(batch.observations, pi_actions).squeeze(-1).numpy()
        q_pi = (
            model.critic.q_all(batch.observations, pi_actions.squeeze(1))
            .min(dim=0)
            .values.squeeze(-1)
            .numpy()
        )
    mc = monte_carlo_returns(data.rewards, data.terminations, data.next_indices, model.gamma)[idx.numpy()]
    out = {
        "q_data_mean": float(q.mean()),
        "q_policy_mean": float(q_pi.mean()),
        "mc_return_mean": float(mc.mean()),
        "q_minus_mc_mean": float((q - mc).mean()),
        "k_data_mean": float(k.mean()),
        "k_policy_mean": float(k_pi.mean()),
    }
    if model.optimality_weighting:
        model.refresh_stored_q()  # w from the final target critics, as the next refit would set it
        w = buffer.weights if isinstance(buffer.weights, np.ndarray) else buffer.weights.cpu().numpy()
        w = np.asarray(w).reshape(-1)
        out.update(weight_mean=float(w.mean()), weight_max=float(w.max()), weight_std=float(w.std()))
    return out


TRAIN_CURVE_KEYS = ["bellman_error", "q_data", "k_mu", "k_policy", "k_data", "weight_max", "behavior_nll"]


def train_curves(run_path: str | Path, keys: list[str] = TRAIN_CURVE_KEYS) -> dict[str, list[float]]:
    """
    The logged train/ statistics of a run (one value per log interval) from the newest progress.csv
    under ``run_path``: ``{"step": [...], key: [...]}`` for each of ``keys`` that was logged.
    """
    import csv

    files = sorted(Path(run_path).glob("**/progress.csv"), key=lambda p: p.stat().st_mtime)
    if not files:
        return {}
    curves: dict[str, list[float]] = {"step": []}
    for row in csv.DictReader(files[-1].open()):
        if not row.get("train/critic_loss"):
            continue
        curves["step"].append(int(float(row["time/total_timesteps"])))
        for key in keys:
            if row.get(f"train/{key}"):
                curves.setdefault(key, []).append(float(row[f"train/{key}"]))
    return curves if curves["step"] else {}


def run_one(
    algo: str,
    task: str,
    seed: int,
    budget: int,
    out_dir: Path,
    log_dir: Path,
    device: str,
    eval_freq: int | None = None,
    precision: str | None = None,
    checkpoint_dir: Path | None = None,
    checkpoint_freq: int = 10_000,
    compile: bool = False,
    zoo: Path | None = None,
) -> dict:
    from rcql_sb3.experiment import resolve_hyperparams, run_training

    conf_algo, overrides = ALGOS[algo]
    conf_file = None if zoo is None else Path(zoo) / f"{conf_algo}.yml"
    overrides = dict(overrides)
    if "config_key" in overrides:  # every value of another entry of the config file
        _, entry = resolve_hyperparams(conf_algo, overrides.pop("config_key"), conf_file=conf_file)
        # ... and nothing of the task's own entry: a key only it sets (e.g. a tuned one the other
        # entry leaves to the class) gets the class's default
        _, own = resolve_hyperparams(conf_algo, task, conf_file=conf_file)
        defaults = constructor_defaults("bc" if conf_algo == "bc" else "rcql")
        unset = {k: defaults[k] for k in own if k not in entry and k in defaults}
        overrides = {**unset, **entry, **overrides}
        overrides.pop("n_timesteps", None)
    # --precision for every CQL/RCQL run but those named for their precision (rcql-bf16)
    if precision is not None and conf_algo != "bc" and "precision" not in ALGOS[algo][1]:
        overrides["precision"] = precision
    if compile and conf_algo != "bc":  # the same updates (tests/test_compile.py), a faster step
        overrides["compile"] = True
    start = time.time()
    result = run_training(
        algo=conf_algo,
        dataset=task,
        n_timesteps=budget,
        seed=seed,
        log_folder=str(log_dir / algo),
        hyperparams=overrides,
        conf_file=conf_file,
        eval_freq=eval_freq or max(1, budget // 10),
        eval_episodes=10,
        device=device,
        verbose=0,
        checkpoint_dir=checkpoint_dir,
        checkpoint_freq=checkpoint_freq,
    )
    evaluations = np.load(result["evaluations_path"])
    scores = evaluations["normalized_scores"].mean(axis=1) if "normalized_scores" in evaluations else None
    record = {
        "algo": algo,
        "config": conf_algo,
        "overrides": overrides,
        "task": task,
        "seed": seed,
        "budget": budget,
        "timesteps": evaluations["timesteps"].tolist(),
        "mean_returns": evaluations["results"].mean(axis=1).tolist(),
        "normalized_scores": scores.tolist() if scores is not None else None,
        "final_score": float(scores[-1]) if scores is not None else None,
        "last3_score": float(np.mean(scores[-3:])) if scores is not None else None,
        "hyperparams": json_values(result["hyperparams"]),
        "resolved_hyperparams": result["resolved_hyperparams"],
        "train_time_s": result["train_time_s"],
        "wall_time_s": time.time() - start,
        "steps_per_second": result["steps_per_second"],
        # train time and steps/s add up every stretch of a resumed run (wall_time_s is the last one's)
        "resumed_from": result["resumed_from"],
        "stretches": result.get("stretches"),
        "eval_freq": eval_freq or max(1, budget // 10),
        "eval_episodes": 10,
        "checkpoint_freq": checkpoint_freq if checkpoint_dir is not None else None,
        "run_path": str(result["run_path"]),
    }
    record.update(episode_ends(evaluations))
    record["train_curves"] = train_curves(result["run_path"])
    try:
        record["diagnostics"] = diagnostics(result["model_path"], conf_algo, task)
    except Exception as exc:  # diagnostics must never lose a finished run
        record["diagnostics_error"] = repr(exc)
    return record


def backfill(results: Path) -> None:
    """Add train_curves and diagnostics to finished result files that lack them, from their run folders."""
    from rcql_sb3.experiment import run_failure

    for path in sorted(results.glob("*.json")):
        record = json.loads(path.read_text())
        run_path = Path(record.get("run_path", ""))
        if not run_path.exists():
            continue
        if run_failure(run_path) is not None:
            print(f"{path.name}: skipping {run_path}: it failed ({run_failure(run_path)})")
            continue
        changed = []
        npz = run_path / "evaluations.npz"
        if "mean_episode_lengths" not in record and npz.is_file():
            with np.load(npz) as evaluations:
                record.update(episode_ends(evaluations))
            changed.append("episode ends")
        if "train_curves" not in record:
            record["train_curves"] = train_curves(run_path)
            changed.append("train_curves")
        models = [p for p in run_path.glob("*.zip") if p.name != "best_model.zip"]
        if record["algo"] != "bc" and not record.get("diagnostics") and models:
            try:
                record["diagnostics"] = diagnostics(str(models[0]), record["config"], record["task"])
                record.pop("diagnostics_error", None)
                changed.append("diagnostics")
            except Exception as exc:
                print(f"{path.name}: diagnostics failed: {exc!r}")
        if changed:
            path.write_text(json.dumps(record, indent=2))
            print(f"backfilled {path.name}: {', '.join(changed)}")


def finished_budget(path: Path) -> str:
    """The budget of a finished run's record, as a skip line says it."""
    try:
        return f"{int(json.loads(path.read_text())['budget']):,}"
    except (OSError, ValueError, KeyError, TypeError):
        return "?"


def check_minari_path(parser: argparse.ArgumentParser, minari_path: str | None) -> None:
    """Refuse a ``--minari-path`` that is not a folder (this script's and ``campaign.py``'s)."""
    if minari_path and not Path(minari_path).is_dir():
        parser.error(f"--minari-path {minari_path} is not a folder: name the one that holds bench/...")


def check_arguments(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """
    Refuse, before the first run, what would fail later: a ``--tasks`` id that is not a local dataset
    (a typo in the last of several ids would show hours in), and a ``--results`` folder whose records
    are of another budget (their cells would count as done).
    """
    from rcql_sb3.data.minari_io import open_minari

    for task in args.tasks:
        try:
            open_minari(task)  # the metadata only
        except (FileNotFoundError, ValueError) as e:
            parser.error(f"--tasks {task}: {e}")
    budgets = {finished_budget(p) for p in Path(args.results).glob("*.json")} - {"?"}
    if budgets and budgets != {f"{args.budget:,}"}:
        parser.error(
            f"--results {args.results} holds records of {', '.join(sorted(budgets))} steps, not --budget "
            f"{args.budget:,}: its cells would count as done; give this budget a folder of its own"
        )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--minari-path", default=None, help="folder holding bench/... (e.g. ../shared/minari)"
    )
    parser.add_argument(
        "--budget", type=int, default=10_000, help="gradient steps per run (the protocol: 10,000)"
    )
    parser.add_argument(
        "--eval-freq",
        type=int,
        default=None,
        help="evaluate every this many gradient steps (default: budget/10; the 100k protocol: 5000)",
    )
    parser.add_argument(
        "--precision", choices=["fp32", "bf16"], default=None, help="precision of every CQL/RCQL run"
    )
    parser.add_argument(
        "--compile",
        action="store_true",
        help="CQL/RCQL runs with compile=True (the compiled step: same updates, 1.1-1.3x faster on CPU)",
    )
    parser.add_argument(
        "--checkpoint-freq", type=int, default=10_000, help="gradient steps between resumable checkpoints"
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1], help="default: 0 1")
    parser.add_argument(
        "--tasks", nargs="+", default=TASKS, help="Minari dataset ids (default: every bench tier)"
    )
    parser.add_argument(
        "--algos",
        nargs="+",
        default=None,
        choices=list(ALGOS),
        help=f"default: {' '.join([*MAIN_ALGOS, *RESTRICTED])}, the last {len(RESTRICTED)} on their own "
        "tasks only; an algorithm named here runs on every --tasks dataset",
    )
    parser.add_argument(
        "--results",
        default="benchmarks/results/quality",
        help="folder of the run records, one per (algorithm, dataset, seed); a cell with a record there "
        "is done, whatever its budget: give another budget its own folder (default: %(default)s)",
    )
    parser.add_argument(
        "--zoo",
        default=None,
        help="folder of the <algo>.yml configs (default: the package's zoo_configs/; a worker running a "
        "frozen checkout reads the tuned values written into the main one)",
    )
    parser.add_argument("--logs", default="logs/benchmarks")
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads per run (one run per core beats two threads per run)",
    )
    parser.add_argument("--max-runs", type=int, default=None, help="stop after this many new runs")
    parser.add_argument(
        "--ray", action="store_true", help='run the grid as Ray tasks (pip install "rcql-sb3[ray]")'
    )
    parser.add_argument(
        "--ray-address",
        default=None,
        help="join this Ray cluster (implies --ray; default: RAY_ADDRESS, else local)",
    )
    parser.add_argument("--cpus-per-run", type=float, default=1.0, help="with --ray: CPUs reserved per run")
    parser.add_argument(
        "--backfill",
        action="store_true",
        help="add train_curves and diagnostics to finished result files that lack them "
        "(from their run folders), then exit",
    )
    args = parser.parse_args()
    check_minari_path(parser, args.minari_path)
    if args.minari_path:
        os.environ["MINARI_DATASETS_PATH"] = str(Path(args.minari_path).resolve())
    if args.backfill:
        backfill(Path(args.results))
        return
    check_arguments(parser, args)
    th.set_num_threads(args.threads)
    out_dir = Path(args.results)
    out_dir.mkdir(parents=True, exist_ok=True)
    machine = machine_info()
    commit = git_commit()  # the checkout of the rcql_sb3 that runs
    if args.ray or args.ray_address:
        from rcql_sb3.experiment.runner import RayRun, print_report, run_on_ray

        runs = []
        for algo, task, seed in grid(args.seeds, args.tasks, args.algos):
            name = f"{algo}__{task_slug(task)}__s{seed}"
            # absolute paths (workers may run elsewhere); one log folder per run, so that concurrent
            # seeds of one task never race for the same <task>_<N> run folder
            kwargs = dict(
                algo=algo,
                task=task,
                seed=seed,
                budget=args.budget,
                out_dir=out_dir.resolve(),
                log_dir=(Path(args.logs) / name).resolve(),
                device=args.device,
                eval_freq=args.eval_freq,
                precision=args.precision,
                checkpoint_dir=(out_dir / "checkpoints" / name).resolve(),
                checkpoint_freq=args.checkpoint_freq,
                compile=args.compile,
                zoo=Path(args.zoo).resolve() if args.zoo else None,
            )
            runs.append(RayRun(name, kwargs))
        report = run_on_ray(
            run_one,
            runs,
            out_dir,
            ray_address=args.ray_address,
            cpus_per_run=args.cpus_per_run,
            extra={"commit": commit},
            max_runs=args.max_runs,
        )
        print_report(report, len(runs))
        raise SystemExit(1 if report.failed else 0)
    done = failed = 0
    for algo, task, seed in grid(args.seeds, args.tasks, args.algos):
        path = out_dir / f"{algo}__{task_slug(task)}__s{seed}.json"
        if path.exists():
            print(f"skipping {path.stem}: done ({finished_budget(path)} steps) in {path}", flush=True)
            continue
        if args.max_runs is not None and done >= args.max_runs:
            break
        lock = path.with_suffix(".lock")
        if not claim(lock):
            print(f"skipping {path.stem}: claimed by the live runner in {lock}", flush=True)
            continue
        if path.exists():  # finished by another runner between the check above and the claim
            lock.unlink(missing_ok=True)
            continue
        checkpoint_dir = out_dir / "checkpoints" / path.stem
        print(f"[{time.strftime('%H:%M:%S')}] {algo} {task} seed {seed} budget {args.budget}", flush=True)
        try:
            record = run_one(
                algo,
                task,
                seed,
                args.budget,
                out_dir,
                Path(args.logs),
                args.device,
                args.eval_freq,
                args.precision,
                checkpoint_dir,
                args.checkpoint_freq,
                args.compile,
                Path(args.zoo) if args.zoo else None,
            )
        except Exception:
            # a failed run is reported and retried next time; the others go on
            (out_dir / f"{path.stem}.failed.txt").write_text(traceback.format_exc())
            print(traceback.format_exc(), flush=True)
            lock.unlink(missing_ok=True)
            failed += 1
            continue
        record.update(machine=machine, commit=commit)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(record, indent=2))
        tmp.replace(path)
        (out_dir / f"{path.stem}.failed.txt").unlink(missing_ok=True)
        shutil.rmtree(checkpoint_dir, ignore_errors=True)  # the record holds the finished run now
        lock.unlink(missing_ok=True)
        done += 1
        print(
            f"    final {record['final_score']:.1f}  last3 {record['last3_score']:.1f}  "
            f"{record['steps_per_second']:.1f} steps/s",
            flush=True,
        )
    if failed:  # a caller (benchmarks/campaign.py) must see it: the grid's other runs went on
        raise SystemExit(f"{failed} run(s) failed: see {out_dir}/*.failed.txt")


if __name__ == "__main__":
    # --compile: inductor builds its kernels in a pool of one process per core by default, which would
    # take the other run's core for the length of the compile
    os.environ.setdefault("TORCHINDUCTOR_COMPILE_THREADS", "1")
    from rcql_sb3.stop_signal import run_stoppable

    # SIGUSR1 (campaign.py --stop): the run checkpoints its next step and stops, losing none
    run_stoppable(main)
