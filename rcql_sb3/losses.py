"""The relaxed CQL(H) critic loss of Eq. 17 as a pure function of Q values, k and w (no networks).

:class:`rcql_sb3.rcql.RCQL` computes the Q values, the relaxation factors k and the optimality weights w
and calls :func:`critic_loss_terms`; with k ≡ 1 and w ≡ 1 it is CQL(H)'s loss exactly.
"""

from __future__ import annotations

import torch as th


def critic_loss_terms(
    q_data: th.Tensor,
    q_ood: th.Tensor,
    log_proposal: th.Tensor,
    k_ood: th.Tensor,
    k_data: th.Tensor,
    target_q: th.Tensor,
    weights: th.Tensor,
    cql_alpha: float,
    penalty_form: str = "weighted",
) -> dict[str, th.Tensor]:
    """
    Eq. 17 for every critic, summed over critics, averaged over the batch.

        η·w·( E_p[k·Q(s,a)] + H_p − k_D·Q(s,a_D) )       relaxed CQL(H) penalty
      − η·w·( E_p[k] − k_D )·Q(s,a_D)                     compensation (Eq. 13)
      + ½·w·( Q(s,a_D) − y )²                             weighted Bellman error

    [reading] ``penalty_form="weighted"`` (RCQL's default). CQL(H) pushes Q down under p =
    softmax_a(Q(s,a) − log μ(a)) over the importance-sampled proposals, the maximiser of
    E_p[Q − log μ] + H(p); Eq. 17's E_{a~π}[k·Q] is taken with π := p, so each sampled action's
    share p_a of the push-down is scaled by k_a, and its value is written as LSE + E_p[(k − 1)·Q]
    (H_p above: LSE − E_p[Q] = H(p) − E_p[log μ], detached p) so that k ≡ 1 gives CQL(H)'s value
    exactly. The compensation's E_π[k] is taken under the same p, so the mass pushed down, E_p[k],
    equals the mass pushed up on Q(s, a_D), k_D + (E_p[k] − k_D), for every state: Eq. 13's
    balance. Where the policy's own actions dominate p and lie where π_β' is dense (k ≈ 0), neither
    push acts, which is the relaxation the thesis intends.

    ``penalty_form="logits_mean"`` (the SPEC's first reading) puts k inside the log-sum-exp,
    LSE_a[k·Q − log μ], and takes E_μ[k] as the plain mean over the proposals. k then also removes
    Q from the logits of dense actions, so the soft-max mass moves to the uniform proposals far
    from the data while Q(s, a_D) is pushed up by η·E_μ[k] with nothing pushed down near it; on
    bench/hopper/medium-v0 (w ≡ 1) its Bellman error grew 2.6 → 10 → 18 over 1,500 steps where
    CQL's stayed ≈ 2–5 (benchmarks/RESULTS.md, "RCQL diagnosis"). With k ≡ 1 both forms have
    E[k] = 1 exactly, zero compensation and CQL(H)'s loss.

    :param q_data: (n_critics, B, 1) Q(s, a_D).
    :param q_ood: (n_critics, B, M) Q(s, a) of the sampled actions.
    :param log_proposal: (B, M) log μ(a) of each sampled action under its proposal.
    :param k_ood: (B, M) relaxation factors of the sampled actions.
    :param k_data: (B, 1) relaxation factor of the data action.
    :param target_q: (B, 1) Bellman target y.
    :param weights: (B, 1) optimality weights w.
    :param cql_alpha: η, the penalty weight.
    :param penalty_form: ``"weighted"`` or ``"logits_mean"`` (the readings above).
    :return: named loss terms (``critic_loss`` is the one to minimise).
    """
    if penalty_form == "weighted":
        # p: CQL(H)'s soft-max over the importance-sampled proposals (the maximiser of E_p[Q] + H(p)),
        # the π of Eq. 17's E_{a~π}[k·Q]. The value is CQL(H)'s log-sum-exp plus E_p[(k − 1)·Q],
        # whose gradient is p·k per action: exactly CQL(H)'s when k ≡ 1.
        logits = q_ood - log_proposal
        lse = th.logsumexp(logits, dim=-1, keepdim=True)
        with th.no_grad():
            soft = th.softmax(logits, dim=-1)
            # E_p[k]; a ratio of identical sums when k ≡ 1, hence exactly 1.0 there
            k_mu = (soft * k_ood).sum(dim=-1, keepdim=True) / soft.sum(dim=-1, keepdim=True)
        pushed_down = lse + (soft * (k_ood - 1.0) * q_ood).sum(dim=-1, keepdim=True)
    else:  # "logits_mean": k inside the log-sum-exp, E_μ[k] as the plain mean over the proposals
        logits = k_ood * q_ood - log_proposal
        lse = th.logsumexp(logits, dim=-1, keepdim=True)
        pushed_down = lse
        k_mu = k_ood.detach().mean(dim=-1, keepdim=True).expand_as(q_data)
    penalty = pushed_down - k_data * q_data
    compensation = -(k_mu - k_data) * q_data
    bellman = 0.5 * (q_data - target_q).pow(2)
    per_sample = cql_alpha * weights * (penalty + compensation) + weights * bellman
    return {
        "critic_loss": per_sample.mean(dim=(1, 2)).sum(),
        "cql_penalty": penalty.mean(),
        "compensation": compensation.mean(),
        "bellman_error": (2.0 * bellman).mean(),
        "q_data": q_data.mean(),
        "q_ood_lse": lse.mean(),
        "k_mu": k_mu.mean(),
    }
