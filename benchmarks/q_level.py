"""Where a finished run's critic level comes from: its Bellman backup taken apart on the dataset.

The 100k halfcheetah-medium runs ended with both critics ~2,870 below the dataset's Monte-Carlo return
(FINDINGS §8). The penalty's gradient sums to zero over a state's actions and neither run backs up the
entropy term, so the level is set by the backup alone. This script measures the backup on a sample of
the dataset's transitions with each finished run's final model:

- ``bellman_residual``: mean of Q(s, a) − [r + γ (1 − d) min_j Q'_j(s', a'~π(s'))]; near 0 means the
  critic sits at the fixed point of its own backup, so a level shift comes from the target's terms;
- ``gap_data_minus_sampled``: mean of min_j Q'_j(s', a'_data) − min_j Q'_j(s', a'~π(s')), how far
  below the dataset's next action the sampled next action the backup uses is valued (split into
  ``gap_data_minus_mean`` and ``gap_mean_minus_sampled``: the policy's mean action, then its noise);
- ``twin_min_cost``: mean of (Q'_1 + Q'_2)/2 − min_j Q'_j at the sampled next action;
- ``implied_shift`` = −γ · gap / (1 − γ): the level that a per-step gap compounds to at the backup's
  fixed point, to set beside ``q_minus_mc``.

    python benchmarks/q_level.py --results benchmarks/results/long --out benchmarks/results/long_q_level.json

Run folders live under the ignored ``logs/``: the script keeps the entries of ``--out`` whose models
are not here (as ``reevaluate.py`` does).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def q_level(model_path: Path, task: str, n_samples: int = 20_000, seed: int = 0) -> dict:
    """The backup's terms for one model zip on ``n_samples`` transitions of ``task``."""
    import torch as th
    from run_quality import monte_carlo_returns

    from rcql_sb3 import RCQL
    from rcql_sb3.data import load_dataset

    data = load_dataset(task)
    model = RCQL.load(model_path, device="cpu", dataset=data)
    buffer = model.replay_buffer
    rng = np.random.default_rng(seed)
    idx = rng.choice(buffer.size(), size=min(n_samples, buffer.size()), replace=False)
    nxt = np.asarray(data.next_indices)[idx]
    has_next = th.as_tensor(nxt >= 0)
    batch = buffer.get_samples(th.as_tensor(idx))
    # The transition that follows each sampled one in its episode: its action is the data's a'.
    following = buffer.get_samples(th.as_tensor(np.where(nxt >= 0, nxt, 0)))
    gamma = model.gamma
    th.manual_seed(seed)
    with th.no_grad():
        q = model.critic.q_all(batch.observations, batch.actions).min(dim=0).values.squeeze(-1)
        a_next, log_prob = model.actor.action_log_prob(batch.next_observations)
        twins = model.critic_target.q_all(batch.next_observations, a_next).squeeze(-1)
        qt_sampled = twins.min(dim=0).values
        mean, log_std, _ = model.actor.get_action_dist_params(batch.next_observations)
        qt_mean = (
            model.critic_target.q_all(batch.next_observations, th.tanh(mean)).min(dim=0).values.squeeze(-1)
        )
        qt_data = (
            model.critic_target.q_all(following.observations, following.actions).min(dim=0).values.squeeze(-1)
        )
        rewards, dones = batch.rewards.squeeze(-1), batch.dones.squeeze(-1)
        target = rewards + gamma * (1 - dones) * qt_sampled
    gap = (qt_data - qt_sampled)[has_next].mean().item()
    mc = monte_carlo_returns(data.rewards, data.terminations, data.next_indices, gamma)[idx]
    return {
        "model": str(model_path),
        "n_samples": int(len(idx)),
        "q_data": q.mean().item(),
        "mc_return": float(mc.mean()),
        "q_minus_mc": float(q.mean().item() - mc.mean()),
        "reward_mean": rewards.mean().item(),
        "bellman_residual": (q - target).mean().item(),
        "gap_data_minus_sampled": gap,
        "gap_data_minus_mean": (qt_data - qt_mean)[has_next].mean().item(),
        "gap_mean_minus_sampled": (qt_mean - qt_sampled)[has_next].mean().item(),
        "twin_min_cost": (twins.mean(dim=0) - qt_sampled).mean().item(),
        "implied_shift": -gamma * gap / (1 - gamma),
        "policy_std": log_std.exp().mean().item(),
        # The squashed policy's entropy (SAC's temperature chases it to the target, −dim(A)), and how
        # close to the bounds its mean actions lie, where tanh's squashing makes the entropy small.
        "policy_entropy": -log_prob.mean().item(),
        "target_entropy": float(model.target_entropy)
        if isinstance(model.target_entropy, (int, float))
        else None,
        "mean_abs_mean_action": th.tanh(mean).abs().mean().item(),
        "mean_abs_data_action": batch.actions.abs().mean().item(),
        "ent_coef": float(th.exp(model.log_ent_coef).item())
        if model.log_ent_coef is not None
        else float(model.ent_coef_tensor.item()),
    }


def main(argv: list[str] | None = None) -> int:
    from reevaluate import final_model

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--results", type=Path, default=HERE / "results" / "long")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "long_q_level.json")
    parser.add_argument("--n-samples", type=int, default=20_000)
    args = parser.parse_args(argv)

    import torch as th

    th.set_num_threads(1)
    previous = json.loads(args.out.read_text()).get("runs", []) if args.out.is_file() else []
    runs = {(r["algo"], r["task"], r["seed"]): r for r in previous}
    for path in sorted(args.results.glob("*.json")):
        record = json.loads(path.read_text())
        if record.get("algo") == "bc" or "run_path" not in record:
            continue
        model = final_model(record)
        if model is None:
            continue
        key = (record["algo"], record["task"], record["seed"])
        runs[key] = {
            "algo": key[0],
            "task": key[1],
            "seed": key[2],
            **q_level(model, record["task"], args.n_samples),
        }
    rows = [runs[k] for k in sorted(runs)]
    args.out.write_text(json.dumps({"runs": rows}, indent=1) + "\n")
    cols = [
        "q_data",
        "mc_return",
        "q_minus_mc",
        "bellman_residual",
        "gap_data_minus_sampled",
        "implied_shift",
    ]
    cols += ["twin_min_cost", "policy_std", "policy_entropy", "mean_abs_mean_action", "ent_coef"]
    print("| run | " + " | ".join(cols) + " |")
    print("|" + "---|" * (len(cols) + 1))
    for r in rows:
        print(f"| {r['algo']} {r['task']} s{r['seed']} | " + " | ".join(f"{r[c]:.2f}" for c in cols) + " |")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
