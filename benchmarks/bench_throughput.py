"""Gradient steps per second of RCQL and CQL mode against a plain PyTorch CQL(H) step and the floor.

For Hopper (11, 3) and HalfCheetah (17, 6) dimensions, batch 256, the default networks, in one run:

- ``rcql`` / ``cql``: ``RCQL._train_step`` (``cql`` = both switches off), fp32 and bf16;
- ``plain``: a minimal CQL(H) step written here in plain PyTorch (two separate ``nn.Sequential``
  critics with targets, the same proposals and shapes, observation repeated per sampled action);
- ``floor``: the step's matrix-multiply FLOPs (from the network shapes and sample counts) divided by
  the GEMM throughput measured here at the same shapes.

A profile of each step splits it into matrix products and the rest; ``bound_steps_per_s`` is the
step's speed if every matrix product ran at the floor and the rest stayed as measured.

RCQL's figure includes the stored-Q refresh and the π_β' copy amortised over ``behavior_refit_freq``;
the fraction of its step spent on behavior-policy work (π_ψ update, k, refresh) is reported.

    python benchmarks/bench_throughput.py --out benchmarks/results/throughput.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch as th
from torch import nn

from rcql_sb3 import RCQL

DIMS = {"hopper": (11, 3), "halfcheetah": (17, 6)}
HIDDEN = [256, 256]
BATCH = 256
N_SAMPLES = 10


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

    def __init__(self, obs_dim: int, act_dim: int) -> None:
        self.obs_dim, self.act_dim = obs_dim, act_dim
        self.actor = mlp([obs_dim, *HIDDEN, 2 * act_dim])
        self.critics = [mlp([obs_dim + act_dim, *HIDDEN, 1]) for _ in range(2)]
        self.targets = [mlp([obs_dim + act_dim, *HIDDEN, 1]) for _ in range(2)]
        for c, t in zip(self.critics, self.targets, strict=True):
            t.load_state_dict(c.state_dict())
        self.actor_opt = th.optim.Adam(self.actor.parameters(), lr=3e-5)
        self.critic_opt = th.optim.Adam([p for c in self.critics for p in c.parameters()], lr=3e-4)
        self.log_alpha = th.zeros(1, requires_grad=True)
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
            rand = th.rand(b * n, self.act_dim) * 2 - 1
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


def gemm_seconds(obs_dim: int, act_dim: int, rcql: bool, dtype: th.dtype, repeats: int = 20) -> float:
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
    mats = [(th.randn(r, a, dtype=dtype), th.randn(a, b, dtype=dtype), c) for r, a, b, c in shapes]
    for x, w, _ in mats:
        x @ w
    start = time.perf_counter()
    for _ in range(repeats):
        for x, w, c in mats:
            for _ in range(c):
                x @ w
    return (time.perf_counter() - start) / repeats


def time_steps(fn, warmup: int, steps: int) -> float:
    for _ in range(warmup):
        fn()
    start = time.perf_counter()
    for _ in range(steps):
        fn()
    return steps / (time.perf_counter() - start)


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


def bench_model(name: str, obs_dim: int, act_dim: int, dataset, steps: int, **kwargs) -> dict:
    model = RCQL(
        "MlpPolicy",
        box_env(obs_dim, act_dim),
        dataset=dataset,
        behavior_pretrain_steps=0,
        seed=0,
        device="cpu",
        **kwargs,
    )
    model.learn(1)  # pre-training (0 steps), stored Q, refit callback attached
    buffer = model.replay_buffer
    sps = time_steps(lambda: model._train_step(buffer.sample(BATCH)), warmup=5, steps=steps)
    # The profile says how much of the step is matrix products; the rest (element-wise ops, dtype
    # casts, reductions, optimiser, Python) would remain even if every GEMM ran at the floor.
    frac = gemm_fraction(lambda: model._train_step(buffer.sample(BATCH)), steps=max(3, steps // 5))
    result = {"name": name, "steps_per_s_train_step": sps, "gemm_fraction": frac}
    if model.uses_behavior:
        start = time.perf_counter()
        model._refit_callback.refit()
        refresh = time.perf_counter() - start
        amortised = refresh / model.behavior_refit_freq
        step_s = 1.0 / sps + amortised
        # behavior work inside the step: time the same step with the behavior parts switched off
        relax, weight = model.relaxation, model.optimality_weighting
        model.relaxation = model.optimality_weighting = False
        sps_core = time_steps(lambda: model._train_step(buffer.sample(BATCH)), warmup=3, steps=steps)
        model.relaxation, model.optimality_weighting = relax, weight
        behavior_s = max(0.0, 1.0 / sps - 1.0 / sps_core) + amortised
        result.update(
            refresh_s=refresh,
            refresh_transitions=buffer.size(),
            steps_per_s=1.0 / step_s,
            behavior_fraction=behavior_s / step_s,
        )
    else:
        result["steps_per_s"] = sps
    return result


def critic_variants(
    obs_dim: int, act_dim: int, variants, repeats: int = 10, first_call: bool = False
) -> dict:
    """
    Time fwd+bwd of the fused critic on B·(3n+1) pairs, fp32 and bf16, for each ``(name, make_fn)``.

    ``make_fn(critic)`` returns the function of ``(obs, actions)`` to time; it is called once per precision
    (so a compiled variant is compiled afresh). With ``first_call`` the first call's time is reported too.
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
        for name, make_fn in variants:
            fn = make_fn(critic)

            def step(fn=fn, precision=precision):
                with th.autocast("cpu", dtype=th.bfloat16, enabled=precision == "bf16"):
                    q = fn(obs, actions)
                q.sum().backward()

            if first_call:
                start = time.perf_counter()
                step()  # a compiled variant compiles here
                out[f"{name}-{precision}-first-call-s"] = time.perf_counter() - start
            out[f"{name}-{precision}-ms"] = 1e3 / time_steps(step, 3, repeats)
    return out


