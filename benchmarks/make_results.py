"""Generate ``benchmarks/RESULTS.md`` and learning-curve PNGs from the quality result files.

python benchmarks/make_results.py [--results benchmarks/results/quality] [--out benchmarks/RESULTS.md]

Besides the 10k-step grid (``--results``) it reports the 100k-step comparison
(``--long-results benchmarks/results/long``, its curves in ``plots/long-<dataset>.png``) and the tuning
studies of ``benchmarks/run_tuning.py`` (``--tuning benchmarks/results/tuning/studies.db``), when present.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from collections.abc import Collection
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent

# Behavior data's own normalized score (../shared/BENCH.md: mean return of the dataset's episodes).
BEHAVIOR_SCORE = {
    "bench/hopper/uniform-v0": 1.2,
    "bench/hopper/random-v0": 1.0,
    "bench/hopper/medium-v0": 47.8,
    "bench/hopper/expert-v0": 100.2,
    "bench/hopper/medium-expert-v0": 64.8,
    "bench/halfcheetah/uniform-v0": 0.0,
    "bench/halfcheetah/random-v0": -0.5,
    "bench/halfcheetah/medium-v0": 46.3,
    "bench/halfcheetah/expert-v0": 93.8,
    "bench/halfcheetah/medium-expert-v0": 69.8,
}
ALGO_ORDER = [
    "bc",
    "cql",
    "cql-untuned",
    "rcql",
    "rcql-untuned",
    "rcql-relax-only",
    "rcql-weight-only",
    "rcql-bf16",
]
# RCQL − CQL of at least this many normalized points, in every seed, counts as "RCQL beats CQL" (issue 14)
MARGIN = 10.0
SEEDS_FOR_VERDICT = 2  # issue 14: both seeds must agree
THESIS = {  # Table 1 of the thesis (D4RL v2, 1M steps): CQL reprod. and RCQL
    "hopper/random": (5.3, 31.3),
    "hopper/medium": (61.9, 100.3),
    "hopper/medium-expert": (96.9, 112.8),
    "hopper/expert": (106.5, 113.2),
    "halfcheetah/random": (31.3, 35.6),
    "halfcheetah/medium": (46.9, 66.7),
    "halfcheetah/medium-expert": (95.0, 95.7),
    "halfcheetah/expert": (97.3, 106.6),
}


def shown(path: Path) -> str:
    """A path as the report names it: from the checkout's root when inside it (no machine's own path)."""
    try:
        return str(Path(path).resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def load(results: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted(results.glob("*.json"))]


def optional(value: float | None, spec: str) -> str:
    """``value`` formatted by ``spec``, or "–" where an older record lacks it."""
    return "–" if value is None else format(value, spec)


def fmt(values: list[float]) -> str:
    if not values:
        return "–"
    arr = np.asarray(values, dtype=float)
    return f"{arr.mean():.1f} ± {arr.std():.1f} (n={len(arr)})"


def plot_curves(
    task: str, runs: list[dict], out: Path, spread: str = "std", title: str | None = None
) -> None:
    """
    One learning-curve figure of a dataset: mean normalized score per algorithm over its seeds.

    :param spread: the band around the mean: ``std`` (±1 std over seeds) or ``range`` (min to max)
    :param title: the figure's title (default: the dataset)
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    by_algo = defaultdict(list)
    for r in runs:
        by_algo[r["algo"]].append(r)
    for algo in [a for a in ALGO_ORDER if a in by_algo]:
        curves = [np.asarray(r["normalized_scores"]) for r in by_algo[algo]]
        length = min(len(c) for c in curves)
        steps = np.asarray(by_algo[algo][0]["timesteps"][:length])
        stacked = np.stack([c[:length] for c in curves])
        mean, std = stacked.mean(0), stacked.std(0)
        low, high = (stacked.min(0), stacked.max(0)) if spread == "range" else (mean - std, mean + std)
        ax.plot(steps, mean, label=f"{algo} (n={len(curves)})")
        ax.fill_between(steps, low, high, alpha=0.2)
    ax.axhline(BEHAVIOR_SCORE.get(task, np.nan), color="gray", ls="--", label="behavior data")
    ax.set_xlabel("gradient steps")
    ax.set_ylabel("D4RL normalized score")
    ax.set_title(title or task)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=100)
    plt.close(fig)


