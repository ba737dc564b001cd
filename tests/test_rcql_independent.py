"""RCQL's gradient step against an independent re-implementation written from SPEC.md.

Everything one RCQL step computes is written again here in plain float64 torch from the SPEC (and the
thesis equations it cites), and compared with the package on a real batch of its replay buffer with
trained networks (π_φ, Q_θ1,2, their targets, π_ψ ≠ π_β', stored Q, state clusters):

- the relaxation factor k = (1 − π_β'(a|s)/C)_+^α_r at the sampled and the data actions, with C = ρ,
  a given log C, and ``relax_log_c="auto"`` (C = a quantile of π_β'(a|s) over the dataset);
- the optimality weights w_i = exp(q_i/τ) / mean_{j∈C(i)} exp(q_j/τ), clipped, from the stored Q
  (= min_j Q̄_j(s_i, a_i) of the target critics at the last refit) and the cluster ids;
- the critic loss of Eq. 17 (relaxed CQL(H) penalty, compensation, weighted Bellman error), in the
  SPEC's reading (``penalty_form="logits_mean"``: k·Q inside CQL(H)'s log-sum-exp, E_μ[k] the plain
  mean over the proposals) and in the package's default reading (``"weighted"``: README "Readings"),
  every logged term, and its gradient with respect to each critic's weights;
- the Bellman target (π_φ(·|s'), min of the target critics, terminals only, optional entropy term);
- the actor loss (Eq. 16) and the entropy-coefficient loss (SAC), with their gradients;
- the behavior loss (Eq. 18, weighted NLL of π_ψ) and its gradient; the optimizer steps (torch's
  Adam on the reference gradients), the Polyak update, π_β' frozen between refits, π_β' ← π_ψ and
  the stored-Q refresh at each refit.

The package is used only to get the inputs (the batch, the networks' weights, the optimizer states,
the random numbers it draws) and its outputs (``_losses``, ``train``, ``compute_critic_loss``,
``relaxation_factor``, the buffer's weights); no package function computes an expected value. The
random numbers of a step are recorded as the package draws them (``torch.rand``/``torch.randn``) and
fed to the reference in the order RCQL._losses uses them: actor sample at s, target sample at s',
uniform proposals, π_φ(·|s') proposals, π_φ(·|s) proposals.

``test_a_wrong_term_is_caught`` shows that the comparison fails when one ingredient of the reference
is changed. The last test repeats the comparison on the shared Hopper-random data with the long run's
latest RCQL checkpoint; it is opt-in (``RCQL_INDEPENDENT_REAL_DATA=1``, about a minute: reading the
Minari file dominates) and skipped where ``../shared/minari`` or the checkpoint is absent
(``RCQL_SB3_SHARED`` and ``RCQL_INDEPENDENT_CHECKPOINT`` point elsewhere).
"""

from __future__ import annotations

import copy
import math
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback

from rcql_sb3 import RCQL
from rcql_sb3.checkpoint import latest_checkpoint

F64 = th.float64
# The package's documented conventions that the reference follows (not algorithm choices of the SPEC):
ACTION_EPS = 1e-4  # rcql_sb3.policies: actions are clamped this far inside (-1, 1) before atanh
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # SB3's SAC actor clamps its log-std head to this range

REPO = Path(__file__).resolve().parents[1]
# the checkout's ../shared (or $RCQL_SB3_SHARED), as tests/test_data.py finds it
SHARED_MINARI = Path(os.environ.get("RCQL_SB3_SHARED", REPO.parent / "shared")) / "minari"
CHECKPOINT_DIR = Path(
    os.environ.get(
        "RCQL_INDEPENDENT_CHECKPOINT",
        REPO / "benchmarks/results/long/checkpoints/rcql__hopper-random-v0__s1",
    )
)

BATCH = 32
N_SAMPLES = 4
SETTINGS = dict(
    batch_size=BATCH,
    n_action_samples=N_SAMPLES,
    behavior_pretrain_steps=60,
    behavior_refit_freq=20,
    learning_rate=1e-3,
    actor_learning_rate=3e-4,
    behavior_lr=2e-3,
    cql_alpha=2.5,
    relax_alpha=0.7,
    relax_log_c="auto",
    relax_c_quantile=0.6,
    weight_temperature=0.03,  # the tiny dataset's Q values differ by ~0.1: τ small enough for w to vary
    weight_clip=2.5,
    cluster_size=8,
    gamma=0.97,
    tau=0.02,
    policy_kwargs=dict(net_arch=dict(pi=[32, 32], qf=[32, 32])),
    seed=0,
    device="cpu",
)


# ---------------------------------------------------------------------------------------------------
# The reference implementation (float64, from the SPEC)
# ---------------------------------------------------------------------------------------------------


def _leaf(t: th.Tensor, grad: bool) -> th.Tensor:
    return t.detach().to(F64).clone().requires_grad_(grad)


class RefGaussianPolicy:
    """A tanh-Gaussian MLP policy (π_φ, π_ψ or π_β') rebuilt from an SB3 SAC ``Actor``'s weights."""

    def __init__(self, actor: th.nn.Module, grad: bool = False) -> None:
        sd = actor.state_dict()
        self.obs_mean = sd["features_extractor.obs_mean"].to(F64)
        self.obs_std = sd["features_extractor.obs_std"].to(F64)
        hidden = sorted({int(k.split(".")[1]) for k in sd if k.startswith("latent_pi.")})
        self.params = {}
        for i in hidden:
            for part in ("weight", "bias"):
                self.params[f"latent_pi.{i}.{part}"] = _leaf(sd[f"latent_pi.{i}.{part}"], grad)
        for head in ("mu", "log_std"):
            for part in ("weight", "bias"):
                self.params[f"{head}.{part}"] = _leaf(sd[f"{head}.{part}"], grad)
        self.hidden = hidden

    def dist(self, obs: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        x = (obs.to(F64) - self.obs_mean) / self.obs_std
        for i in self.hidden:
            x = th.relu(x @ self.params[f"latent_pi.{i}.weight"].T + self.params[f"latent_pi.{i}.bias"])
        mean = x @ self.params["mu.weight"].T + self.params["mu.bias"]
        log_std = x @ self.params["log_std.weight"].T + self.params["log_std.bias"]
        return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)


