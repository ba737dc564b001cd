"""Where a run's relaxation constant C sits in its own dataset's behavior density.

k(s, a) = (1 − π_β'(a|s)/C)_+^α_r relaxes the penalty wherever the behavior model's density reaches C, so
what a value of ``relax_log_c`` does depends on how dense π_β' is on that dataset. That is not the same
across tasks: a density over actions in [-1, 1]^|A| scales roughly as a power of |A| (the uniform density
ρ is 2^-|A|: log ρ = −2.08 on Hopper's 3 joints, −4.16 on HalfCheetah's 6), and a narrower behavior
policy is denser. The 100k comparison's halfcheetah RCQL takes the C that hopper-medium's 10k-step study
chose (log C = 2, FINDINGS §8), so this script measures, per RCQL model, on a sample of its dataset:

- quantiles of log π_β'(a|s) at the dataset's actions, and at the actor's mean action;
- ``share_data_penalised``: the share of dataset actions with π_β' < C, where k > 0 (the penalty's
  push-up acts only there), and ``share_policy_penalised`` the same at the actor's mean action. The
  first is also the quantile of the data's log-density that log C is: the ``relax_c_quantile`` that
  ``relax_log_c="auto"`` would need to give this C on this dataset;
- k's mean at data and policy actions (as the runs' own diagnostics), and at uniform actions, with the
  model's C and α_r and with the defaults' (C = ρ, α_r = 1: what an untuned run would see of this π_β');
- how far the actor's mean action lies from the data's, per joint, and the share of the data's action
  values on a bound (|a| ≥ 1 − ``ACTION_EPS``, where π_β''s tanh is clamped).

``--bounds`` adds, for each dataset named (by default the runs' datasets), how many of its action values
lie exactly on ±1 or near them and how many transitions have one (``action_bounds``): clipped actions,
as a Gaussian policy such as PPO's leaves them, are what k cannot tell from support (FINDINGS §8).

    python benchmarks/density_profile.py --results benchmarks/results/long \\
        --out benchmarks/results/long_density_profile.json

``--checkpoints`` adds checkpoint folders (``step-N`` with ``model.zip`` and ``meta.json``, e.g. taken out
of the git history when a run's final model is not on this machine):

    git show <commit>:benchmarks/results/long/checkpoints/<run>/step-N/model.zip > /tmp/ck/step-N/model.zip
    python benchmarks/density_profile.py --checkpoints /tmp/ck/step-N

Run folders live under the ignored ``logs/``: the script keeps the entries of ``--out`` whose models are
not here (as ``reevaluate.py`` and ``q_level.py`` do).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)
#: distances to the nearest bound (in the scaled [-1, 1] box) that ``action_bounds`` counts within
BOUND_DISTANCES = (1e-4, 1e-3)


def action_bounds(task: str) -> dict:
    """
    How many of a dataset's action values lie on (or near) the bounds of its action box.

    :param task: a dataset id (or path) that :func:`rcql_sb3.data.load_dataset` reads
    :return: the shares of action values exactly on a bound and within each of ``BOUND_DISTANCES`` of
        one (after scaling the box to [-1, 1]), of transitions with a value exactly on a bound, and
        per joint the share exactly on a bound
    """
    from rcql_sb3.data import load_dataset

    data = load_dataset(task)
    low, high = data.action_space.low.astype(np.float64), data.action_space.high.astype(np.float64)
    scaled = 2.0 * (data.actions.astype(np.float64) - low) / (high - low) - 1.0
    on_bound = (data.actions <= data.action_space.low) | (data.actions >= data.action_space.high)
    gap = 1.0 - np.abs(scaled)
    return {
        "task": task,
        "n_transitions": int(len(scaled)),
        "action_dim": int(scaled.shape[1]),
        "share_values_on_bound": float(on_bound.mean()),
        **{f"share_values_within_{d:g}": float((gap <= d).mean()) for d in BOUND_DISTANCES},
        "share_transitions_with_value_on_bound": float(on_bound.any(axis=1).mean()),
        "share_on_bound_per_joint": [float(x) for x in on_bound.mean(axis=0)],
    }


def density_profile(model_path: Path, task: str, n_samples: int = 20_000, seed: int = 0) -> dict:
    """π_β''s log-density at the data's and the actor's actions against log C, for one RCQL model zip."""
    import torch as th

    from rcql_sb3 import RCQL
    from rcql_sb3.data import load_dataset
    from rcql_sb3.policies import ACTION_EPS, squashed_gaussian_log_prob

    data = load_dataset(task)
    model = RCQL.load(model_path, device="cpu", dataset=data)
    if not model.relaxation:
        raise ValueError(f"{model_path} was trained without relaxation: it has no C to place")
    buffer = model.replay_buffer
    rng = np.random.default_rng(seed)
    idx = rng.choice(buffer.size(), size=min(n_samples, buffer.size()), replace=False)
    batch = buffer.get_samples(th.as_tensor(idx))
    obs = batch.observations
    with th.no_grad():
        b_mean, b_log_std, _ = model.policy.behavior_target.get_action_dist_params(obs)
        a_mean, _, _ = model.actor.get_action_dist_params(obs)
        pi_actions = th.tanh(a_mean)

        def log_density(actions: th.Tensor) -> np.ndarray:
            out = squashed_gaussian_log_prob(
                b_mean.unsqueeze(1), b_log_std.unsqueeze(1), actions.unsqueeze(1)
            )
            return out.squeeze(1).numpy().astype(np.float64)

        log_d_data, log_d_pi = log_density(batch.actions), log_density(pi_actions)
        k_data = model.relaxation_factor(obs, batch.actions.unsqueeze(1)).squeeze(-1).numpy()
        k_pi = model.relaxation_factor(obs, pi_actions.unsqueeze(1)).squeeze(-1).numpy()
        uniform = th.rand(batch.actions.shape, generator=th.Generator().manual_seed(seed)) * 2.0 - 1.0
        k_uniform = model.relaxation_factor(obs, uniform.unsqueeze(1)).squeeze(-1).numpy()
        gap_per_joint = (batch.actions - pi_actions).abs().mean(dim=0).numpy()
        data_on_bound = (batch.actions.abs() >= 1.0 - ACTION_EPS).numpy()
        log_c, relax_alpha = float(model._log_c), float(model.relax_alpha)
        # the same π_β' under RCQL's defaults (C = ρ, α_r = 1): what an untuned run would start from
        model._set_log_c(float(model._log_uniform_density))
        model.relax_alpha = 1.0
        k_defaults = {
            name: float(model.relaxation_factor(obs, actions.unsqueeze(1)).mean())
            for name, actions in (("data", batch.actions), ("policy", pi_actions), ("uniform", uniform))
        }
        model._set_log_c(log_c)
        model.relax_alpha = relax_alpha
    share_data = float((log_d_data < log_c).mean())
    return {
        "model": str(model_path),
        "n_samples": int(len(idx)),
        "action_dim": int(np.prod(model.action_space.shape)),
        "relax_log_c": model.relax_log_c,
        "log_c": log_c,
        "log_uniform_density": float(model._log_uniform_density),
        "relax_alpha": float(model.relax_alpha),
        "log_density_data": {f"q{round(q * 100):02d}": float(np.quantile(log_d_data, q)) for q in QUANTILES},
        "log_density_policy": {f"q{round(q * 100):02d}": float(np.quantile(log_d_pi, q)) for q in QUANTILES},
        "share_data_penalised": share_data,
        "share_policy_penalised": float((log_d_pi < log_c).mean()),
        "k_data_mean": float(k_data.mean()),
        "k_policy_mean": float(k_pi.mean()),
        "k_uniform_mean": float(k_uniform.mean()),
        # mean |a_data − tanh(μ_π(s))| per joint, over joints: how far from the data the actor acts
        "policy_gap_per_joint": float(gap_per_joint.mean()),
        "share_data_values_on_bound": float(data_on_bound.mean()),
        "share_policy_values_on_bound": float((pi_actions.abs() >= 1.0 - ACTION_EPS).float().mean()),
        "k_mean_at_default_c": k_defaults,
        "behavior_std_mean": float(b_log_std.exp().mean()),
    }


def main(argv: list[str] | None = None) -> int:
    from reevaluate import final_model

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--results", type=Path, default=HERE / "results" / "long")
    parser.add_argument("--checkpoints", type=Path, nargs="*", default=[], help="step-N checkpoint folders")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "long_density_profile.json")
    parser.add_argument("--n-samples", type=int, default=20_000)
    parser.add_argument(
        "--bounds",
        nargs="*",
        default=None,
        metavar="DATASET",
        help="datasets whose action values on the bounds to count (no names: the runs' datasets)",
    )
    args = parser.parse_args(argv)

    import torch as th

    th.set_num_threads(1)
    old = json.loads(args.out.read_text()) if args.out.is_file() else {}
    previous = old.get("runs", [])
    runs = {(r["algo"], r["task"], r["seed"], r.get("step")): r for r in previous}
    todo = []
    for path in sorted(args.results.glob("*.json")):
        record = json.loads(path.read_text())
        if not record.get("resolved_hyperparams", {}).get("relaxation") or "run_path" not in record:
            continue
        model = final_model(record)
        if model is not None:
            todo.append(((record["algo"], record["task"], record["seed"], None), model))
    for folder in args.checkpoints:
        meta = json.loads((folder / "meta.json").read_text())
        step = int(folder.name.removeprefix("step-"))
        todo.append(((meta["algo"], meta["dataset"], meta["seed"], step), folder / "model.zip"))
    for key, model in todo:
        algo, task, seed, step = key
        runs[key] = {
            "algo": algo,
            "task": task,
            "seed": seed,
            "step": step,
            **density_profile(model, task, args.n_samples),
        }
    rows = [runs[k] for k in sorted(runs, key=lambda k: (k[0], k[1], k[2], k[3] or 0))]
    bounds = {b["task"]: b for b in old.get("action_bounds", [])}
    if args.bounds is not None:
        for task in args.bounds or sorted({r["task"] for r in rows}):
            bounds[task] = action_bounds(task)
    out = {"runs": rows, **({"action_bounds": [bounds[t] for t in sorted(bounds)]} if bounds else {})}
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(
        "| model | |A| | log ρ | log C | log π_β' at data: q05 / q50 / q95 | at π's mean: q50 | "
        "data with k > 0 | policy with k > 0 | k data | k policy |"
    )
    print("|" + "---|" * 10)
    for r in rows:
        d, p = r["log_density_data"], r["log_density_policy"]
        at = "final" if r["step"] is None else f"step {r['step']}"
        print(
            f"| {r['algo']} {r['task']} s{r['seed']} ({at}) | {r['action_dim']} | "
            f"{r['log_uniform_density']:.2f} | "
            f"{r['log_c']:.2f} | {d['q05']:.1f} / {d['q50']:.1f} / {d['q95']:.1f} | {p['q50']:.1f} | "
            f"{r['share_data_penalised']:.1%} | {r['share_policy_penalised']:.1%} | {r['k_data_mean']:.3f} | "
            f"{r['k_policy_mean']:.3f} |"
        )
    if bounds:
        print("\n| dataset | |A| | values on ±1 | within 1e-4 | within 1e-3 | transitions with one on ±1 |")
        print("|" + "---|" * 6)
        for b in bounds.values():
            print(
                f"| {b['task']} | {b['action_dim']} | {b['share_values_on_bound']:.1%} | "
                f"{b['share_values_within_0.0001']:.1%} | {b['share_values_within_0.001']:.1%} | "
                f"{b['share_transitions_with_value_on_bound']:.1%} |"
            )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