def first_layer_comparison(obs_dim: int, act_dim: int) -> dict:
    """Concatenated first layer vs split (state part once per state)."""
    return critic_variants(
        obs_dim, act_dim, (("concat", lambda c: c.q_repeated), ("split", lambda c: c.q_repeated_split))
    )


def compile_comparison(obs_dim: int, act_dim: int) -> dict:
    """Eager against ``torch.compile`` (compile time in the first call)."""
    return critic_variants(
        obs_dim,
        act_dim,
        (("eager", lambda c: c.q_repeated), ("compiled", lambda c: th.compile(c.q_repeated))),
        first_call=True,
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", default="benchmarks/results/throughput.json")
    parser.add_argument("--steps", type=int, default=30, help="timed gradient steps per configuration")
    parser.add_argument("--tasks", nargs="+", default=list(DIMS))
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--compile", action="store_true", help="also time the critic under torch.compile")
    args = parser.parse_args()
    if args.threads:
        th.set_num_threads(args.threads)
    th.manual_seed(0)
    rows = []
    first_layers = {}
    compiled: dict[str, dict] = {}
    for task in args.tasks:
        obs_dim, act_dim = DIMS[task]
        data = synthetic_dataset(obs_dim, act_dim)
        plain = PlainCQL(obs_dim, act_dim)
        batch = [
            th.as_tensor(data[k][:BATCH]) for k in ("observations", "actions", "rewards", "next_observations")
        ]
        done = th.zeros(BATCH)
        plain_sps = time_steps(
            lambda plain=plain, batch=batch, done=done: plain.step(*batch, done), 3, args.steps
        )
        floors = {}
        for precision, dtype in (("fp32", th.float32), ("bf16", th.bfloat16)):
            for rcql in (False, True):
                secs = gemm_seconds(obs_dim, act_dim, rcql, dtype)
                floors[(precision, rcql)] = {
                    "gemm_s": secs,
                    "flops": step_matmul_flops(obs_dim, act_dim, rcql),
                    "gflops_per_s": step_matmul_flops(obs_dim, act_dim, rcql) / secs / 1e9,
                }
        layer = first_layer_comparison(obs_dim, act_dim)
        print(
            f"{task:12s} critic first layer fwd+bwd (ms): "
            + ", ".join(f"{k} {v:.1f}" for k, v in layer.items())
        )
        first_layers[task] = layer
        if args.compile:
            compiled[task] = compile_comparison(obs_dim, act_dim)
            print(
                f"{task:12s} critic fwd+bwd eager vs torch.compile: "
                + ", ".join(f"{k} {v:.1f}" for k, v in compiled[task].items())
            )
        configs = [
            ("cql-fp32", dict(relaxation=False, optimality_weighting=False, precision="fp32"), False, "fp32"),
            ("cql-bf16", dict(relaxation=False, optimality_weighting=False, precision="bf16"), False, "bf16"),
            ("rcql-fp32", dict(precision="fp32"), True, "fp32"),
            ("rcql-bf16", dict(precision="bf16"), True, "bf16"),
        ]
        for name, kwargs, is_rcql, precision in configs:
            res = bench_model(name, obs_dim, act_dim, data, args.steps, **kwargs)
            floor = floors[(precision, is_rcql)]
            step_s = 1.0 / res["steps_per_s"]
            gemm_s = step_s * res["gemm_fraction"]
            non_gemm_s = step_s - gemm_s
            # Upper bound on this step's speed with its matrix products at the measured floor (or as
            # measured, where the step's own GEMM shapes already run faster than the floor's).
            bound_sps = 1.0 / (min(floor["gemm_s"], gemm_s) + non_gemm_s)
            res.update(
                gemm_s=gemm_s,
                non_gemm_s=non_gemm_s,
                gemm_efficiency=floor["gemm_s"] / gemm_s,
                bound_steps_per_s=bound_sps,
                bound_ratio_vs_plain=bound_sps / plain_sps,
                task=task,
                plain_fp32_steps_per_s=plain_sps,
                floor_steps_per_s=1.0 / floor["gemm_s"],
                step_gflop=floor["flops"] / 1e9,
                gemm_gflops_per_s=floor["gflops_per_s"],
                ratio_vs_plain=res["steps_per_s"] / plain_sps,
                ratio_vs_floor=res["steps_per_s"] * floor["gemm_s"],
            )
            rows.append(res)
            print(
                f"{task:12s} {name:10s} {res['steps_per_s']:7.1f} steps/s  plain {plain_sps:6.1f}  "
                f"x{res['ratio_vs_plain']:.2f} vs plain  {100 * res['ratio_vs_floor']:5.1f}% of floor "
                f"({1.0 / floor['gemm_s']:.0f} steps/s, {floor['flops'] / 1e9:.2f} GFLOP)"
                + (f"  behavior {100 * res['behavior_fraction']:.1f}%" if "behavior_fraction" in res else "")
                + f"\n{'':23s} GEMM {1e3 * res['gemm_s']:.1f} ms"
                f" ({100 * res['gemm_efficiency']:.0f}% of floor speed)"
                f" + other {1e3 * res['non_gemm_s']:.1f} ms; GEMMs at the floor: at most"
                f" {res['bound_steps_per_s']:.1f} steps/s = x{res['bound_ratio_vs_plain']:.2f} vs plain",
                flush=True,
            )
    try:
        commit = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
        ).stdout.strip()
    except OSError:
        commit = None
    out = {
        "machine": {
            "platform": platform.platform(),
            "processor": platform.processor(),
            "cpus": os.cpu_count(),
            "torch": th.__version__,
            "threads": th.get_num_threads(),
        },
        "commit": commit,
        "batch_size": BATCH,
        "n_action_samples": N_SAMPLES,
        "hidden": HIDDEN,
        "results": rows,
        "critic_first_layer_ms": first_layers,
        "critic_compile": compiled,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
