import math

import pytest
import torch as th

from sb3_worldvln.grpo.loss import grpo_loss, k3_kl


def _grad(log_ratio: float, advantage: float, clip: float = 0.2) -> float:
    log_prob = th.tensor([log_ratio], requires_grad=True)
    loss, _ = grpo_loss(log_prob, th.zeros(1), log_prob.detach(), th.tensor([advantage]), clip, kl_coef=0.0)
    loss.backward()
    return log_prob.grad.item()


@pytest.mark.parametrize(
    ("ratio", "advantage", "has_grad"),
    [
        (1.19, 1.0, True),  # inside the range
        (1.21, 1.0, False),  # above 1 + eps with A > 0: clipped, no gradient
        (0.79, 1.0, True),  # below 1 - eps with A > 0: the unclipped term is the min, still pushed up
        (0.79, -1.0, False),  # below 1 - eps with A < 0: clipped
        (1.21, -1.0, True),  # above 1 + eps with A < 0: unclipped, pushed down
    ],
)
def test_clip_boundary(ratio, advantage, has_grad):
    grad = _grad(math.log(ratio), advantage)
    if has_grad:
        assert grad == pytest.approx(-ratio * advantage, rel=1e-5)
    else:
        assert grad == 0.0


def test_clip_fraction_and_approx_kl():
    log_prob = th.log(th.tensor([1.0, 1.1, 1.3, 0.5]))
    _, stats = grpo_loss(log_prob, th.zeros(4), log_prob, th.ones(4), clip_range=0.2, kl_coef=0.0)
    assert stats["clip_fraction"] == pytest.approx(0.5)
    ratios = th.tensor([1.0, 1.1, 1.3, 0.5])
    assert stats["approx_kl"] == pytest.approx(((ratios - 1) - th.log(ratios)).mean().item(), rel=1e-6)


def test_k3_hand_value_and_kl_term_in_loss():
    log_prob, ref = th.tensor([0.0, -1.0]), th.tensor([0.0, 0.0])
    kl = k3_kl(log_prob, ref)
    assert kl[0].item() == 0.0
    assert kl[1].item() == pytest.approx(math.e - 1 - 1)
    loss, stats = grpo_loss(log_prob, log_prob, ref, th.zeros(2), clip_range=0.2, kl_coef=0.5)
    assert stats["kl_ref"] == pytest.approx((math.e - 2) / 2)
    assert loss.item() == pytest.approx(0.5 * (math.e - 2) / 2)


def test_k3_is_finite_for_huge_log_ratios():
    kl = k3_kl(th.tensor([-1e4, 1e4]), th.zeros(2))
    assert th.isfinite(kl).all() and (kl > 0).all()