def ref_log_density(mean: th.Tensor, log_std: th.Tensor, actions: th.Tensor) -> th.Tensor:
    """log of the tanh-Gaussian density at actions a ∈ [-1, 1]: log N(atanh a) − Σ log(1 − a²)."""
    a = actions.to(F64).clamp(-1.0 + ACTION_EPS, 1.0 - ACTION_EPS)
    u = 0.5 * (th.log1p(a) - th.log1p(-a))
    normal = th.distributions.Normal(mean, log_std.exp()).log_prob(u)
    return (normal - th.log1p(-a * a)).sum(-1)


def ref_sample(mean: th.Tensor, log_std: th.Tensor, noise: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """a = tanh(mean + std·ε) and log π(a) = log N(u) + 2·Σ log cosh u (reparameterised)."""
    if noise.dim() == 3:  # (B, M, A): M samples per state
        mean, log_std = mean.unsqueeze(1), log_std.unsqueeze(1)
    u = mean + log_std.exp() * noise.to(F64)
    log_cosh = u.abs() + th.log1p(th.exp(-2.0 * u.abs())) - math.log(2.0)
    normal = th.distributions.Normal(mean, log_std.exp()).log_prob(u)
    return th.tanh(u), (normal + 2.0 * log_cosh).sum(-1)


class RefCritics:
    """The two Q networks (or their targets) rebuilt as separate float64 MLPs from the stacked ensemble."""

    def __init__(self, critic: th.nn.Module, grad: bool = False) -> None:
        sd = critic.state_dict()
        self.obs_mean = sd["features_extractor.obs_mean"].to(F64)
        self.obs_std = sd["features_extractor.obs_std"].to(F64)
        n_layers = len({k for k in sd if k.startswith("weights.")})
        n_critics = sd["weights.0"].shape[0]
        # per critic j, per layer l: W (in, out), b (out,)
        self.layers = [
            [
                (_leaf(sd[f"weights.{layer}"][j], grad), _leaf(sd[f"biases.{layer}"][j, 0], grad))
                for layer in range(n_layers)
            ]
            for j in range(n_critics)
        ]

    def q(self, obs: th.Tensor, actions: th.Tensor) -> th.Tensor:
        """:return: (n_critics, B) for actions (B, A), (n_critics, B, M) for actions (B, M, A)."""
        x_obs = (obs.to(F64) - self.obs_mean) / self.obs_std
        if actions.dim() == 3:
            x_obs = x_obs.unsqueeze(1).expand(-1, actions.shape[1], -1)
        out = []
        for layers in self.layers:
            x = th.cat([x_obs, actions.to(F64)], dim=-1)
            for i, (w, b) in enumerate(layers):
                x = x @ w + b
                if i < len(layers) - 1:
                    x = th.relu(x)
            out.append(x.squeeze(-1))
        return th.stack(out)


def ref_relaxation(beta: RefGaussianPolicy, obs: th.Tensor, actions: th.Tensor, log_c: float, alpha: float):
    """k(s, a) = (1 − π_β'(a|s)/C)_+^α (Sec. 3.1) for actions (B, M, A): (B, M)."""
    mean, log_std = beta.dist(obs)
    density = ref_log_density(mean.unsqueeze(1), log_std.unsqueeze(1), actions).exp()
    return th.clamp(1.0 - density / math.exp(log_c), min=0.0) ** alpha


def ref_weights(stored_q: np.ndarray, cluster_ids: np.ndarray, temperature: float, clip: float | None):
    """w_i = exp(q_i/τ) / mean_{j∈C(i)} exp(q_j/τ), then min(w, clip) (Sec. 3.3, Alg. 1 line 4)."""
    q = np.asarray(stored_q, dtype=np.float64)
    w = np.empty_like(q)
    order = np.argsort(cluster_ids, kind="stable")
    bounds = np.flatnonzero(np.diff(cluster_ids[order])) + 1
    for members in np.split(order, bounds):
        z = q[members] / temperature
        shift = z.max()  # exp(z)/mean(exp(z)) is unchanged by a shift of all z of the cluster
        w[members] = np.exp(z - shift) / np.mean(np.exp(z - shift))
    return np.minimum(w, clip) if clip is not None else w


def snapshot(model: RCQL) -> SimpleNamespace:
    """What the reference reads of a model: copies of its networks and its settings (so that the
    reference sees the pre-step state, and a test may change a copy without touching the model)."""
    settings = (
        "uses_behavior optimality_weighting relaxation backup_entropy gamma cql_alpha penalty_form log_c "
        "relax_alpha ent_coef"
    ).split()
    policy = model.policy
    return SimpleNamespace(
        **{name: getattr(model, name) for name in settings},
        actor=copy.deepcopy(model.actor),
        critic=copy.deepcopy(model.critic),
        critic_target=copy.deepcopy(model.critic_target),
        behavior=copy.deepcopy(policy.behavior),
        behavior_target=copy.deepcopy(policy.behavior_target),
        log_ent_coef=model.log_ent_coef.detach().clone() if model.ent_coef_optimizer is not None else None,
    )


def ref_step(model: RCQL | SimpleNamespace, data, noise: list[th.Tensor], grads: bool = True) -> dict:
    """
    Every loss of one RCQL gradient step, from the SPEC, on the package's batch and random numbers.

    :return: the values (``ref["terms"]``: the package's logged names) and, with ``grads``, the
        gradient of each loss with respect to its own network's weights.
    """
    if isinstance(model, RCQL):
        model = snapshot(model)
    actor = RefGaussianPolicy(model.actor, grad=grads)
    critics = RefCritics(model.critic, grad=grads)
    critics_frozen = RefCritics(model.critic)
    targets = RefCritics(model.critic_target)
    behavior = RefGaussianPolicy(model.behavior, grad=grads) if model.uses_behavior else None
    beta = RefGaussianPolicy(model.behavior_target) if model.uses_behavior else None
    log_alpha = _leaf(model.log_ent_coef, grads) if model.log_ent_coef is not None else None
    alpha_ent = log_alpha.detach().exp() if log_alpha is not None else th.tensor(float(model.ent_coef))

    obs, actions = data.observations.to(F64), data.actions.to(F64)
    next_obs = data.next_observations.to(F64)
    rewards, dones = data.rewards.to(F64).squeeze(-1), data.dones.to(F64).squeeze(-1)
    batch, a_dim = actions.shape
    eps_pi, eps_next, uniform01, eps_next_m, eps_pi_m = noise
    eta = model.cql_alpha
    w = data.weights.to(F64).squeeze(-1) if model.optimality_weighting else th.ones(batch, dtype=F64)

    # --- actor (Eq. 16) and SAC's entropy coefficient
    mean, log_std = actor.dist(obs)
    a_pi, logp_pi = ref_sample(mean, log_std, eps_pi)
    actor_loss = (alpha_ent * logp_pi - critics_frozen.q(obs, a_pi).min(dim=0).values).mean()
    target_entropy = -float(a_dim)  # "auto": −|A|
    ent_loss = -(log_alpha * (logp_pi.detach() + target_entropy)).mean() if log_alpha is not None else None

    # --- Bellman target B̂Q̂: a' ~ π_φ(·|s'), min of the target critics; only terminations stop it
    with th.no_grad():
        next_mean, next_log_std = actor.dist(next_obs)
        a_next, logp_next = ref_sample(next_mean, next_log_std, eps_next)
        v_next = targets.q(next_obs, a_next).min(dim=0).values
        if model.backup_entropy:
            v_next = v_next - alpha_ent * logp_next
        y = rewards + model.gamma * (1.0 - dones) * v_next

        # CQL(H) proposals, all evaluated at s: uniform on [-1, 1]^|A| (density 2^-|A|), π_φ(·|s'), π_φ(·|s)
        a_unif = uniform01.to(F64) * 2.0 - 1.0
        log_mu_unif = th.full((batch, a_unif.shape[1]), -a_dim * math.log(2.0), dtype=F64)
        a_next_m, log_mu_next = ref_sample(next_mean, next_log_std, eps_next_m)
        a_pi_m, log_mu_pi = ref_sample(mean.detach(), log_std.detach(), eps_pi_m)
        sampled = th.cat([a_unif, a_next_m, a_pi_m], dim=1)
        log_mu = th.cat([log_mu_unif, log_mu_next, log_mu_pi], dim=1)
        if model.relaxation:
            k_s = ref_relaxation(beta, obs, sampled, model.log_c, model.relax_alpha)
            k_d = ref_relaxation(beta, obs, actions.unsqueeze(1), model.log_c, model.relax_alpha)[:, 0]
        else:
            k_s, k_d = th.ones(sampled.shape[:2], dtype=F64), th.ones(batch, dtype=F64)

    # --- critic (Eq. 17), for each critic
    q_s = critics.q(obs, sampled)  # (2, B, M)
    q_d = critics.q(obs, actions)  # (2, B)
    if model.penalty_form == "logits_mean":
        # SPEC reading: CQL(H)'s log-sum-exp over the importance-sampled proposals with k applied to
        # each sampled action's Q; E_{a~μ}[k] the plain mean over the proposals
        lse = th.logsumexp(k_s * q_s - log_mu, dim=-1)
        pushed_down = lse
        e_k = k_s.mean(dim=-1).expand_as(q_d)
    else:
        # the package's documented reading (README "Readings"): π of E_{a~π}[k·Q] is CQL(H)'s soft-max
        # p = softmax(Q − log μ) (held fixed); value E_p[k·Q] + (LSE − E_p[Q]), E_π[k] = E_p[k]
        lse = th.logsumexp(q_s - log_mu, dim=-1)
        p = th.softmax(q_s - log_mu, dim=-1).detach()
        pushed_down = (p * k_s * q_s).sum(-1) + (lse - (p * q_s).sum(-1))
        e_k = (p * k_s).sum(-1)
    penalty = pushed_down - k_d * q_d  # E_μ[k·Q] − E_D[k·Q]
    compensation = -(e_k - k_d) * q_d  # −(E_μ[k] − E_D[k])·E_D[Q]
    bellman = 0.5 * (q_d - y) ** 2
    per_critic = (eta * w * (penalty + compensation) + w * bellman).mean(dim=-1)
    critic_loss = per_critic.sum()

    # --- behavior policy (Eq. 18): E_D[−w·log π_ψ(a|s)]
    behavior_loss = nll = None
    if behavior is not None:
        b_mean, b_log_std = behavior.dist(obs)
        nll = -ref_log_density(b_mean, b_log_std, actions)
        behavior_loss = (w * nll).mean()

    terms = {
        "critic_loss": critic_loss,
        "cql_penalty": penalty.mean(),
        "compensation": compensation.mean(),
        "bellman_error": (2.0 * bellman).mean(),
        "q_data": q_d.mean(),
        "q_ood_lse": lse.mean(),
        "actor_loss": actor_loss,
        "ent_coef": alpha_ent,
        "entropy": -logp_pi.mean(),
    }
    if model.relaxation:
        terms.update(k_mu=e_k.mean(), k_policy=k_s.mean(), k_data=k_d.mean())
    if ent_loss is not None:
        terms["ent_coef_loss"] = ent_loss
    if behavior is not None:
        terms["behavior_nll"] = nll.mean()
    if model.optimality_weighting:
        terms.update(weight_mean=w.mean(), weight_max=w.max())
    out = {
        "terms": {k: v.detach() for k, v in terms.items()},
        "losses": {"actor_loss": actor_loss, "critic_loss": critic_loss},
        "k_sampled": k_s,
        "k_data": k_d,
        "target": y,
        "sampled": sampled,
        "log_mu": log_mu,
    }
    if ent_loss is not None:
        out["losses"]["ent_coef_loss"] = ent_loss
    if behavior_loss is not None:
        out["losses"]["behavior_loss"] = behavior_loss
    if grads:
        # each loss's gradient with respect to its own network only
        def grad_by_name(loss, params: dict) -> dict:
            return dict(zip(params, th.autograd.grad(loss, list(params.values())), strict=True))

        critic_params = [t for layers in critics.layers for wb in layers for t in wb]
        out["grads"] = {
            "actor": grad_by_name(actor_loss, actor.params),
            "critic": th.autograd.grad(critic_loss, critic_params),
        }
        if ent_loss is not None:
            out["grads"]["ent_coef"] = th.autograd.grad(ent_loss, [log_alpha])[0]
        if behavior_loss is not None:
            out["grads"]["behavior"] = grad_by_name(behavior_loss, behavior.params)
    return out


# ---------------------------------------------------------------------------------------------------
# Helpers: the package's random numbers, its gradients, comparisons
# ---------------------------------------------------------------------------------------------------


@contextmanager
def recorded_noise():
    """Record every ``torch.rand`` / ``torch.randn`` the package draws inside the block, in order."""
    drawn: list[tuple[str, th.Tensor]] = []
    rand, randn = th.rand, th.randn

    def record(name, fn):
        def draw(*args, **kwargs):
            out = fn(*args, **kwargs)
            drawn.append((name, out.detach().clone()))
            return out

        return draw

    th.rand, th.randn = record("rand", rand), record("randn", randn)
    try:
        yield drawn
    finally:
        th.rand, th.randn = rand, randn


def step_noise(drawn, batch: int, n: int, a_dim: int) -> list[th.Tensor]:
    """The five draws of one step (checked by kind and shape), in the order RCQL._losses uses them."""
    kinds = [(name, tuple(t.shape)) for name, t in drawn]
    assert kinds == [
        ("randn", (batch, a_dim)),  # a ~ π_φ(·|s): actor and entropy losses
        ("randn", (batch, a_dim)),  # a' ~ π_φ(·|s'): Bellman target
        ("rand", (batch, n, a_dim)),  # uniform proposals
        ("randn", (batch, n, a_dim)),  # π_φ(·|s') proposals
        ("randn", (batch, n, a_dim)),  # π_φ(·|s) proposals
    ], kinds
    return [t for _, t in drawn]


def package_critic_grads(model: RCQL) -> list[th.Tensor]:
    """The package's critic gradients in the reference's order (critic j, layer l, weight then bias)."""
    critic = model.critic
    return [
        g
        for j in range(critic.n_critics)
        for w, b in zip(critic.weights, critic.biases, strict=True)
        for g in (w.grad[j], b.grad[j, 0])
    ]


def assert_close(
    name: str,
    got,
    expected,
    rtol: float,
    atol: float,
    report: dict | None = None,
    whole: bool = False,
    floor: float = 0.0,
) -> None:
    """|package − reference| ≤ atol + rtol·scale entry by entry, with scale = |reference|, or with
    ``whole`` (gradients, whose small entries are sums that cancel) max(max|reference|, floor)."""
    got = th.as_tensor(got).detach().to(F64).reshape(-1)
    expected = th.as_tensor(expected).detach().to(F64).reshape(-1)
    assert got.shape == expected.shape, (name, got.shape, expected.shape)
    diff = (got - expected).abs()
    scale = expected.abs().max().clamp(min=floor) if whole else expected.abs()
    if report is not None:
        report[name] = (float(diff.max()), float((diff / scale.clamp(min=1e-12)).max()))
    bad = diff > atol + rtol * scale
    assert not bool(bad.any()), (
        f"{name}: package differs from the reference at {int(bad.sum())} of {bad.numel()} entries, "
        f"max |diff| {float(diff.max()):.3g} (package {got[bad][:3].tolist()}, reference "
        f"{expected[bad][:3].tolist()})"
    )


def compare_step(model: RCQL, data, stats, losses, ref, rtol: float, atol: float, report=None) -> None:
    """Every logged term and every loss of the package's step against the reference."""
    assert set(stats) == set(ref["terms"]), (sorted(stats), sorted(ref["terms"]))
    for key, value in ref["terms"].items():
        assert key in stats, f"the package logs no {key}"
        assert_close(key, stats[key], value, rtol, atol, report)
    assert set(losses) == set(ref["losses"]), (sorted(losses), sorted(ref["losses"]))
    for key, value in ref["losses"].items():
        assert_close(f"loss {key}", losses[key], value, rtol, atol, report)


def compare_grads(model: RCQL, ref, rtol: float, atol: float, report=None) -> None:
    """Each network's gradient against the reference's, tensor by tensor, on the scale of the tensor
    (a tenth of the network's largest gradient at least: a one-entry bias gradient is a sum that cancels)."""
    grads = ref["grads"]
    pairs = {
        "actor": [(f"actor.{n}", p.grad, grads["actor"][n]) for n, p in model.actor.named_parameters()],
        "critic": [
            (f"critic[{i}]", got, expected)
            for i, (got, expected) in enumerate(
                zip(package_critic_grads(model), grads["critic"], strict=True)
            )
        ],
    }
    if "ent_coef" in grads:
        pairs["ent_coef"] = [("log_ent_coef", model.log_ent_coef.grad, grads["ent_coef"])]
    if "behavior" in grads:
        behavior = model.policy.behavior.named_parameters()
        pairs["behavior"] = [(f"behavior.{n}", p.grad, grads["behavior"][n]) for n, p in behavior]
    for network in pairs.values():
        floor = 0.1 * max(float(expected.abs().max()) for _, _, expected in network)
        for name, got, expected in network:
            assert got is not None, f"the package gives {name} no gradient"
            assert_close(f"grad {name}", got, expected, rtol, atol, report, whole=True, floor=floor)
    # the frozen π_β' and the target critics get no gradient from any loss
    for module in (model.policy.behavior_target, model.critic_target):
        if module is not None:
            assert all(p.grad is None or not p.grad.any() for p in module.parameters())


def losses_of(model: RCQL, data):
    """The package's losses and statistics of one step on ``data``, and the random numbers it drew."""
    for optimizer in model._optimizers().values():
        optimizer.zero_grad()
    with recorded_noise() as drawn:
        losses, stats = model._losses(data)
    a_dim = data.actions.shape[-1]
    return losses, stats, step_noise(drawn, data.actions.shape[0], model.n_action_samples, a_dim)


# ---------------------------------------------------------------------------------------------------
# The models
# ---------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def env():
    return gym.make("Hopper-v5")


def trained(env, dataset_id, steps: int = 30, **kwargs) -> RCQL:
    """An RCQL that has pre-trained, refitted (at step 20) and trained 10 steps past the refit, so that
    π_ψ ≠ π_β', the critics ≠ their targets ≠ the stored Q's critics, and α_ent ≠ 1."""
    model = RCQL("MlpPolicy", env, dataset=dataset_id, **{**SETTINGS, **kwargs})
    model.learn(steps)
    return model


@pytest.fixture(scope="module")
def model(env, tiny_dataset_id):
    return trained(env, tiny_dataset_id)


def test_the_trained_model_is_not_trivial(model):
    """The comparisons below are only as strong as their inputs: every part of the step is in play."""
    policy = model.policy
    differ = lambda a, b: any(not th.equal(p, q) for p, q in zip(a.parameters(), b.parameters(), strict=True))  # noqa: E731
    assert differ(policy.behavior, policy.behavior_target)  # π_ψ trained since π_β' was copied
    assert differ(model.critic, model.critic_target)
    buffer = model.replay_buffer
    w = buffer.weights
    assert w.std() > 0.1 and (w == model.weight_clip).any() and (w < 0.5).any()
    assert buffer.num_clusters < buffer.size()
    data = buffer.get_samples(th.arange(buffer.size()))
    k = model.relaxation_factor(data.observations, data.actions.unsqueeze(1))
    assert (k == 0).any() and ((k > 0) & (k < 1)).any()
    assert float(model.log_ent_coef.detach().exp()) != 1.0


# ---------------------------------------------------------------------------------------------------
# 1. the relaxation factor k
# ---------------------------------------------------------------------------------------------------


def test_relaxation_factor_matches_reference_at_sampled_and_data_actions(model):
    data = model.replay_buffer.sample(BATCH)
    losses, stats, noise = losses_of(model, data)
    ref = ref_step(model, data, noise, grads=False)
    # the same actions through the public method: k of the sampled (uniform, π_φ(s'), π_φ(s)) and data actions
    critic = model.compute_critic_loss(
        data.observations,
        data.actions,
        ref["sampled"].float(),
        ref["log_mu"].float(),
        ref["target"].float().unsqueeze(-1),
        data.weights,
    )
    assert_close("k at sampled actions", critic.k_sampled, ref["k_sampled"], 1e-4, 1e-5)
    assert_close("k at data actions", critic.k_data, ref["k_data"], 1e-4, 1e-5)
    assert 0 < float(ref["k_data"].mean()) < 1
    # "auto": log C is the relax_c_quantile quantile of log π_β'(a|s) over every (s, a) of the dataset
    buffer = model.replay_buffer
    everything = buffer.get_samples(th.arange(buffer.size()))
    beta = RefGaussianPolicy(model.policy.behavior_target)
    log_density = ref_log_density(*beta.dist(everything.observations), everything.actions)
    assert model.log_c == pytest.approx(
        float(np.quantile(log_density.numpy(), model.relax_c_quantile)), abs=1e-4
    )
    # a given log C, and C = ρ = 2^-|A| by default
    obs, actions = everything.observations, everything.actions.unsqueeze(1)
    saved = model.log_c
    for log_c in (-3 * math.log(2.0), -1.0, 1.5):
        model._set_log_c(log_c)
        try:
            expected = ref_relaxation(beta, obs, actions, log_c, model.relax_alpha)
            assert_close(f"k with log C={log_c}", model.relaxation_factor(obs, actions), expected, 1e-4, 1e-5)
        finally:
            model._set_log_c(saved)


# ---------------------------------------------------------------------------------------------------
# 2. the optimality weights w
# ---------------------------------------------------------------------------------------------------


class SnapshotAtRefit(BaseCallback):
    """At the first refit step, after the refit: the target critics the stored Q came from, π_ψ, π_β'."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: dict = {}

    def _on_step(self) -> bool:
        m = self.model
        if m.num_timesteps == m.behavior_refit_freq:
            self.seen.update(
                targets=RefCritics(m.critic_target),
                stored_q=m.replay_buffer.stored_q.copy(),
                psi=copy.deepcopy(m.policy.behavior.state_dict()),
                beta=copy.deepcopy(m.policy.behavior_target.state_dict()),
            )
        return True


def test_optimality_weights_match_reference(env, tiny_dataset_id):
    at_refit = SnapshotAtRefit()
    model = RCQL("MlpPolicy", env, dataset=tiny_dataset_id, **SETTINGS)
    model.learn(25, callback=at_refit)
    seen = at_refit.seen
    buffer = model.replay_buffer
    everything = buffer.get_samples(th.arange(buffer.size()))
    # stored Q (Alg. 1 line 2, Sec. 3.3): min_j Q̄_j(s_i, a_i) of the target critics at the refit
    with th.no_grad():
        expected_q = seen["targets"].q(everything.observations, everything.actions).min(dim=0).values
    assert_close("stored Q", seen["stored_q"], expected_q, 1e-5, 1e-5)
    np.testing.assert_array_equal(buffer.stored_q, seen["stored_q"])  # unchanged until the next refit
    # π_β' ← π_ψ at the refit (Alg. 1 lines 8–9), and frozen since while π_ψ trains on
    assert all(th.equal(seen["psi"][k], seen["beta"][k]) for k in seen["psi"])
    beta_now = model.policy.behavior_target.state_dict()
    assert all(th.equal(beta_now[k], seen["beta"][k]) for k in beta_now)
    psi_now = model.policy.behavior.state_dict()
    assert any(not th.equal(psi_now[k], seen["psi"][k]) for k in psi_now)
    # the clusters: one id per sample, at most cluster_size members each
    ids = buffer.cluster_ids
    assert ids.shape == (buffer.size(),) and ids.min() == 0
    assert np.bincount(ids).max() <= model.cluster_size
    # clusters group near states (normalised state space): members are closer than random pairs
    x = (buffer._obs - buffer._obs.mean(0)) / buffer._obs.std(0).clip(1e-3)
    same = ids[:, None] == ids[None, :]
    dist = np.linalg.norm(x[:, None] - x[None, :], axis=-1)
    off_diagonal = ~np.eye(len(ids), dtype=bool)
    assert dist[same & off_diagonal].mean() < 0.5 * dist[~same].mean()
    # w from the stored Q, the cluster ids, τ and the clip
    expected_w = ref_weights(buffer.stored_q, ids, model.weight_temperature, model.weight_clip)
    assert_close("w (whole buffer)", buffer.weights, expected_w, 1e-5, 1e-6)
    batch = buffer.sample(64)
    assert_close(
        "w (sampled batch)", batch.weights.squeeze(-1), expected_w[batch.indices.numpy()], 1e-5, 1e-6
    )
    # unclipped, the weights of every cluster average exactly 1
    unclipped = ref_weights(buffer.stored_q, ids, model.weight_temperature, None)
    np.testing.assert_allclose(np.bincount(ids, unclipped) / np.bincount(ids), 1.0, rtol=1e-12)


def test_pretraining_starts_the_stored_q_and_the_warm_start_from_behavior(env, tiny_dataset_id):
    """Alg. 1 lines 1–2 with ``init_from_behavior``: π_φ starts as π_ψ, the critics as the SARSA-fitted
    Q^{π_β}, and the first stored Q (hence w) is min_j Q^{π_β}_j(s, a) of its target; π_β' = π_ψ, C set."""
    model = RCQL("MlpPolicy", env, dataset=tiny_dataset_id, **{**SETTINGS, "init_from_behavior": True})
    model.learn(0)
    policy, buffer = model.policy, model.replay_buffer
    for a, b in ((model.actor, policy.behavior), (policy.behavior_target, policy.behavior)):
        sa, sb = a.state_dict(), b.state_dict()
        assert all(th.equal(sa[k], sb[k]) for k in sb)
    everything = buffer.get_samples(th.arange(buffer.size()))
    with th.no_grad():
        q_beta = (
            RefCritics(model.critic_target).q(everything.observations, everything.actions).min(dim=0).values
        )
    assert_close("initial stored Q", buffer.stored_q, q_beta, 1e-5, 1e-5)
    expected_w = ref_weights(buffer.stored_q, buffer.cluster_ids, model.weight_temperature, model.weight_clip)
    assert_close("initial w", buffer.weights, expected_w, 1e-5, 1e-6)
    beta = RefGaussianPolicy(policy.behavior_target)
    log_density = ref_log_density(*beta.dist(everything.observations), everything.actions)
    assert model.log_c == pytest.approx(
        float(np.quantile(log_density.numpy(), model.relax_c_quantile)), abs=1e-4
    )


# ---------------------------------------------------------------------------------------------------
# 3. + 4. every loss of the step, its logged terms and gradients, the target; the updates
# ---------------------------------------------------------------------------------------------------


VARIANTS = {
    "weighted": dict(),  # the package's default reading (penalty_form="weighted")
    "logits_mean+backup_entropy": dict(penalty_form="logits_mean", backup_entropy=True),  # the SPEC's reading
    "C=rho,alpha=1": dict(log_c=-3 * math.log(2.0), relax_alpha=1.0),
    "no-relaxation": dict(relaxation=False),  # k ≡ 1
    "no-weighting,fixed-ent-coef": dict(optimality_weighting=False, ent_coef=0.3),  # w ≡ 1
}


@contextmanager
def variant_of(model: RCQL, **changes):
    """The model with some settings changed for the block (the step reads them when it runs)."""
    saved_log_c = model.log_c
    saved = {k: getattr(model, k) for k in ("penalty_form", "backup_entropy", "relax_alpha", "relaxation")}
    saved.update(
        optimality_weighting=model.optimality_weighting,
        ent_coef=model.ent_coef,
        ent_coef_optimizer=model.ent_coef_optimizer,
    )
    try:
        for key, value in changes.items():
            if key == "log_c":
                model._set_log_c(value)
            elif key == "ent_coef":
                model.ent_coef, model.ent_coef_optimizer = value, None
                model.ent_coef_tensor = th.tensor(float(value))
            else:
                setattr(model, key, value)
        yield model
    finally:
        for key, value in saved.items():
            setattr(model, key, value)
        model._set_log_c(saved_log_c)


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_losses_terms_and_gradients_match_reference(model, variant):
    with variant_of(model, **VARIANTS[variant]) as m:
        data = m.replay_buffer.sample(BATCH)
        losses, stats, noise = losses_of(m, data)
        sum(losses.values()).backward()
        ref = ref_step(m, data, noise)
        compare_step(m, data, stats, losses, ref, rtol=2e-5, atol=2e-5)
        compare_grads(m, ref, rtol=1e-4, atol=1e-6)
        if not m.relaxation:
            assert stats["compensation"].item() == 0.0


@pytest.mark.parametrize("which", ["tiny", "tiny-truncated"])
def test_bellman_target_stops_at_terminations_only(model, which, request):
    """D's terminations stop the bootstrap, its time-limit truncations do not (SPEC "Objects"): the
    package's buffer against the Minari episodes, and the step's target at the episode ends."""
    import minari

    from rcql_sb3.buffers import StaticReplayBuffer

    dataset_id = request.getfixturevalue(
        "tiny_dataset_id" if which == "tiny" else "tiny_truncated_dataset_id"
    )
    episodes = list(minari.load_dataset(dataset_id).iterate_episodes())
    terminated = np.concatenate([ep.terminations for ep in episodes])
    truncated = np.concatenate([ep.truncations for ep in episodes])
    next_obs = np.concatenate([ep.observations[1:] for ep in episodes])
    buffer = StaticReplayBuffer.from_dataset(dataset_id, cluster_size=None, device="cpu")
    np.testing.assert_array_equal(buffer.dones.squeeze(-1), terminated.astype(np.float32))
    np.testing.assert_allclose(buffer._next_obs, next_obs, rtol=1e-6)
    assert terminated.any() if which == "tiny" else truncated.any()
    # a batch of the episode ends: the target is r + γ·V(s') at truncations, r at terminations
    ends = np.flatnonzero(terminated | truncated)
    data = buffer.get_samples(th.as_tensor(ends))
    losses, stats, noise = losses_of(model, data)
    ref = ref_step(model, data, noise, grads=False)
    compare_step(model, data, stats, losses, ref, rtol=2e-5, atol=2e-5)
    y, r = ref["target"], data.rewards.to(F64).squeeze(-1)
    done = data.dones.squeeze(-1).bool()
    assert th.equal(y[done], r[done]) and (y[~done] != r[~done]).all()
    assert bool(done.any()) == bool(terminated.any()) and bool((~done).any()) == bool(truncated.any())


def test_train_step_updates_match_torch_adam_on_reference_gradients(env, tiny_dataset_id):
    """One ``train`` step: each optimizer's Adam step on the reference's gradient at its own learning
    rate (critic η_Q, actor and α_ent η_π, π_ψ η_πβ), the Polyak update of the targets, π_β' unchanged."""
    m = trained(env, tiny_dataset_id)
    batches = []
    sample = m.replay_buffer.sample

    def recording_sample(batch_size):
        batches.append(sample(batch_size))
        return batches[-1]

    m.replay_buffer.sample = recording_sample
    named = {
        "critic": dict(m.critic.named_parameters()),
        "actor": dict(m.actor.named_parameters()),
        "behavior": dict(m.policy.behavior.named_parameters()),
        "ent_coef": {"log_ent_coef": m.log_ent_coef},
    }
    optimizers = {
        "critic": m.critic.optimizer,
        "actor": m.actor.optimizer,
        "behavior": m.policy.behavior.optimizer,
        "ent_coef": m.ent_coef_optimizer,
    }
    before = {key: {n: p.detach().clone() for n, p in params.items()} for key, params in named.items()}
    states = {key: copy.deepcopy(opt.state_dict()) for key, opt in optimizers.items()}
    target_before = {n: p.detach().clone() for n, p in m.critic_target.named_parameters()}
    beta_before = {n: p.detach().clone() for n, p in m.policy.behavior_target.named_parameters()}
    pre_step = snapshot(m)  # the networks the step's losses are computed from

    with recorded_noise() as drawn:
        m.train(gradient_steps=1, batch_size=m.batch_size)
    (data,) = batches
    ref = ref_step(pre_step, data, step_noise(drawn, BATCH, N_SAMPLES, 3))
    compare_grads(m, ref, rtol=1e-4, atol=1e-6)

    # the reference gradient of every parameter, by the package's names (the stacked ensemble: critic j
    # is index j of each tensor; the reference lists critic j's layers, weight then bias)
    n_layers = len(m.critic.weights)
    critic_grads = {n: th.zeros_like(p, dtype=F64) for n, p in before["critic"].items()}
    flat = iter(ref["grads"]["critic"])
    for j in range(m.critic.n_critics):
        for layer in range(n_layers):
            critic_grads[f"weights.{layer}"][j] = next(flat)
            critic_grads[f"biases.{layer}"][j, 0] = next(flat)
    ref_grads = {
        "critic": critic_grads,
        "actor": ref["grads"]["actor"],
        "behavior": ref["grads"]["behavior"],
        "ent_coef": {"log_ent_coef": ref["grads"]["ent_coef"]},
    }
    expected_lr = {
        "critic": SETTINGS["learning_rate"],
        "actor": SETTINGS["actor_learning_rate"],
        "ent_coef": SETTINGS["actor_learning_rate"],
        "behavior": SETTINGS["behavior_lr"],
    }
    for key, optimizer in optimizers.items():
        assert optimizer.param_groups[0]["lr"] == pytest.approx(expected_lr[key])
        params = {n: p.clone().requires_grad_(True) for n, p in before[key].items()}
        # the same Adam (hyper-parameters and moment estimates), stepped on the reference gradient
        order = [
            next(n for n, p in named[key].items() if p is q) for q in optimizer.param_groups[0]["params"]
        ]
        replica = th.optim.Adam([params[n] for n in order], lr=expected_lr[key])
        replica.load_state_dict(states[key])
        for group in replica.param_groups:
            group["lr"] = expected_lr[key]
        for n, p in params.items():
            p.grad = ref_grads[key][n].to(p.dtype)
        replica.step()
        for n, p in named[key].items():
            assert not th.equal(p, before[key][n])
            assert_close(f"{key}.{n} after the step", p, params[n], 1e-5, 1e-7)
    # Polyak: Q̄ ← (1 − τ)·Q̄ + τ·Q (target_update_interval = 1)
    critic_now = dict(m.critic.named_parameters())
    for n, p in m.critic_target.named_parameters():
        expected = (1.0 - m.tau) * target_before[n].to(F64) + m.tau * critic_now[n].to(F64)
        assert_close(f"critic_target.{n}", p, expected, 1e-6, 1e-7)
    # π_β' is frozen between refits
    for n, p in m.policy.behavior_target.named_parameters():
        assert th.equal(p, beta_before[n])


# ---------------------------------------------------------------------------------------------------
# The comparison can fail: a wrong reference (or a wrong package) is caught
# ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "mutation",
    [
        "compensation sign",
        "k from π_ψ",
        "k exponent 1",
        "C doubled",
        "w ignored",
        "τ doubled",
        "no terminal mask",
        "target from the online critics",
        "other penalty form",
    ],
)
def test_a_wrong_term_is_caught(model, mutation):
    """A reference with one ingredient of the step changed does not match the package."""
    data = model.replay_buffer.sample(BATCH)
    if mutation == "no terminal mask":  # a batch with terminations in it
        done_idx = np.flatnonzero(model.replay_buffer.dones.squeeze(-1))[:8]
        data = model.replay_buffer.get_samples(th.cat([th.as_tensor(done_idx), data.indices[8:]]))
    losses, stats, noise = losses_of(model, data)
    sum(losses.values()).backward()
    ref_model = snapshot(model)
    if mutation == "k from π_ψ":
        ref_model.behavior_target = ref_model.behavior
    elif mutation == "k exponent 1":
        ref_model.relax_alpha = 1.0
    elif mutation == "C doubled":
        ref_model.log_c += math.log(2.0)
    elif mutation == "w ignored":
        data = data._replace(weights=th.ones_like(data.weights))
    elif mutation == "τ doubled":
        buffer = model.replay_buffer
        w = ref_weights(buffer.stored_q, buffer.cluster_ids, 2 * model.weight_temperature, model.weight_clip)
        data = data._replace(weights=th.as_tensor(w[data.indices.numpy()]).unsqueeze(-1))
    elif mutation == "no terminal mask":
        data = data._replace(dones=th.zeros_like(data.dones))
    elif mutation == "target from the online critics":
        ref_model.critic_target = ref_model.critic
    elif mutation == "other penalty form":
        ref_model.penalty_form = "logits_mean"
    ref = ref_step(ref_model, data, noise)
    if mutation == "compensation sign":
        ref["terms"]["compensation"] = -ref["terms"]["compensation"]
    with pytest.raises(AssertionError):
        compare_step(model, data, stats, losses, ref, rtol=2e-5, atol=2e-5)
        compare_grads(model, ref, rtol=1e-4, atol=1e-6)


