"""The GRPO objective on segment log-probabilities.

A segment's log-probability is the joint log-probability of its whole action (K x A values, SB3's
``Distribution.log_prob`` sums over the action dimensions) plus, in latent mode, that of its sampled
latent tokens. The ratio ``rho = exp(log pi - log pi_old)`` is therefore a *segment* ratio: a clip
range eps bounds the change of the joint likelihood by ``1 +- eps``; spread evenly over D = K * A
dimensions that allows only about ``eps / D`` nats per dimension (the paper's eps = 0.02 with D = 32
is ~6e-4 nats per value: the policy barely moves). ``logprob_reduction="mean"`` divides by D, making
rho a per-dimension geometric-mean ratio (eps = 0.02 then bounds the joint ratio by ~exp(+-0.64)).
"""

from __future__ import annotations

import torch as th

# k3 is exp(x) - x - 1; beyond |x| = 20 nats the reference and the policy disagree completely and the
# exponential only brings overflow.
MAX_KL_LOG_RATIO = 20.0


def k3_kl(log_prob: th.Tensor, ref_log_prob: th.Tensor) -> th.Tensor:
    """Schulman's k3 estimator of KL(pi || pi_ref) from samples of the behaviour policy.

    :param log_prob: (B,) log pi(a) of the sampled segments, nats.
    :param ref_log_prob: (B,) log pi_ref(a) of the same segments.
    :return: (B,) ``exp(r) - r - 1`` with ``r = log pi_ref - log pi`` (clamped to +-20), >= 0.
    """
    log_ratio = th.clamp(ref_log_prob - log_prob, -MAX_KL_LOG_RATIO, MAX_KL_LOG_RATIO)
    return th.exp(log_ratio) - log_ratio - 1.0


def grpo_loss(
    log_prob: th.Tensor,
    old_log_prob: th.Tensor,
    ref_log_prob: th.Tensor,
    advantages: th.Tensor,
    clip_range: float,
    kl_coef: float,
    entropy: th.Tensor | None = None,
    ent_coef: float = 0.0,
) -> tuple[th.Tensor, dict[str, float]]:
    """Clipped surrogate + k3 KL to the reference (+ optional entropy bonus), mean over segments.

    Every segment weighs the same (a plain mean over the minibatch), so long episodes count in
    proportion to their number of segments.

    :param log_prob: (B,) segment log-probability under the current policy (with grad).
    :param old_log_prob: (B,) under the policy that collected the rollout.
    :param ref_log_prob: (B,) under the frozen reference policy.
    :param advantages: (B,) group-relative advantages.
    :param clip_range: eps of the ratio clip, > 0.
    :param kl_coef: beta, weight of the KL term, >= 0.
    :param entropy: (B,) entropy estimate, or None.
    :param ent_coef: weight of the entropy bonus.
    :return: ``(loss, stats)`` with stats ``policy_loss``, ``kl_ref``, ``clip_fraction``,
        ``approx_kl`` (k3 estimate of KL(pi_old || pi)), ``entropy`` (if given).
    """
    log_ratio = log_prob - old_log_prob
    ratio = th.exp(log_ratio)
    surrogate = th.min(ratio * advantages, th.clamp(ratio, 1.0 - clip_range, 1.0 + clip_range) * advantages)
    policy_loss = -surrogate.mean()
    kl_ref = k3_kl(log_prob, ref_log_prob).mean()
    loss = policy_loss + kl_coef * kl_ref
    terms = {"policy_loss": policy_loss, "kl_ref": kl_ref}
    if entropy is not None:
        loss = loss - ent_coef * entropy.mean()
        terms["entropy"] = entropy.mean()
    with th.no_grad():
        terms["clip_fraction"] = ((ratio - 1.0).abs() > clip_range).float().mean()
        terms["approx_kl"] = ((ratio - 1.0) - log_ratio).mean()
        # One host copy for every statistic: on a GPU each .item() would wait for the device.
        values = th.stack([t.float() for t in terms.values()]).tolist()
    return loss, dict(zip(terms, values))
