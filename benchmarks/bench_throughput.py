"""Gradient steps per second of RCQL and CQL mode, eager and compiled, against a plain PyTorch CQL(H) step.

For Hopper (11, 3) and HalfCheetah (17, 6) dimensions, batch 256, the default networks, at each thread
count of ``--threads`` in one run:

- ``plain``: a minimal CQL(H) step written here in plain PyTorch (two separate ``nn.Sequential``
  critics with targets, the same proposals and shapes, observation repeated per sampled action), fp32;
- ``cql-*`` / ``rcql-*``: ``RCQL._train_step`` (``cql`` = both switches off), fp32 and bf16, eager and
  with ``compile=True`` (``-c``; ``-ma``: ``compile="max-autotune-no-cudagraphs"``);
- ``floor``: the step's matrix-multiply FLOPs (from the network shapes and sample counts) divided by
  the GEMM throughput measured here at the same shapes.

The variants are timed in interleaved rounds (every variant a few steps per round, round after round),
and each ratio is the median over rounds of the two rates measured in the same round, so that a change
in the machine's load hits both sides of a ratio alike. On CPU at one thread the rates are also taken
in process CPU time (``*_cpu``), which leaves out the time the process waited for a core that other
work held. A profile of each step (CPU, first thread count) splits it into matrix products and the rest;
``bound_steps_per_s`` is the step's speed if every matrix product ran at the floor and the rest stayed
as measured.

RCQL's figure includes the stored-Q refresh and the π_β' copy amortised over ``behavior_refit_freq``;
its extra work is its step time over CQL mode's (same precision and compilation), in the same rounds.

    python benchmarks/bench_throughput.py --threads 1 2 --out benchmarks/results/throughput.json
    python benchmarks/bench_throughput.py --device cuda   # writes benchmarks/results/throughput_cuda.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from torch import nn

from rcql_sb3 import RCQL
from rcql_sb3.experiment.records import git_commit, machine_info
from rcql_sb3.hardware import cpu_flags

DIMS = {"hopper": (11, 3), "halfcheetah": (17, 6)}
HIDDEN = [256, 256]
BATCH = 256
N_SAMPLES = 10
VARIANTS = (
    "cql-fp32",
    "cql-fp32-c",
    "rcql-fp32",
    "rcql-fp32-c",
    "cql-bf16",
    "cql-bf16-c",
    "rcql-bf16",
    "rcql-bf16-c",
)


def synthetic_dataset(obs_dim: int, act_dim: int, n: int = 100_000, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    obs = rng.standard_normal((n + 1, obs_dim)).astype(np.float32)
    terminals = np.zeros(n, dtype=bool)
    timeouts = np.zeros(n, dtype=bool)
    timeouts[999::1000] = True
    return {
        "observations": obs[:-1],
        "next_observations": obs[1:],
        "actions": rng.uniform(-0.99, 0.99, (n, act_dim)).astype(np.float32),
        "rewards": rng.standard_normal(n).astype(np.float32),
        "terminals": terminals,
        "timeouts": timeouts,
    }


def box_env(obs_dim: int, act_dim: int) -> gym.Env:
    class _Env(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)

        def reset(self, *, seed=None, options=None):
            return np.zeros(obs_dim, np.float32), {}

        def step(self, action):
            return np.zeros(obs_dim, np.float32), 0.0, False, False, {}

    return _Env()


def mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class PlainCQL:
    """A textbook CQL(H) step: separate critics, obs repeated for every sampled action."""

    def __init__(self, obs_dim: int, act_dim: int, device: str = "cpu") -> None:
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.actor = mlp([obs_dim, *HIDDEN, 2 * act_dim]).to(device)
        self.critics = [mlp([obs_dim + act_dim, *HIDDEN, 1]).to(device) for _ in range(2)]
        self.targets = [mlp([obs_dim + act_dim, *HIDDEN, 1]).to(device) for _ in range(2)]
        for c, t in zip(self.critics, self.targets, strict=True):
            t.load_state_dict(c.state_dict())
        self.actor_opt = th.optim.Adam(self.actor.parameters(), lr=3e-5)
        self.critic_opt = th.optim.Adam([p for c in self.critics for p in c.parameters()], lr=3e-4)
        self.log_alpha = th.zeros(1, device=device, requires_grad=True)
        self.alpha_opt = th.optim.Adam([self.log_alpha], lr=3e-5)

    def policy(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        mean, log_std = self.actor(obs).chunk(2, dim=-1)
        log_std = log_std.clamp(-20, 2)
        u = mean + th.randn_like(mean) * log_std.exp()
        logp = th.distributions.Normal(mean, log_std.exp()).log_prob(u).sum(-1)
        logp = logp - (2 * (math.log(2) - u - nn.functional.softplus(-2 * u))).sum(-1)
        return th.tanh(u), logp

    def q(self, net: nn.Module, obs: th.Tensor, act: th.Tensor) -> th.Tensor:
        return net(th.cat([obs, act], dim=-1)).squeeze(-1)

    def step(self, obs, act, rew, next_obs, done) -> None:
        b, n = obs.shape[0], N_SAMPLES
        pi, logp = self.policy(obs)
        alpha_loss = -(self.log_alpha * (logp + self.act_dim).detach()).mean()
        alpha = self.log_alpha.exp().detach()
        actor_loss = (alpha * logp - th.min(*[self.q(c, obs, pi) for c in self.critics])).mean()
        with th.no_grad():
            next_pi, _ = self.policy(next_obs)
            target = rew + 0.99 * (1 - done) * th.min(*[self.q(t, next_obs, next_pi) for t in self.targets])
            obs_rep = obs.repeat_interleave(n, 0)
            next_rep = next_obs.repeat_interleave(n, 0)
            rand = th.rand(b * n, self.act_dim, device=obs.device) * 2 - 1
            cur, cur_logp = self.policy(obs_rep)
            nxt, nxt_logp = self.policy(next_rep)
        critic_loss = 0.0
        for c in self.critics:
            q_data = self.q(c, obs, act)
            q_rand = self.q(c, obs_rep, rand).view(b, n) + self.act_dim * math.log(2)
            q_cur = self.q(c, obs_rep, cur).view(b, n) - cur_logp.view(b, n)
            q_next = self.q(c, obs_rep, nxt).view(b, n) - nxt_logp.view(b, n)
            lse = th.logsumexp(th.cat([q_rand, q_next, q_cur], dim=1), dim=1)
            critic_loss = critic_loss + 5.0 * (lse - q_data).mean() + 0.5 * ((q_data - target) ** 2).mean()
        self.alpha_opt.zero_grad()
        alpha_loss.backward()
        self.alpha_opt.step()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.actor_opt.step()
        self.critic_opt.step()
        with th.no_grad():
            for c, t in zip(self.critics, self.targets, strict=True):
                for p, tp in zip(c.parameters(), t.parameters(), strict=True):
                    tp.mul_(0.995).add_(p, alpha=0.005)


def mlp_flops(rows: int, sizes: list[int]) -> float:
    return float(sum(2 * rows * a * b for a, b in zip(sizes[:-1], sizes[1:], strict=True)))


def step_matmul_flops(obs_dim: int, act_dim: int, rcql: bool) -> float:
    """Multiply-add FLOPs of one step; backward counted as 2× forward for trained networks."""
    pairs = BATCH * (3 * N_SAMPLES + 1)
    q_sizes = [obs_dim + act_dim, *HIDDEN, 1]
    pi_sizes = [obs_dim, *HIDDEN, 2 * act_dim]
    flops = 2 * 3 * mlp_flops(pairs, q_sizes)  # two critics on all pairs, fwd + bwd
    flops += 2 * 3 * mlp_flops(BATCH, q_sizes)  # actor loss through both critics
    flops += 2 * mlp_flops(BATCH, q_sizes)  # target critics
    flops += 3 * mlp_flops(BATCH, pi_sizes) + mlp_flops(BATCH, pi_sizes)  # actor at s (trained), at s'
    if rcql:
        flops += 3 * mlp_flops(BATCH, pi_sizes) + mlp_flops(BATCH, pi_sizes)  # π_ψ update, π_β' for k
    return flops


def gemm_seconds(
    obs_dim: int, act_dim: int, rcql: bool, dtype: th.dtype, repeats: int = 10, device: str = "cpu"
) -> float:
    """Time of the step's GEMMs alone at its shapes (forward shapes, ×3 for trained ones)."""
    pairs = BATCH * (3 * N_SAMPLES + 1)
    shapes = []
    q_sizes = [obs_dim + act_dim, *HIDDEN, 1]
    pi_sizes = [obs_dim, *HIDDEN, 2 * act_dim]
    for rows, sizes, count in (
        (pairs, q_sizes, 6),
        (BATCH, q_sizes, 8),
        (BATCH, pi_sizes, 4 + (4 if rcql else 0)),
    ):
        for a, b in zip(sizes[:-1], sizes[1:], strict=True):
            shapes.append((rows, a, b, count))
    mats = [
        (th.randn(r, a, dtype=dtype, device=device), th.randn(a, b, dtype=dtype, device=device), c)
        for r, a, b, c in shapes
    ]
    for x, w, _ in mats:
        x @ w
    synchronize(device)
    start = time.perf_counter()
    for _ in range(repeats):
        for x, w, c in mats:
            for _ in range(c):
                x @ w
    synchronize(device)
    return (time.perf_counter() - start) / repeats