def training_statistics(runs: list[dict]) -> list[str]:
    """Bellman error and Q on data over each run (from its logged train/ statistics)."""
    rows = [r for r in runs if r.get("train_curves", {}).get("bellman_error")]
    if not rows:
        return []
    lines = [
        "",
        "## Critic statistics during training (per run)",
        "",
        "train/bellman_error (mean squared TD error on the batch, unweighted) and train/q_data at the first,",
        "middle and last log interval; k_mu is E_p[k] of the compensation term, w max the largest weight.",
        "",
        "| dataset | algo | seed | Bellman error | Q data | k_mu (last) | w max (last) |",
        "|---|---|---|---|---|---|---|",
    ]

    def three(values: list[float]) -> str:
        picks = [values[0], values[len(values) // 2], values[-1]]
        return " → ".join(f"{v:.1f}" for v in picks)

    for r in sorted(rows, key=lambda r: (r["task"], r["algo"], r["seed"])):
        c = r["train_curves"]
        k_mu = f"{c['k_mu'][-1]:.2f}" if c.get("k_mu") else "–"
        w_max = f"{c['weight_max'][-1]:.1f}" if c.get("weight_max") else "–"
        lines.append(
            f"| {r['task']} | {r['algo']} | {r['seed']} | {three(c['bellman_error'])} | "
            f"{three(c['q_data'])} | {k_mu} | {w_max} |"
        )
    return lines


def precision_comparison(table: dict) -> list[str]:
    """bf16 autocast vs fp32 RCQL on the same datasets and budget (issue #6)."""
    tasks = [t for t in table if "rcql-bf16" in table[t]]
    if not tasks:
        return []
    lines = [
        "",
        "## bf16 vs fp32 (RCQL, same protocol)",
        "",
        "| dataset | rcql fp32 final | rcql bf16 final | fp32 last-3 | bf16 last-3 |",
        "|---|---|---|---|---|",
    ]
    for task in sorted(tasks):
        fp32, bf16 = table[task].get("rcql", {}), table[task]["rcql-bf16"]
        lines.append(
            f"| {task} | {fmt(fp32.get('final', []))} | {fmt(bf16['final'])} | "
            f"{fmt(fp32.get('last3', []))} | {fmt(bf16['last3'])} |"
        )
    return lines


def hyperparameters(runs: list[dict], algos: list[str]) -> list[str]:
    """Hyperparameters per algorithm as the runs recorded them.

    A value set per dataset in ``zoo_configs/`` (e.g. ``relax_log_c`` on expert data) is listed with the
    datasets it applies to; a value that differs between runs of the same algorithm *and dataset* is
    flagged, since those runs did not follow one protocol.
    """
    lines = [
        "",
        "## Hyperparameters (as recorded by each run)",
        "",
        "A value given with datasets in brackets is set per dataset in `zoo_configs/`; one marked *mixed*",
        "differs between runs of the same algorithm on the same dataset; a missing key was the code's default.",
        "",
        "| algo | hyperparameters |",
        "|---|---|",
    ]
    for algo in algos:
        own = [r for r in runs if r["algo"] == algo]
        keys = sorted({k for r in own for k in r.get("hyperparams", {})} - {"n_timesteps"})
        cells = []
        for key in keys:
            per_task: dict[str, set[str]] = defaultdict(set)
            for r in own:
                per_task[r["task"]].add(str(r.get("hyperparams", {}).get(key, "default")))
            mixed = sorted(t for t, vals in per_task.items() if len(vals) > 1)
            if mixed:
                values = sorted(set().union(*per_task.values()))
                cells.append(f"{key}=*mixed: {' / '.join(values)} on {', '.join(mixed)}*")
                continue
            by_value: dict[str, list[str]] = defaultdict(list)
            for task, (value,) in sorted(per_task.items()):
                by_value[value].append(task)
            common = max(by_value, key=lambda v: len(by_value[v]))
            exceptions = [f"{v} on {', '.join(ts)}" for v, ts in sorted(by_value.items()) if v != common]
            cells.append(f"{key}={common}" + (f" ({'; '.join(exceptions)})" if exceptions else ""))
        lines.append(f"| {algo} | {', '.join(cells)} |")
    return lines


def penalty_diagnosis(path: Path) -> list[str]:
    """The short runs of benchmarks/penalty_diagnosis.py, if present."""
    if not path.exists():
        return []
    record = json.loads(path.read_text())
    keys = ["bellman_error", "q_data", "q_ood_lse", "k_mu", "k_policy", "k_data"]
    lines = [
        "",
        "## RCQL diagnosis: the two penalty forms (w ≡ 1) against CQL",
        "",
        f"`python benchmarks/penalty_diagnosis.py` on {record['dataset']}, seed {record['seed']}, "
        f"{record['steps']} steps, logged every 500 (commit {record['commit']}).",
        "",
        "| variant | step | " + " | ".join(keys) + " |",
        "|---|---|" + "---|" * len(keys),
    ]
    for variant, res in record["variants"].items():
        for row in res["rows"]:
            cells = [f"{row[k]:.2f}" if k in row else "–" for k in keys]
            lines.append(f"| {variant} | {row['step']} | " + " | ".join(cells) + " |")
    return lines


#: the three scores of a run that the tables and the verdict read: final, last-3, mean over evaluations
STATS = {
    "final": lambda run: run["final_score"],
    "last3": lambda run: run["last3_score"],
    "all": lambda run: float(np.mean(run["normalized_scores"])),
}


def score_tables(runs: list[dict]) -> dict[str, dict[str, dict[str, list[float]]]]:
    """:return: ``table[task][algo][stat]``: the final, last-3 and all-evaluations scores of each run."""
    table: dict[str, dict[str, dict[str, list[float]]]] = defaultdict(
        lambda: defaultdict(lambda: defaultdict(list))
    )
    seen: dict[tuple, str] = {}
    for r in runs:  # two records of one run would both count, the later one silently
        key = (r["task"], r["algo"], r["seed"])
        if key in seen:
            raise ValueError(
                f"two records of {r['algo']} on {r['task']}, seed {r['seed']} ({seen[key]} and "
                f"{r.get('run_path', '?')}): keep one in the results folder"
            )
        seen[key] = r.get("run_path", "?")
    for r in sorted(runs, key=lambda r: r["seed"]):
        for stat, value in STATS.items():
            table[r["task"]][r["algo"]][stat].append(value(r))
        table[r["task"]][r["algo"]]["seeds"].append(r["seed"])
    return table


DIAGNOSTIC_KEYS = (
    ("Q data", "q_data_mean"),
    ("MC return", "mc_return_mean"),
    ("Q − MC", "q_minus_mc_mean"),
    ("Q policy", "q_policy_mean"),
    ("k data", "k_data_mean"),
    ("k policy", "k_policy_mean"),
    ("w mean", "weight_mean"),
    ("w max", "weight_max"),
)


def margin(value: float) -> str:
    """RCQL − CQL to one decimal, but never rounded up onto the threshold (9.97 is "+9.97", not "+10.0")."""
    if value < MARGIN <= round(value, 1):
        return f"{np.floor(value * 100) / 100:+.2f}"
    return f"{value:+.1f}"


def verdict(
    cql: list[dict], rcql: list[dict], seeds_needed: int = SEEDS_FOR_VERDICT
) -> tuple[list[int], list[str], str]:
    """
    Issue 14's test for one dataset: RCQL − CQL ≥ ``MARGIN`` on the last-3 score in every one of at
    least ``seeds_needed`` seeds, the two runs of a seed evaluated at the same steps up to the
    same budget.

    :param cql: the dataset's finished CQL records
    :param rcql: its finished RCQL records
    :param seeds_needed: how many seeds the verdict needs (1: the held-out seed's reading)
    :return: the seeds both finished, the final / last-3 / all-evaluations cells (RCQL − CQL per
        seed) and the verdict: "yes", "no" (also where a finished seed already misses the margin
        while others still run), "not yet (n of m seeds)" or "not comparable: ..." (runs that did
        not end at their budget, or were evaluated at other steps)
    """
    by_seed_c = {r["seed"]: r for r in cql}
    by_seed_r = {r["seed"]: r for r in rcql}
    seeds = sorted(set(by_seed_c) & set(by_seed_r))
    if not seeds:
        return seeds, ["–"] * 3, f"not yet (0 of {seeds_needed} seeds)"
    for s in seeds:
        c, r = by_seed_c[s], by_seed_r[s]
        for run in (c, r):
            if not run["timesteps"] or run["timesteps"][-1] != run["budget"]:
                return (
                    seeds,
                    ["–"] * 3,
                    (
                        f"not comparable: {run['algo']} seed {s} ends at step "
                        f"{run['timesteps'][-1] if run['timesteps'] else 0}, not at its budget {run['budget']}"
                    ),
                )
        if c["timesteps"] != r["timesteps"]:
            return seeds, ["–"] * 3, f"not comparable: seed {s}'s runs were evaluated at other steps"

    def diffs(stat: str) -> list[float]:
        return [STATS[stat](by_seed_r[s]) - STATS[stat](by_seed_c[s]) for s in seeds]

    cells = [" / ".join(margin(d) for d in diffs(stat)) for stat in ("final", "last3", "all")]
    last3 = diffs("last3")
    missed = [s for s, d in zip(seeds, last3, strict=True) if d < MARGIN]
    if missed:  # "every seed" can no longer hold, whatever the seeds still running give
        return seeds, cells, "no"
    if len(seeds) < seeds_needed:  # one seed swings by tens of points: no verdict from it
        return seeds, cells, f"not yet ({len(seeds)} of {seeds_needed} seeds)"
    return seeds, cells, "yes"


def diagnostics_table(runs: list[dict], title: str, preamble: list[str]) -> list[str]:
    """The end-of-training diagnostics of every run that has them (nothing when none has)."""
    rows = sorted((r for r in runs if r.get("diagnostics")), key=lambda r: (r["task"], r["algo"], r["seed"]))
    if not rows:
        return []
    heads = [h for h, _ in DIAGNOSTIC_KEYS]
    lines = ["", title, ""] + preamble + ([""] if preamble else [])
    lines += ["| dataset | algo | seed | " + " | ".join(heads) + " |", "|---|---|---|" + "---|" * len(heads)]
    for r in rows:
        d = r["diagnostics"]
        cells = [f"{d[k]:.2f}" if k in d else "–" for _, k in DIAGNOSTIC_KEYS]
        lines.append(f"| {r['task']} | {r['algo']} | {r['seed']} | " + " | ".join(cells) + " |")
    return lines


def gait_table(runs: list[dict]) -> list[str]:
    """
    Episode length and where the body ended at each run's last evaluation: on hopper a whole episode
    of standing still scores about 31.4 (FINDINGS §8), so a score is read beside how far the hopper got.
    Nothing when no run recorded ``mean_x_positions`` (runs older than evaluations that kept them).
    """
    rows = sorted(
        (r for r in runs if r.get("mean_x_positions")), key=lambda r: (r["task"], r["algo"], r["seed"])
    )
    if not rows:
        return []
    lines = [
        "",
        "### Where the episodes ended (last evaluation, 100k)",
        "",
        "Mean over the evaluation's episodes of the episode length and of the final `x_position`",
        "(metres from the start, MuJoCo's step info). A hopper episode of 1,000 steps that ends near x = 0",
        "is a policy that balances in place: on hopper the alive bonus of 1,000 steps alone is 31.35",
        "normalized, and each 0.1 m of drift forward adds about 0.4 (Hopper's reward is its x velocity).",
        "",
        "| dataset | algo | seed | final score | episode length | x position |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lengths = r.get("mean_episode_lengths") or []
        length = f"{lengths[-1]:.0f}" if lengths else "–"
        lines.append(
            f"| {r['task']} | {r['algo']} | {r['seed']} | {r['final_score']:.1f} | {length} | "
            f"{r['mean_x_positions'][-1]:.2f} |"
        )
    return lines


def planned_long_runs() -> set[tuple[str, str]]:
    """(algo, dataset) of every 100k run ``benchmarks/campaign.py`` queues, run or not."""
    from campaign import cheetah_untuned_cells, defaults_cells, long_cells  # a sibling script

    return {(cell.algo, cell.task) for cell in long_cells() + cheetah_untuned_cells() + defaults_cells()}


def dataset_verdict(outcomes: list[str]) -> str:
    """One dataset's verdict from its rows' (RCQL beats it only where every row says yes; no rows: not yet)."""
    if any(o == "no" for o in outcomes):
        return "no"
    if outcomes and all(o == "yes" for o in outcomes):
        return "yes"
    return "not yet"


def verdict_rows(
    runs: list[dict],
    planned: Collection[tuple[str, str]] = frozenset(),
    seeds_needed: int = SEEDS_FOR_VERDICT,
) -> dict[str, list[tuple[str, list[int], list[str], str]]]:
    """
    :param runs: finished records
    :param planned: (algo, dataset) queued (:func:`long_section`)
    :param seeds_needed: seeds a verdict needs (:func:`verdict`)
    :return: per dataset with CQL or RCQL runs, in BENCH.md's order, one row per CQL setting the tuned
        RCQL is judged against: (that setting, the seeds, the final / last-3 / all cells, the outcome);
        the tuned CQL always, CQL at its defaults (``cql-untuned``) where it ran or is queued
    """
    rows: dict[str, list[tuple[str, list[int], list[str], str]]] = {}
    for task in dataset_order({r["task"]: None for r in runs}):
        of_task = [r for r in runs if r["task"] == task]
        algos = {r["algo"] for r in of_task}
        if "cql" not in algos and "rcql" not in algos:
            continue
        rcql = [r for r in of_task if r["algo"] == "rcql"]
        rows[task] = []
        for against in ("cql", "cql-untuned"):
            if against == "cql-untuned" and against not in algos and (against, task) not in planned:
                continue
            cql = [r for r in of_task if r["algo"] == against]
            rows[task].append((against, *verdict(cql, rcql, seeds_needed)))
    return rows


def long_section(
    runs: list[dict], plots: Path, planned: Collection[tuple[str, str]] = frozenset()
) -> list[str]:
    """
    The 100k-step comparison: score tables, RCQL − CQL per seed, diagnostics, learning curves.

    :param runs: the finished runs' records
    :param plots: where the curves go
    :param planned: (algo, dataset) of the runs queued, finished or not (:func:`planned_long_runs`): a
        CQL setting queued for a dataset gets its verdict row before any of its runs finishes, so that
        the dataset's verdict waits for it
    """
    if not runs:
        return []
    table = score_tables(runs)
    algos = [a for a in ALGO_ORDER if any(a in table[t] for t in table)]
    budgets = sorted({r["budget"] for r in runs})
    precisions = sorted({str(r["hyperparams"].get("precision", "fp32")) for r in runs if r["config"] != "bc"})
    precision_flag = f" --precision {'/'.join(precisions)}" if precisions else ""
    learners = [r for r in runs if r["config"] != "bc"]
    if learners and all(r["hyperparams"].get("compile") for r in learners):
        precision_flag += " --compile"
    # every commit that trained a step of these runs: a resumed run has one per stretch
    commits = sorted(
        {st["commit"] for r in runs for st in r.get("stretches") or [] if st.get("commit")}
        | {r.get("commit") or "?" for r in runs}
    )
    lines = [
        "",
        "## 100k-step comparison (issue 14)",
        "",
        f"`benchmarks/run_quality.py --budget {budgets[-1]} --eval-freq 5000{precision_flag} "
        "--results benchmarks/results/long` (queued by `benchmarks/campaign.py`): evaluation every 5,000",
        "steps, 10 episodes; CQL and RCQL with the tuned",
        "values of `zoo_configs/` (studies below), `rcql-untuned` and `cql-untuned` with the config's",
        "`default` entry; mean ±",
        f"std over seeds (n per cell). Budgets: {', '.join(map(str, budgets))}; CQL/RCQL precision:",
        f"{', '.join(precisions) or 'no CQL/RCQL run yet'}; commits (every stretch of every run): {', '.join(commits)}.",
    ]
    lines += score_table(table, algos, "final", "### Final evaluation (100k)", [])
    lines += score_table(table, algos, "last3", "### Mean of the last three evaluations (100k)", [])
    lines += score_table(table, algos, "all", "### Mean over all evaluations (100k)", [])
    lines += [
        "",
        "### RCQL − CQL per seed (100k)",
        "",
        "Differences of the final / last-3 / all-evaluations scores, seed by seed; *beats* where every",
        f"seed's last-3 difference is ≥ +{MARGIN:.0f} points, with at least {SEEDS_FOR_VERDICT} seeds.",
        "Where CQL runs at its defaults too (`cql-untuned`, from when the campaign queues it), a second row",
        "compares the tuned RCQL with it:",
        "RCQL beats CQL on a dataset only if it beats both.",
        "",
        "| dataset | seeds | final | last-3 | all evaluations | RCQL ≥ CQL + 10 in every seed |",
        "|---|---|---|---|---|---|",
    ]
    per_dataset = []
    # the tuned RCQL against the tuned CQL, and against CQL at its defaults where that runs too
    for task, rows in verdict_rows(runs, planned).items():
        for against, seeds, cells, outcome in rows:
            label = task if against == "cql" else f"{task}, against {against}"
            lines.append(
                f"| {label} | {', '.join(map(str, seeds)) or '–'} | " + " | ".join(cells) + f" | {outcome} |"
            )
        per_dataset.append(f"{task}: **{dataset_verdict([row[3] for row in rows])}**")
    lines += [
        "",
        "RCQL beats CQL, per dataset (yes only where each of its rows says yes): "
        + "; ".join(per_dataset)
        + ".",
    ]
    lines += defaults_section(runs)
    lines += diagnostics_table(runs, "### Diagnostics at 100k (per run)", [])
    lines += gait_table(runs)
    lines += ["", "### Learning curves (100k; band: min to max over seeds)", ""]
    by_task = defaultdict(list)
    for r in runs:
        by_task[r["task"]].append(r)
    for task in dataset_order(by_task):
        png = plots / f"long-{task.split('/', 1)[-1].replace('/', '-')}.png"
        plot_curves(task, by_task[task], png, spread="range")
        lines.append(f"![{task} at 100k](plots/{png.name})")
    return lines


def defaults_section(runs: list[dict]) -> list[str]:
    """
    RCQL at its defaults (``rcql-untuned``, what a user gets out of the box) against each CQL setting
    that ran on its dataset, by the verdict's measure: a report beside the verdict, not part of it (the
    verdict compares the tuned values, as the issue asks).

    :param runs: the 100k comparison's finished records
    """
    rows = []
    for task in dataset_order({r["task"]: None for r in runs}):
        of_task = [r for r in runs if r["task"] == task]
        defaults = [r for r in of_task if r["algo"] == "rcql-untuned"]
        if not defaults:
            continue
        for against in ("cql", "cql-untuned"):
            cql = [r for r in of_task if r["algo"] == against]
            if cql:
                seeds, cells, outcome = verdict(cql, defaults)
                seeds_text = ", ".join(map(str, seeds)) or "–"
                rows.append(f"| {task} | {against} | {seeds_text} | " + " | ".join(cells) + f" | {outcome} |")
    if not rows:
        return []
    return [
        "",
        "### RCQL at its defaults − CQL per seed (100k; beside the verdict, not part of it)",
        "",
        "`rcql-untuned` (the config's `default` entry: what `rcql-train --algo rcql` gets for a dataset",
        "without an entry of its own) against each CQL setting of its dataset, by the verdict's measure.",
        "On the medium tiers the tuned",
        "CQL's values are CQL's defaults (η = 5, no warm start), so there this row is defaults against",
        "defaults; the verdict above compares the tuned RCQL, as the issue asks.",
        "",
        "| dataset | against | seeds | final | last-3 | all evaluations | ≥ CQL + 10 in every seed |",
        "|---|---|---|---|---|---|---|",
        *rows,
    ]


def in_progress(long_dir: Path) -> list[dict]:
    """
    The 100k runs not finished yet, as far as their latest checkpoint: one dict per run, with the
    record's keys that a curve needs (``algo``, ``task``, ``seed``, ``timesteps``,
    ``normalized_scores``) and ``step`` / ``steps_per_second`` so far. Runs with a record are left out.
    """
    import torch as th

    from rcql_sb3.checkpoint import STATE_FILE, latest_checkpoint

    runs = []
    for folder in sorted((long_dir / "checkpoints").glob("*__*__s*")):
        checkpoint = latest_checkpoint(folder, check=False)  # its meta and evaluations only
        if checkpoint is None or (long_dir / f"{folder.name}.json").is_file():
            continue
        evaluations = th.load(checkpoint.path / STATE_FILE, weights_only=False).get("eval") or {}
        meta = checkpoint.meta
        runs.append(
            {
                "algo": folder.name.split("__", 1)[0],
                "task": meta["dataset"],
                "seed": int(meta["seed"]),
                "budget": int(meta["n_timesteps"]),
                "step": checkpoint.step,
                "steps_per_second": checkpoint.step / meta["train_time_s"]
                if meta.get("train_time_s")
                else None,
                "timesteps": list(evaluations.get("evaluations_timesteps", [])),
                "normalized_scores": [
                    float(np.mean(e)) for e in evaluations.get("evaluations_normalized", [])
                ],
            }
        )
    return runs


def in_progress_section(runs: list[dict], plots: Path) -> list[str]:
    """The 100k runs still going, from their checkpoints: their evaluations so far, RCQL − CQL so far."""
    for stale in plots.glob("progress-*.png"):  # a finished run's partial curve goes with it
        stale.unlink()
    if not runs:
        return []
    lines = [
        "",
        "### Runs in progress (from their latest checkpoints; not results)",
        "",
        "Unfinished 100k runs as far as their newest checkpoint in `benchmarks/results/long/checkpoints/`",
        "(the campaign resumes them). Partial curves: a run's score swings 10–30 points between",
        "evaluations on hopper, so nothing here answers the comparison; the tables above do, once runs finish.",
        "",
        "| dataset | algo | seed | step / budget | steps/s | normalized score at each evaluation | last-3 so far |",
        "|---|---|---|---|---|---|---|",
    ]
    order = {a: i for i, a in enumerate(ALGO_ORDER)}
    runs = sorted(runs, key=lambda r: (r["task"], order.get(r["algo"], len(order)), r["seed"]))
    for r in runs:
        scores = r["normalized_scores"]
        rate = f"{r['steps_per_second']:.1f}" if r["steps_per_second"] else "–"
        curve = ", ".join(f"{s:.1f}" for s in scores) or "–"
        last3 = f"{np.mean(scores[-3:]):.1f}" if scores else "–"
        lines.append(
            f"| {r['task']} | {r['algo']} | {r['seed']} | {r['step']:,} / {r['budget']:,} | {rate} | {curve} | {last3} |"
        )
    pairs = defaultdict(dict)
    for r in runs:
        pairs[(r["task"], r["seed"])][r["algo"]] = r
    diffs = []
    for (task, seed), by_algo in sorted(pairs.items()):
        if "cql" not in by_algo or "rcql" not in by_algo:
            continue
        cql = dict(zip(by_algo["cql"]["timesteps"], by_algo["cql"]["normalized_scores"], strict=True))
        rcql = dict(zip(by_algo["rcql"]["timesteps"], by_algo["rcql"]["normalized_scores"], strict=True))
        common = sorted(set(cql) & set(rcql))
        if common:
            tail = common[-3:]
            d = np.mean([rcql[t] for t in tail]) - np.mean([cql[t] for t in tail])
            many = f"the last {len(tail)} evaluations" if len(tail) > 1 else "the one evaluation"
            diffs.append(
                f"- {task}, seed {seed}: RCQL − CQL over {many} both reached "
                f"(steps {tail[0]:,}–{tail[-1]:,}): {d:+.1f} points."
            )
    if diffs:
        lines += ["", *diffs]
    by_task = defaultdict(list)
    for r in runs:
        if r["normalized_scores"]:
            by_task[r["task"]].append(r)
    for task in sorted(by_task):
        png = plots / f"progress-{task.split('/', 1)[-1].replace('/', '-')}.png"
        plot_curves(task, by_task[task], png, spread="range", title=f"{task} (in progress)")
        lines += ["", f"![{task} in progress](plots/{png.name})"]
    return lines


def heldout_section(
    heldout: list[dict],
    running: list[dict],
    comparison: list[dict],
    planned: Collection[tuple[str, str]] = frozenset(),
    comparison_planned: Collection[tuple[str, str]] = frozenset(),
) -> list[str]:
    """
    The held-out seed (``benchmarks/results/heldout``): the hopper verdicts' runs at a seed no tuning
    trial ran, read by the rule fixed before they started (FINDINGS §8): on each dataset, does seed 2's
    RCQL − CQL (last-3, against every CQL setting of the verdict) land on the verdict's side of +10?

    :param heldout: its finished records
    :param running: its unfinished runs, from their checkpoints (:func:`in_progress`)
    :param comparison: the 100k comparison's finished records (seeds 0 and 1), for their verdicts
    :param planned: (algo, dataset) the campaign queues at the held-out seed (``heldout_cells``)
    :param comparison_planned: (algo, dataset) queued for the comparison (:func:`planned_long_runs`)
    """
    tasks = dataset_order({task: None for _, task in planned} | {r["task"]: None for r in heldout + running})
    if not tasks:
        return []
    lines = [
        "",
        "### Held-out seed (100k, seed 2)",
        "",
        "The tuning studies tuned on hopper with seeds 0 and 1, the seeds of the verdicts above; seed 2 ran",
        "no trial. `benchmarks/campaign.py` queues it after the fine-tuning runs and RCQL's defaults on",
        "halfcheetah-medium (before the two halfcheetah-medium ablations), into",
        "`benchmarks/results/heldout`, with the comparison's protocol. Its reading was fixed before any of",
        "its runs started: seed 2 *agrees* with a dataset's verdict where its RCQL − CQL last-3 difference,",
        "against every CQL setting of the verdict, falls on the verdict's side of +10.",
        "",
        "| dataset | algo | state | final | last-3 | all evaluations |",
        "|---|---|---|---|---|---|",
    ]
    order = {a: i for i, a in enumerate(ALGO_ORDER)}
    finished = {(r["task"], r["algo"]): r for r in heldout}
    unfinished = {(r["task"], r["algo"]): r for r in running}
    algos_of = defaultdict(set)
    for task, algo in [*((t, a) for a, t in planned), *finished, *unfinished]:
        algos_of[task].add(algo)
    for task in tasks:
        for algo in sorted(algos_of[task], key=lambda a: order.get(a, len(order))):
            if (task, algo) in finished:
                r = finished[(task, algo)]
                state, scores = f"done, {r['budget']:,} steps", r["normalized_scores"]
                final, last3 = r["final_score"], r["last3_score"]
            elif (task, algo) in unfinished:
                r = unfinished[(task, algo)]
                state, scores = f"step {r['step']:,} of {r['budget']:,} (so far)", r["normalized_scores"]
                final = scores[-1] if scores else None
                last3 = float(np.mean(scores[-3:])) if scores else None
            else:
                state, scores, final, last3 = "queued", [], None, None
            cells = [f"{v:.1f}" if v is not None else "–" for v in (final, last3)]
            cells.append(f"{np.mean(scores):.1f}" if scores else "–")
            lines.append(f"| {task} | {algo} | {state} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "| dataset | RCQL against | final | last-3 | all evaluations | seed 2: RCQL ≥ CQL + 10 | seeds 0, 1 |",
        "|---|---|---|---|---|---|---|",
    ]
    held = verdict_rows(heldout, planned, seeds_needed=1)
    seen = verdict_rows(comparison, comparison_planned)
    readings = []
    for task in tasks:
        rows = held.get(task) or [
            (a, *verdict([], [], seeds_needed=1)) for a in ("cql", "cql-untuned") if (a, task) in planned
        ]
        main = {against: outcome for against, _, _, outcome in seen.get(task, [])}
        for against, _, cells, outcome in rows:
            lines.append(
                f"| {task} | {against} | " + " | ".join(cells) + f" | {outcome} | {main.get(against, '–')} |"
            )
        said, before = dataset_verdict([row[3] for row in rows]), dataset_verdict(list(main.values()))
        readings.append(
            f"{task}: seed 2 says **{said}**, seeds 0 and 1 **{before}**: {agreement(said, before)}"
        )
        if ("rcql-untuned", task) in planned or (task, "rcql-untuned") in finished:
            # RCQL at its defaults against CQL (defaults_section), by the same rule, beside the verdict
            _, cells, said = verdict(
                runs_of(heldout, task, "cql"), runs_of(heldout, task, "rcql-untuned"), seeds_needed=1
            )
            before = verdict(runs_of(comparison, task, "cql"), runs_of(comparison, task, "rcql-untuned"))[2]
            readings.append(
                f"{task}, RCQL at its defaults against cql (final / last-3 / all: {' / '.join(cells)}): "
                f"seed 2 says **{said}**, seeds 0 and 1 **{before}**: {agreement(said, before)}"
            )
    return lines + ["", *(f"- {line}." for line in readings)]


def runs_of(runs: list[dict], task: str, algo: str) -> list[dict]:
    """:return: the records of ``algo`` on ``task``."""
    return [r for r in runs if r["task"] == task and r["algo"] == algo]


def agreement(said: str, before: str) -> str:
    """
    :param said: the held-out seed's outcome ("yes", "no", or "not yet" / "not comparable: ...")
    :param before: seeds 0 and 1's outcome, alike
    :return: "agrees", "disagrees", or "not yet" while either has no yes or no
    """
    if said.startswith("not") or before.startswith("not"):
        return "not yet"
    return "agrees" if said == before else "disagrees"


def planned_heldout_runs() -> set[tuple[str, str]]:
    """(algo, dataset) of the held-out seed's runs that ``benchmarks/campaign.py`` queues."""
    from campaign import heldout_cells  # a sibling script: benchmarks/ is on sys.path

    return {(cell.algo, cell.task) for cell in heldout_cells()}


def tuning_section(db: Path) -> list[str]:
    """The Optuna studies of ``benchmarks/run_tuning.py``: every trial, and each study's best."""
    if not db.is_file():
        return []
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = f"sqlite:///{db}"
    lines = [
        "",
        "## Tuning studies (issue 14)",
        "",
        "`benchmarks/run_tuning.py`: one Optuna study (TPE, 5 random start-up trials) per algorithm and",
        "dataset, the same number of trials for both; a trial is two 10k-step runs (fp32) (seeds 0, 1) and",
        "its value the mean of their last-3 scores; trial 0 runs the untuned defaults. Search spaces:",
        "`sweeps/tune-rcql.yml`, `sweeps/tune-cql.yml`; per-run records in `results/tuning/<study>/`.",
    ]
    for summary in sorted(optuna.study.get_all_study_summaries(storage), key=lambda s: s.study_name):
        study = optuna.load_study(study_name=summary.study_name, storage=storage)
        trials = study.get_trials(deepcopy=False)
        complete = [t for t in trials if t.state == optuna.trial.TrialState.COMPLETE]
        states = defaultdict(int)
        for t in trials:
            states[t.state.name.lower()] += 1
        lines += ["", f"### {summary.study_name}", ""]
        lines.append(f"Trials: {', '.join(f'{n} {s}' for s, n in sorted(states.items()))}.")
        if complete:
            values = np.array([t.value for t in complete])
            best = max(complete, key=lambda t: t.value)
            lines.append(
                f"Best: trial {best.number}, {best.value:.1f} ({best.params}); values {values.min():.1f} to "
                f"{values.max():.1f}, median {np.median(values):.1f}."
            )
            # whether the study is still moving (issue 14: "more if the study is still moving")
            running_best = np.maximum.accumulate([t.value for t in sorted(complete, key=lambda t: t.number)])
            lines.append(
                f"Best so far after each complete trial: {', '.join(f'{v:.1f}' for v in running_best)}."
            )
        lines += ["", "| trial | state | value | seed 0 | seed 1 | parameters |", "|---|---|---|---|---|---|"]
        for t in trials:
            seeds = t.user_attrs.get("seed_scores", {})
            value = "–" if t.value is None else f"{t.value:.1f}"
            s0, s1 = (f"{seeds[k]:.1f}" if k in seeds else "–" for k in ("0", "1"))
            params = ", ".join(
                f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}" for k, v in t.params.items()
            )
            lines.append(f"| {t.number} | {t.state.name.lower()} | {value} | {s0} | {s1} | {params} |")
    return lines


Q_LEVEL_KEYS = [
    ("Q − MC", "q_minus_mc"),
    ("Bellman residual", "bellman_residual"),
    ("gap a'_data − a'~π", "gap_data_minus_sampled"),
    ("−γ·gap/(1−γ)", "implied_shift"),
    ("twin-min cost", "twin_min_cost"),
    ("policy std", "policy_std"),
    ("ent_coef", "ent_coef"),
]


def script_runs(path: Path) -> list[dict]:
    """:return: the ``runs`` of a diagnostic script's ``--out`` file (``q_level.py``, ...), [] if absent."""
    return json.loads(path.read_text()).get("runs", []) if path.is_file() else []


def q_level_section(path: Path) -> list[str]:
    """
    Where the finished runs' critic levels come from (``benchmarks/q_level.py``), when it has run.

    :param path: the script's ``--out`` file
    """
    rows = script_runs(path)
    if not rows:
        return []
    heads = [h for h, _ in Q_LEVEL_KEYS]
    lines = [
        "",
        "### Where the critics' level comes from (final models)",
        "",
        f"`benchmarks/q_level.py` ({path.name}): each final model's backup on "
        f"{rows[0]['n_samples']:,} dataset transitions. A critic at the fixed point of its backup "
        "(residual ≈ 0) sits where its target puts it, and a target whose sampled next action is "
        "valued `gap` below the data's next action compounds that to −γ·gap/(1−γ) (fewer steps where "
        "episodes terminate, as on hopper). FINDINGS §8 reads it.",
        "",
        "| dataset | algo | seed | " + " | ".join(heads) + " |",
        "|---|---|---|" + "---|" * len(heads),
    ]
    for r in sorted(rows, key=lambda r: (r["task"], r["algo"], r["seed"])):
        cells = [f"{r[k]:.2f}" if r.get(k) is not None else "–" for _, k in Q_LEVEL_KEYS]
        lines.append(f"| {r['task']} | {r['algo']} | {r['seed']} | " + " | ".join(cells) + " |")
    return lines


def density_profile_section(path: Path) -> list[str]:
    """
    Where each RCQL model's C sits in its dataset's π_β' density (``benchmarks/density_profile.py``).

    :param path: the script's ``--out`` file
    """
    rows = script_runs(path)
    if not rows:
        return []
    lines = [
        "",
        "### Where C sits in each dataset's behavior density (RCQL models)",
        "",
        f"`benchmarks/density_profile.py` ({path.name}): log π_β'(a|s) on {rows[0]['n_samples']:,} "
        "dataset samples, at the data's actions and at the actor's mean action, against the model's "
        "log C. k > 0 (the penalty acts) only where π_β' < C, so the share of data below C is what a "
        "value of `relax_log_c` means on a dataset (the quantile `relax_c_quantile` would need). "
        "Models not kept on the machine are late checkpoints from the git history (their step). "
        "FINDINGS §8 reads it.",
        "",
        "| dataset | algo | seed | step | \\|A\\| | log ρ | log C | log π_β' at data q05 / q50 / q95 "
        "| at π's mean, q50 | data with k > 0 | π's mean with k > 0 | k at data | k at π's mean "
        "| k at uniform actions | \\|a_data − π's mean\\| per joint |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(rows, key=lambda r: (r["task"], r["algo"], r["seed"])):
        d = r["log_density_data"]
        step = "final" if r["step"] is None else f"{r['step']:,}"
        lines.append(
            f"| {r['task']} | {r['algo']} | {r['seed']} | {step} "
            f"| {r['action_dim']} | {r['log_uniform_density']:.2f} | {r['log_c']:.2f} "
            f"| {d['q05']:.1f} / {d['q50']:.1f} / {d['q95']:.1f} | {r['log_density_policy']['q50']:.1f} "
            f"| {r['share_data_penalised']:.1%} | {r['share_policy_penalised']:.1%} "
            f"| {r['k_data_mean']:.3f} | {r['k_policy_mean']:.3f} "
            f"| {optional(r.get('k_uniform_mean'), '.3f')} | {optional(r.get('policy_gap_per_joint'), '.3f')} |"
        )
    bounds = json.loads(path.read_text()).get("action_bounds", [])
    if bounds:
        lines += [
            "",
            "Action values on the bounds of the box, per dataset (`density_profile.py --bounds`): clipped "
            "actions (exactly ±1, as a Gaussian policy such as PPO's leaves them) are where a tanh-Gaussian "
            "π_β' is densest, whatever the data's support.",
            "",
            "| dataset | \\|A\\| | transitions | values on ±1 | within 1e-4 of ±1 | within 1e-3 of ±1 "
            "| transitions with a value on ±1 |",
            "|---|---|---|---|---|---|---|",
        ]
        lines += [
            f"| {b['task']} | {b['action_dim']} | {b['n_transitions']:,} | {b['share_values_on_bound']:.1%} "
            f"| {b['share_values_within_0.0001']:.1%} | {b['share_values_within_0.001']:.1%} "
            f"| {b['share_transitions_with_value_on_bound']:.1%} |"
            for b in bounds
        ]
    return lines


def reevaluation_section(path: Path, title: str = "Final policies re-evaluated (100k)") -> list[str]:
    """
    The 100k runs' final models re-run for many episodes (``benchmarks/reevaluate.py``), when done.

    :param path: the script's ``--out`` file
    :param title: the section's heading (the held-out seed's re-evaluation has its own)
    """
    from reevaluate import checkpoint_table, table  # a sibling script: benchmarks/ is on sys.path

    if not path.is_file():
        return []
    result = json.loads(path.read_text())
    if not result["runs"] and not result.get("checkpoints"):
        return []
    episodes = sorted({r["episodes"] for r in result["runs"]}) or ["no"]
    return [
        "",
        f"### {title}",
        "",
        f"`benchmarks/reevaluate.py` ({path.name}): each finished run's final model, "
        f"{'/'.join(map(str, episodes))} more",
        "deterministic episodes from seeded starts, mean ± standard error, the share of episodes that reach",
        "the time limit, and the run's own in-training numbers (10 episodes per evaluation) beside them. It",
        "tells the final policies' difference from the luck of 10 starts; the verdict above stays the",
        "protocol's (last-3 of the in-training evaluations).",
        "",
        table(result["runs"], result["differences"]),
    ] + (
        [
            "",
            "Earlier steps of the same runs (checkpoints from the git history, `--checkpoints`), beside the",
            "in-training evaluation of their step:",
            "",
            checkpoint_table(result["checkpoints"]),
        ]
        if result.get("checkpoints")
        else []
    )


def finetune_section(results: Path) -> list[str]:
    """Offline → online fine-tuning (``benchmarks/bench_finetune.py``): curves, dip at the switch, final."""
    from bench_finetune import finetune_table, reevaluation_table  # sibling script: benchmarks/ on sys.path

    table = finetune_table(results) if results.is_dir() else []
    if not table:
        return []
    again = reevaluation_table(results)
    if again:
        again = [
            "",
            "### The fine-tuning's models evaluated again (`bench_finetune.py --reevaluate`)",
            "",
            "Each kept model of a run's curve (the switch's offline model at 0, each evaluation's, the final",
            "one), evaluated again for the episodes given, deterministic, from fresh seeded starts; mean ±",
            "standard error. Runs before the models were kept (`save_freq`) have only the switch and the end;",
            "RCQL seed 1 lacks 2k–12k, whose models were lost with an earlier session's `logs/` (its run",
            "resumed from the committed checkpoint at env step 13,291; the 5-episode curve above is whole).",
            "",
            *again,
        ]
    return [
        "",
        "## Offline → online fine-tuning (issue 18)",
        "",
        f"`benchmarks/bench_finetune.py` ({shown(results)}/*.json): CQL and RCQL trained offline on the dataset, then",
        "fine-tuned online (one gradient step per env step, half-offline batches), against SAC from scratch",
        "for the same env steps. Columns: env steps online (0 = the offline model at the switch), D4RL",
        "normalized score, mean ± std over seeds (one seed: its value); the change at the switch: the",
        "first online evaluation, and the lowest (the deepest dip, biased low as the minimum of noisy",
        "evaluations), minus the score at the switch (SAC has none: –). 5 episodes per evaluation; SAC runs",
        "SB3's defaults (2×256, batch 256, 100 random steps first, its own learning rates and entropy in",
        "the backup).",
        "",
        *table,
        *again,
    ]


def dataset_order(table: dict) -> list[str]:
    """The datasets of ``table`` in BENCH.md's order, unknown ones last."""
    return sorted(table, key=lambda t: list(BEHAVIOR_SCORE).index(t) if t in BEHAVIOR_SCORE else 99)


def score_table(table: dict, algos: list[str], key: str, title: str, preamble: list[str]) -> list[str]:
    """One dataset × algorithm table of ``table[task][algo][key]`` (mean ± std over seeds).

    :param table: scores by task, algorithm and statistic ("final", "last3", "all")
    :param algos: the columns, in order
    :param key: which statistic to tabulate
    :param title: the section's heading line
    :param preamble: lines of text between the heading and the table
    :return: the section's markdown lines
    """
    lines = ["", title, ""] + preamble + ([""] if preamble else [])
    lines += ["| dataset | " + " | ".join(algos) + " |", "|---|" + "---|" * len(algos)]
    for task in dataset_order(table):
        cells = [fmt(table[task][a][key]) if a in table[task] else "–" for a in algos]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    # the defaults are the checkout's own, wherever the script is run from
    results = ROOT / "benchmarks" / "results"
    paths = {
        "--results": (results / "quality", "the 10k-step grid's records (run_quality.py)"),
        "--out": (ROOT / "benchmarks" / "RESULTS.md", "the report; its PNGs go to plots/ beside it"),
        "--penalty-diagnosis": (results / "penalty_diagnosis.json", "penalty_diagnosis.py's output"),
        "--long-results": (
            results / "long",
            "the 100k comparison's records and checkpoints; its re-evaluation, Q-level and density files "
            "are read beside this folder",
        ),
        "--tuning": (
            results / "tuning" / "studies.db",
            "the tuning studies' Optuna database (run_tuning.py)",
        ),
        "--finetune-results": (results / "finetune", "bench_finetune.py's records"),
        "--heldout-results": (results / "heldout", "the held-out seed's records"),
    }
    for flag, (default, text) in paths.items():
        parser.add_argument(flag, type=Path, default=default, help=f"{text} (default: {default})")
    args = parser.parse_args(argv)
    records = load(args.results) if args.results.is_dir() else []
    if not records:
        parser.error(
            f"--results {args.results}: no result records (*.json) there; run benchmarks/run_quality.py "
            "first, or name the folder it wrote"
        )
    runs = [r for r in records if r.get("normalized_scores")]
    out = args.out
    plots = out.parent / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    table = score_tables(runs)
    by_task = defaultdict(list)
    for r in runs:
        by_task[r["task"]].append(r)
    budgets = sorted({r["budget"] for r in runs})
    commits = sorted({r.get("commit") or "?" for r in runs})
    machines = sorted({json.dumps(r.get("machine", {}), sort_keys=True) for r in runs})
    algos = [a for a in ALGO_ORDER if any(a in table[t] for t in table)]
    lines = [
        "# Benchmark results",
        "",
        "Generated by `python benchmarks/make_results.py` from `benchmarks/results/quality/*.json`",
        "(written by `benchmarks/run_quality.py`). D4RL normalized score, 100·(R − ref_min)/(ref_max − ref_min),",
        "mean ± std over seeds (population std, ddof = 0: half the spread for n = 2) of the mean over",
        "10 evaluation episodes. What the numbers say, and why:",
        "[FINDINGS.md](FINDINGS.md) (hand-written).",
        "",
        f"- budget (gradient steps per run): {', '.join(map(str, budgets)) or '–'}; evaluation every budget/10 steps",
        f"- commits: {', '.join(commits) or '–'}",
        f"- machines: {'; '.join(machines) or '–'}",
        "- datasets: ../shared/minari (100k transitions each, see ../shared/BENCH.md); the thesis used D4RL v2",
        "  (1M transitions) at 1M steps, so its numbers (last columns) are a pattern to compare with, not a target.",
        "",
        "## Final evaluation",
        "",
        "| dataset | behavior data | " + " | ".join(algos) + " | thesis CQL / RCQL |",
        "|---|---|" + "---|" * len(algos) + "---|",
    ]
    for task in dataset_order(table):
        short = task.split("/", 1)[-1].rsplit("-v", 1)[0]
        thesis = THESIS.get(short)
        cells = [fmt(table[task][a]["final"]) if a in table[task] else "–" for a in algos]
        thesis_cell = f"{thesis[0]} / {thesis[1]}" if thesis else "–"
        lines.append(
            f"| {task} | {BEHAVIOR_SCORE.get(task, '–')} | " + " | ".join(cells) + f" | {thesis_cell} |"
        )
    lines += score_table(table, algos, "last3", "## Mean of the last three evaluations", [])
    lines += score_table(
        table,
        algos,
        "all",
        "## Mean of all ten evaluations",
        [
            "The mean of each run's ten evaluation scores (the area under its learning curve): less",
            "sensitive than the final or last-three score to the 10–30-point swings between consecutive",
            "evaluations on hopper.",
        ],
    )
    lines += diagnostics_table(
        runs,
        "## Diagnostics at the end of training (per run)",
        [
            "Q on dataset (s, a) vs the dataset's discounted Monte-Carlo return-to-go; k on data and on the",
            "policy's mean action; optimality weights over the dataset.",
        ],
    )
    lines += hyperparameters(runs, algos)
    lines += training_statistics(runs)
    lines += precision_comparison(table)
    lines += penalty_diagnosis(args.penalty_diagnosis)
    lines += ["", "## Learning curves", ""]
    for task, task_runs in sorted(by_task.items()):
        png = plots / f"{task.split('/', 1)[-1].replace('/', '-')}.png"
        plot_curves(task, task_runs, png)
        lines.append(f"![{task}](plots/{png.name})")
    long_dir = args.long_results
    long_runs = [r for r in load(long_dir) if r.get("normalized_scores")] if long_dir.is_dir() else []
    lines += long_section(long_runs, plots, planned_long_runs())
    lines += reevaluation_section(long_dir.parent / "long_reevaluation.json")
    lines += q_level_section(long_dir.parent / "long_q_level.json")  # python benchmarks/q_level.py
    lines += density_profile_section(long_dir.parent / "long_density_profile.json")
    if long_dir.is_dir():
        lines += in_progress_section(in_progress(long_dir), plots)
    heldout_dir = args.heldout_results
    if heldout_dir.is_dir():
        heldout_runs = [r for r in load(heldout_dir) if r.get("normalized_scores")]
        running = in_progress(heldout_dir)
    else:
        heldout_runs, running = [], []
    lines += heldout_section(heldout_runs, running, long_runs, planned_heldout_runs(), planned_long_runs())
    # python benchmarks/reevaluate.py --results benchmarks/results/heldout --out <this file>
    lines += reevaluation_section(
        heldout_dir.parent / "heldout_reevaluation.json", "Held-out seed's final policies re-evaluated"
    )
    lines += tuning_section(args.tuning)
    lines += finetune_section(args.finetune_results)
    out.write_text("\n".join(lines) + "\n")
    print(f"wrote {out} ({len(runs)} runs)")


if __name__ == "__main__":
    main()
