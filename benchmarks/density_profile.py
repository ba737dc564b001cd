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
- k's mean at data and policy actions (as the runs' own diagnostics).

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


def density_profile(model_path: Path, task: str, n_samples: int = 20_000, seed: int = 0) -> dict:
    """π_β''s log-density at the data's and the actor's actions against log C, for one RCQL model zip."""
    import torch as th

    from rcql_sb3 import RCQL
    from rcql_sb3.data import load_dataset
    from rcql_sb3.policies import squashed_gaussian_log_prob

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
    log_c = float(model._log_c)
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
        "behavior_std_mean": float(b_log_std.exp().mean()),
    }


def main(argv: list[str] | None = None) -> int:
    from reevaluate import final_model

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--results", type=Path, default=HERE / "results" / "long")
    parser.add_argument("--checkpoints", type=Path, nargs="*", default=[], help="step-N checkpoint folders")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "long_density_profile.json")
    parser.add_argument("--n-samples", type=int, default=20_000)
    args = parser.parse_args(argv)

    import torch as th

    th.set_num_threads(1)
    previous = json.loads(args.out.read_text()).get("runs", []) if args.out.is_file() else []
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
    args.out.write_text(json.dumps({"runs": rows}, indent=1) + "\n")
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
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
