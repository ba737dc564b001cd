"""What subnormal floats cost a training step, against flushing them to zero (``rcql_sb3/denormals.py``).

Subnormals appear only in trained models (a fresh critic ranks sampled actions close together), so
this script times the steps of saved checkpoints, e.g. the 100k runs' taken out of the git history:

    git archive <commit> benchmarks/results/long/checkpoints | tar -x -C /tmp/old
    python benchmarks/bench_denormal.py --minari-path ../shared/minari \\
        --checkpoints /tmp/old/benchmarks/results/long/checkpoints/*/step-*

Per checkpoint, in one process at one thread: the model is loaded with its dataset, then ``--rounds``
rounds of ``--steps`` gradient steps (``RCQL._train_step`` on fresh batches) alternate between
"plain" (torch's default: subnormals computed exactly) and "flush" (``torch.set_flush_denormal``,
what ``RCQL.train`` does). Rates are in process CPU time, so time spent waiting for a core while
other jobs run is left out; the ratio is the median of same-round ratios. ``--compile`` also times
the compiled step (``compile=True``, after its compilation). Before timing, one eager step counts the
subnormal values among the gradients flowing out of every batched matrix product (the critics' and
the actor's layers) and the CQL log-sum-exp's softmax weights that are subnormal, with the median
spread of a state's sampled Q values; and one step from the same state, batch and random draws is
taken both ways, to say how far apart flushing puts the parameters (the largest difference, relative
to the largest change the step made).

Results: a table on stdout and ``--out`` (JSON, default results/denormal.json).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SMALLEST_NORMAL = 1.1754944e-38  # float32


def count_subnormals(model, batch_size: int) -> dict:
    """One eager step's subnormal values: in the backward of every ``baddbmm`` and in CQL's softmax."""
    import torch as th

    def subnormal(t: th.Tensor) -> int:
        t = t.detach().float()
        return int(((t != 0) & (t.abs() < SMALLEST_NORMAL)).sum())

    grads, softmax, spreads = [0, 0], [0, 0], []
    baddbmm, logsumexp = th.baddbmm, th.logsumexp

    def counted_baddbmm(*args, **kwargs):
        out = baddbmm(*args, **kwargs)
        if out.requires_grad:

            def hook(grad):
                grads[0] += subnormal(grad)
                grads[1] += grad.numel()

            out.register_hook(hook)
        return out

    def counted_logsumexp(x, dim, keepdim=False):
        weights = th.softmax(x.detach().float(), dim=dim)
        softmax[0] += subnormal(weights)
        softmax[1] += weights.numel()
        spread = x.detach().amax(dim) - x.detach().amin(dim)
        spreads.append(float(spread.float().median()))
        return logsumexp(x, dim=dim, keepdim=keepdim)

    th.baddbmm, th.logsumexp = counted_baddbmm, counted_logsumexp
    try:
        for optimizer in model._optimizers().values():
            optimizer.zero_grad()
        model._backward(model.replay_buffer.sample(batch_size))
    finally:
        th.baddbmm, th.logsumexp = baddbmm, logsumexp
    for optimizer in model._optimizers().values():
        optimizer.zero_grad()
    return {
        "backward_subnormal": grads[0],
        "backward_values": grads[1],
        "softmax_subnormal": softmax[0],
        "softmax_values": softmax[1],
        "q_spread_median": statistics.median(spreads) if spreads else None,
    }


def step_difference(model, batch_size: int) -> float:
    """
    How far one flushed step lands from the plain step, from the same state, batch and random draws:
    the largest parameter difference, relative to the largest change the plain step made.
    """
    import copy

    import torch as th

    state = copy.deepcopy(model.policy.state_dict())
    optimizers = {name: copy.deepcopy(o.state_dict()) for name, o in model._optimizers().items()}
    log_ent = model.log_ent_coef.detach().clone() if model.log_ent_coef is not None else None
    batch = model.replay_buffer.sample(batch_size)
    after = {}
    for flush in (False, True):
        model.policy.load_state_dict(state)
        for name, optimizer in model._optimizers().items():
            optimizer.load_state_dict(copy.deepcopy(optimizers[name]))  # it keeps the given tensors
        if log_ent is not None:
            with th.no_grad():
                model.log_ent_coef.copy_(log_ent)
        th.manual_seed(0)
        th.set_flush_denormal(flush)
        model._train_step(batch)
        th.set_flush_denormal(False)
        after[flush] = {k: v.detach().clone() for k, v in model.policy.state_dict().items()}
    moved = max(
        float((after[False][k] - state[k]).abs().max()) for k in state if state[k].is_floating_point()
    )
    apart = max(
        float((after[True][k] - after[False][k]).abs().max()) for k in state if state[k].is_floating_point()
    )
    return apart / moved if moved > 0 else 0.0


def time_checkpoint(folder: Path, compile_step: bool, steps: int, rounds: int) -> dict:
    """Plain against flush rounds of one checkpoint's model, eager or compiled."""
    import gymnasium as gym
    import torch as th
    from stable_baselines3.common.logger import configure

    from rcql_sb3 import RCQL
    from rcql_sb3.checkpoint import META_FILE, MODEL_FILE

    meta = json.loads((folder / META_FILE).read_text())
    env_id = "HalfCheetah-v5" if "halfcheetah" in meta["dataset"] else "Hopper-v5"
    model = RCQL.load(
        folder / MODEL_FILE, env=gym.make(env_id), device="cpu", dataset=meta["dataset"], compile=compile_step
    )
    model.set_logger(configure(None, []))
    batch = model.batch_size
    counts = {}
    if not compile_step:
        counts = {**count_subnormals(model, batch), "step_difference": step_difference(model, batch)}

    def rate(n: int) -> float:
        started = time.process_time()
        for _ in range(n):
            model._train_step(model.replay_buffer.sample(batch))
        return n / (time.process_time() - started)

    first = time.perf_counter()
    rate(2)  # warm-up (the compiled step compiles here)
    warm_up_s = time.perf_counter() - first
    plain, flush = [], []
    for _ in range(rounds):
        for mode, into in (("plain", plain), ("flush", flush)):
            th.set_flush_denormal(mode == "flush")
            into.append(rate(steps))
    th.set_flush_denormal(False)
    return {
        "checkpoint": str(folder),
        "algo": meta.get("algo"),
        "dataset": meta["dataset"],
        "step": meta["step"],
        "variant": "compiled" if compile_step else "eager",
        "warm_up_s": round(warm_up_s, 1),
        "plain_steps_per_cpu_s": plain,
        "flush_steps_per_cpu_s": flush,
        "ratio": statistics.median(f / p for f, p in zip(flush, plain, strict=True)),
        **counts,
    }