# ---------------------------------------------------------------------------------------------------
# The shared data: Hopper-random and the long run's RCQL checkpoint
# ---------------------------------------------------------------------------------------------------


def test_real_data_checkpoint_matches_reference(env, tmp_path, monkeypatch):
    """The long hopper-random RCQL run (256×256 networks, η = 5, α_r ≈ 0.88, τ ≈ 7.6, C = ρ, weighted
    penalty, init from behavior) at its latest checkpoint: one step on a batch of 256 real transitions,
    in both penalty readings. Opt-in (``RCQL_INDEPENDENT_REAL_DATA=1``): reading the 100k-transition
    Minari dataset alone takes about a minute on a busy 2-core machine."""
    if not os.environ.get("RCQL_INDEPENDENT_REAL_DATA"):
        pytest.skip("the shared-data comparison is opt-in: set RCQL_INDEPENDENT_REAL_DATA=1 (about a minute)")
    if not (SHARED_MINARI / "bench/hopper/random-v0").is_dir():
        pytest.skip(f"no shared Minari data at {SHARED_MINARI}")
    latest = latest_checkpoint(CHECKPOINT_DIR)
    if latest is None:
        pytest.skip(f"no RCQL checkpoint under {CHECKPOINT_DIR}")
    checkpoint = latest.path
    # read the checkpoint from a copy: the running benchmark replaces its folder every few thousand steps
    local = tmp_path / "checkpoint"
    try:
        shutil.copytree(checkpoint, local)
    except (FileNotFoundError, shutil.Error):
        pytest.skip(f"{checkpoint} was replaced while being copied")
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(SHARED_MINARI))
    # the clusters of the shared data, if cached, from a copy (nothing is written to the user's cache)
    cache = tmp_path / "clusters"
    cache.mkdir()
    user_cache = Path(
        os.environ.get("RCQL_INDEPENDENT_CLUSTER_CACHE", Path.home() / ".cache/rcql_sb3/clusters")
    )
    for cached in user_cache.glob("*.npy") if user_cache.is_dir() else []:
        shutil.copy(cached, cache)
    model = RCQL.load(
        local / "model.zip",
        env=env,
        device="cpu",
        dataset="bench/hopper/random-v0",
        compile=False,
        dataset_kwargs=dict(cache_dir=str(cache)),
    )
    state = th.load(local / "state.pt", weights_only=False)
    model.replay_buffer.set_stored_q(state["stored_q"], state["weight_temperature"], state["weight_clip"])
    buffer = model.replay_buffer
    assert model.relaxation and model.optimality_weighting and model.penalty_form == "weighted"
    report = {}
    expected_w = ref_weights(buffer.stored_q, buffer.cluster_ids, model.weight_temperature, model.weight_clip)
    assert_close("w (real data)", buffer.weights, expected_w, 1e-5, 1e-6, report)
    assert np.bincount(buffer.cluster_ids).max() <= model.cluster_size
    th.manual_seed(0)
    data = buffer.sample(256)
    for form in ("weighted", "logits_mean"):
        model.penalty_form = form
        losses, stats, noise = losses_of(model, data)
        sum(losses.values()).backward()
        ref = ref_step(model, data, noise)
        # float32 sums of 512 terms of size |Q| ≈ 10² that partly cancel (the compensation): an absolute
        # tolerance on the scale of float32's rounding of Q
        atol = 2e-6 * (1.0 + float(ref["terms"]["q_data"].abs()))
        compare_step(model, data, stats, losses, ref, rtol=1e-5, atol=atol, report=report)
        compare_grads(model, ref, rtol=3e-4, atol=1e-7, report=report)
        k = ref["k_sampled"]
        assert ((k > 0) & (k < 1)).any()
        print_report(f"{checkpoint.name}, penalty_form={form}", report, ref)
        report = {}


def print_report(title: str, report: dict, ref: dict) -> None:
    """The largest differences (``pytest -s`` shows them)."""
    print(f"\n{title}: max |diff| and max relative diff per compared quantity")
    for name, (abs_diff, rel_diff) in report.items():
        value = ref["terms"].get(name)
        shown = f"  value {float(value):.6g}" if value is not None else ""
        print(f"  {name:40s} {abs_diff:10.3g} {rel_diff:10.3g}{shown}")