def synchronize(device: str) -> None:
    if device == "cuda":
        th.cuda.synchronize()


GEMM_OPS = ("aten::mm", "aten::bmm", "aten::baddbmm", "aten::addmm", "aten::addbmm")


def gemm_fraction(fn, steps: int) -> float:
    """Share of the ops' own CPU time that the matrix products take, from a profile of ``steps`` calls."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(steps):
            fn()
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    gemm = sum(e.self_cpu_time_total for e in events if e.key in GEMM_OPS)
    return gemm / total if total else float("nan")


def make_model(variant: str, obs_dim: int, act_dim: int, dataset, device: str) -> RCQL:
    """A model of ``variant`` (``{cql|rcql}-{fp32|bf16}[-c|-ma]``) after pre-training (0 steps)."""
    mode, precision, *compiled = variant.split("-")
    switches = dict(relaxation=False, optimality_weighting=False) if mode == "cql" else {}
    compile_option = {(): False, ("c",): True, ("ma",): "max-autotune-no-cudagraphs"}[tuple(compiled)]
    model = RCQL(
        "MlpPolicy",
        box_env(obs_dim, act_dim),
        dataset=dataset,
        behavior_pretrain_steps=0,
        precision=precision,
        compile=compile_option,
        seed=0,
        device=device,
        **switches,
    )
    model.learn(0)  # pre-training (0 steps): stored Q, π_β' copy
    return model


def interleaved_rates(fns: dict, rounds: int, steps: int, device: str) -> tuple[dict, dict]:
    """Steps/s of every function in each round, in wall-clock and in process CPU time."""
    wall = {name: [] for name in fns}
    cpu = {name: [] for name in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            fn()  # the first call of a round is not timed (caches, the previous variant's memory)
            synchronize(device)
            cpu_start, start = time.process_time(), time.perf_counter()
            for _ in range(steps):
                fn()
            synchronize(device)
            wall[name].append(steps / (time.perf_counter() - start))
            cpu[name].append(steps / (time.process_time() - cpu_start))
    return wall, cpu


def median_ratio(rates: dict, name: str, reference: str) -> float:
    return statistics.median(a / b for a, b in zip(rates[name], rates[reference], strict=True))


def extra_fraction(rates: dict, rcql: str, cql: str, amortised: float) -> float:
    """Median over rounds of RCQL's step time (plus its amortised refresh) over CQL mode's, minus 1."""
    return statistics.median(
        (1.0 / r + amortised) * c - 1.0 for r, c in zip(rates[rcql], rates[cql], strict=True)
    )


def bench_task(task: str, variants: list[str], args, threads: int, profile: bool) -> list[dict]:
    obs_dim, act_dim = DIMS[task]
    device = args.device
    data = synthetic_dataset(obs_dim, act_dim)
    plain = PlainCQL(obs_dim, act_dim, device)
    batch = [
        th.as_tensor(data[k][:BATCH], device=device)
        for k in ("observations", "actions", "rewards", "next_observations")
    ]
    done = th.zeros(BATCH, device=device)
    fns = {"plain-fp32": lambda: plain.step(*batch, done)}
    models, compile_s, refresh = {}, {}, {}
    for variant in variants:
        model = make_model(variant, obs_dim, act_dim, data, device)
        buffer = model.replay_buffer
        start = time.perf_counter()
        model._train_step(buffer.sample(BATCH))  # a compiled variant compiles here
        synchronize(device)
        compile_s[variant] = time.perf_counter() - start
        if model._compile_failed:
            raise RuntimeError(f"{variant}: compilation failed, see the warning above")
        if model.uses_behavior:
            start = time.perf_counter()
            model._refit_callback.refit()
            synchronize(device)
            refresh[variant] = time.perf_counter() - start
        models[variant] = model
        fns[variant] = lambda model=model, buffer=buffer: model._train_step(buffer.sample(BATCH))
        print(f"{task:12s} {variant:12s} first step {compile_s[variant]:6.1f} s", flush=True)
    wall, cpu = interleaved_rates(fns, args.rounds, args.steps, device)
    use_cpu = device == "cpu" and threads == 1
    rows = []
    for name in fns:
        mode, precision, *compiled = name.split("-")
        row = {
            "task": task,
            "threads": threads,
            "name": name,
            "precision": precision,
            "compiled": "-".join(compiled) or None,
            "steps_per_s": statistics.median(wall[name]),
            "ratio_vs_plain": median_ratio(wall, name, "plain-fp32"),
            "rounds_steps_per_s": wall[name],
        }
        if use_cpu:
            row["steps_per_s_cpu"] = statistics.median(cpu[name])
            row["ratio_vs_plain_cpu"] = median_ratio(cpu, name, "plain-fp32")
        if name in models:
            row["first_step_s"] = compile_s[name]
            eager = f"{mode}-{precision}"
            if compiled and eager in fns:
                row["ratio_vs_eager"] = median_ratio(wall, name, eager)
                if use_cpu:
                    row["ratio_vs_eager_cpu"] = median_ratio(cpu, name, eager)
        if name in refresh:
            model = models[name]
            amortised = refresh[name] / model.behavior_refit_freq
            row.update(refresh_s=refresh[name], refresh_transitions=model.replay_buffer.size())
            cql = name.replace("rcql", "cql", 1)
            if cql in fns:
                row["extra_vs_cql"] = extra_fraction(wall, name, cql, amortised)
                if use_cpu:
                    row["extra_vs_cql_cpu"] = extra_fraction(cpu, name, cql, amortised)
        if profile:
            fn = fns[name]
            is_rcql = mode == "rcql"
            floor_s = gemm_seconds(
                obs_dim, act_dim, is_rcql, {"fp32": th.float32, "bf16": th.bfloat16}[precision]
            )
            frac = gemm_fraction(fn, steps=2)
            step_s = 1.0 / row.get("steps_per_s_cpu", row["steps_per_s"])
            gemm_s = step_s * frac
            # Upper bound on this step's speed with its matrix products at the measured floor (or as
            # measured, where the step's own GEMM shapes already run faster than the floor's).
            bound = 1.0 / (min(floor_s, gemm_s) + step_s - gemm_s)
            plain_s = 1.0 / rows[0].get("steps_per_s_cpu", rows[0]["steps_per_s"]) if rows else step_s
            row.update(
                gemm_fraction=frac,
                gemm_s=gemm_s,
                non_gemm_s=step_s - gemm_s,
                floor_gemm_s=floor_s,
                gemm_efficiency=floor_s / gemm_s,
                step_gflop=step_matmul_flops(obs_dim, act_dim, is_rcql) / 1e9,
                bound_steps_per_s=bound,
                bound_ratio_vs_plain=bound * plain_s,
            )
        rows.append(row)
        line = f"{task:12s} {threads}t {name:12s} {row['steps_per_s']:6.2f} steps/s"
        line += f"  x{row['ratio_vs_plain']:.2f}"
        if use_cpu:
            line += f"  (cpu time: {row['steps_per_s_cpu']:6.2f} steps/s  x{row['ratio_vs_plain_cpu']:.2f})"
        if "ratio_vs_eager" in row:
            line += f"  x{row.get('ratio_vs_eager_cpu', row['ratio_vs_eager']):.2f} vs eager"
        if "extra_vs_cql" in row:
            line += f"  extra vs CQL {100 * row.get('extra_vs_cql_cpu', row['extra_vs_cql']):.1f}%"
        if profile:
            line += (
                f"\n{'':20s} GEMM {1e3 * row['gemm_s']:.1f} ms ({100 * row['gemm_efficiency']:.0f}% of floor"
                f" speed) + other {1e3 * row['non_gemm_s']:.1f} ms; GEMMs at the floor: at most"
                f" {row['bound_steps_per_s']:.1f} steps/s = x{row['bound_ratio_vs_plain']:.2f} vs plain"
            )
        print(line, flush=True)
    for model in models.values():
        del model
    return rows


def first_layer_comparison(obs_dim: int, act_dim: int, repeats: int = 5) -> dict:
    """
    Fwd+bwd of the fused critic on B·(3n+1) pairs (fp32, bf16), first layer concatenated (as built) or
    split into a state part once per state and an action part per pair (``q_repeated_split``).
    """
    from rcql_sb3.policies import EnsembleCritic

    critic = EnsembleCritic(
        gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32),
        gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32),
        net_arch=HIDDEN,
        features_extractor=nn.Flatten(),
        features_dim=obs_dim,
    )
    obs = th.randn(BATCH, obs_dim)
    actions = th.rand(BATCH, 3 * N_SAMPLES + 1, act_dim) * 2 - 1
    out = {}
    for precision in ("fp32", "bf16"):
        for name, fn in (("concat", critic.q_repeated), ("split", critic.q_repeated_split)):

            def step(fn=fn, precision=precision):
                with th.autocast("cpu", dtype=th.bfloat16, enabled=precision == "bf16"):
                    q = fn(obs, actions)
                q.sum().backward()

            step()
            start = time.perf_counter()
            for _ in range(repeats):
                step()
            out[f"{name}-{precision}-ms"] = 1e3 * (time.perf_counter() - start) / repeats
    return out


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", default=None, help="default: benchmarks/results/throughput[_cuda].json")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--threads", type=int, nargs="+", default=[1], help="torch thread counts, in turn")
    parser.add_argument("--tasks", nargs="+", default=list(DIMS))
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), help=f"of {VARIANTS} (and -ma)")
    parser.add_argument(
        "--variants-after-first", nargs="+", default=None, help="variants at the later thread counts"
    )
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds")
    parser.add_argument("--steps", type=int, default=3, help="timed steps per variant and round")
    parser.add_argument(
        "--first-layer",
        action="store_true",
        help="also time the critic with its first layer split into state and action parts (CPU)",
    )
    parser.add_argument(
        "--note", default="", help="free text saved with the results (e.g. the machine's load)"
    )
    args = parser.parse_args()
    if args.device == "cuda" and not th.cuda.is_available():
        parser.error(
            f"--device cuda: torch {th.__version__} sees no CUDA device (built with CUDA: "
            f"{th.version.cuda or 'no'}); run it on a machine with an NVIDIA GPU and torch's CUDA build"
        )
    out = args.out or f"benchmarks/results/throughput{'_cuda' if args.device == 'cuda' else ''}.json"
    th.manual_seed(0)
    rows = []
    first_layers = {}
    started = time.perf_counter()
    for index, threads in enumerate(args.threads):
        th.set_num_threads(threads)
        variants = (
            args.variants if index == 0 or args.variants_after_first is None else args.variants_after_first
        )
        for task in args.tasks:
            # Compiled kernels are specialised on the thread count: fresh models compile for each.
            rows += bench_task(task, variants, args, threads, profile=index == 0 and args.device == "cpu")
            if args.first_layer and index == 0 and args.device == "cpu":
                first_layers[task] = first_layer_comparison(*DIMS[task])
                print(f"{task:12s} critic fwd+bwd (ms): {first_layers[task]}", flush=True)
    commit = git_commit()  # the checkout of the rcql_sb3 that runs
    result = {
        "machine": {
            **machine_info(),
            "cpu_flags": cpu_flags(),
            "device": th.cuda.get_device_name() if args.device == "cuda" else "cpu",
            "load_average_at_end": os.getloadavg(),
        },
        "note": args.note,
        "commit": commit,
        "wall_s": time.perf_counter() - started,
        "batch_size": BATCH,
        "n_action_samples": N_SAMPLES,
        "hidden": HIDDEN,
        "rounds": args.rounds,
        "steps_per_round": args.steps,
        "results": rows,
    }
    if first_layers:
        result["critic_first_layer_ms"] = first_layers
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps(result, indent=2))
    print(f"wrote {out} ({result['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