def table(rows: list[dict]) -> str:
    lines = [
        "| run | step | variant | plain steps/s | flush steps/s | × | subnormal in backward | in CQL softmax "
        "| Q spread | flushed step vs plain |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        run = f"{r['algo']} {r['dataset'].split('/', 1)[-1]}"
        if "backward_values" in r:
            grads = f"{100 * r['backward_subnormal'] / r['backward_values']:.2f}%"
            soft = f"{100 * r['softmax_subnormal'] / max(r['softmax_values'], 1):.2f}%"
            spread = f"{r['q_spread_median']:.0f}" if r["q_spread_median"] is not None else ""
            apart = f"{r['step_difference']:.1e}"
        else:
            grads = soft = spread = apart = ""
        lines.append(
            f"| {run} | {r['step']} | {r['variant']} | {statistics.median(r['plain_steps_per_cpu_s']):.2f} "
            f"| {statistics.median(r['flush_steps_per_cpu_s']):.2f} | ×{r['ratio']:.2f} | {grads} | {soft} "
            f"| {spread} | {apart} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoints", nargs="+", type=Path, required=True, help="checkpoint folders")
    parser.add_argument("--minari-path", help="MINARI_DATASETS_PATH for the checkpoints' datasets")
    parser.add_argument("--steps", type=int, default=12, help="gradient steps per round")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of plain, then flush")
    parser.add_argument("--compile", action="store_true", help="also time the compiled step")
    parser.add_argument("--out", type=Path, default=HERE / "results" / "denormal.json")
    args = parser.parse_args(argv)
    if args.minari_path:
        os.environ["MINARI_DATASETS_PATH"] = str(Path(args.minari_path).resolve())
    import torch as th

    th.set_num_threads(1)
    if not th.set_flush_denormal(True):
        print("this CPU cannot flush subnormals (torch.set_flush_denormal returned False)", file=sys.stderr)
        return 1
    th.set_flush_denormal(False)
    from rcql_sb3.experiment.records import git_commit, machine_info

    rows = []
    for folder in args.checkpoints:
        for compile_step in (False, True) if args.compile else (False,):
            rows.append(time_checkpoint(folder, compile_step, args.steps, args.rounds))
            print(table(rows[-1:]).splitlines()[-1], flush=True)
    print(table(rows))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result = {"machine": machine_info(), "commit": git_commit(), "threads": 1, "rows": rows}
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(result, indent=1) + "\n")
    tmp.replace(args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
