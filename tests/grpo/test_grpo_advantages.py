import numpy as np
import pytest

from sb3_worldvln.grpo.advantages import group_advantages

EPS = 1e-4


def test_segment_mode_hand_computed():
    # one group of 4, two segments; segment 0 rewards 1,2,3,4 (mean 2.5, sample std sqrt(5/3))
    rewards = np.array([[1.0, 0.0], [2.0, 0.0], [3.0, 1.0], [4.0, 1.0]])
    valid = np.ones_like(rewards, bool)
    adv, zero_std = group_advantages(rewards, valid, mode="segment", decay=0.9, eps=EPS)
    std0 = np.sqrt(5.0 / 3.0)
    np.testing.assert_allclose(adv[:, 0], (np.array([1, 2, 3, 4]) - 2.5) / (std0 + EPS))
    std1 = np.sqrt(1.0 / 3.0)  # rewards 0,0,1,1
    np.testing.assert_allclose(adv[:, 1], 0.9 * (np.array([0, 0, 1, 1]) - 0.5) / (std1 + EPS))
    assert not zero_std.any() and zero_std.shape == (2,)


def test_paper_decay_before_normalisation_cancels():
    """The trap: gamma^j r_j normalised per segment equals r_j normalised (up to eps)."""
    rng = np.random.default_rng(0)
    rewards = rng.normal(size=(4, 6))
    valid = np.ones_like(rewards, bool)
    gammas = 0.9 ** np.arange(6)
    paper, _ = group_advantages(rewards * gammas, valid, mode="segment", decay=1.0, eps=1e-12)
    undecayed, _ = group_advantages(rewards, valid, mode="segment", decay=1.0, eps=1e-12)
    np.testing.assert_allclose(paper, undecayed, rtol=1e-9)
    ours, _ = group_advantages(rewards, valid, mode="segment", decay=0.9, eps=1e-12)
    np.testing.assert_allclose(ours, undecayed * gammas, rtol=1e-9)
    assert not np.allclose(ours, paper)


def test_ended_member_keeps_its_final_reward_in_later_statistics():
    rewards = np.array([[1.0, 5.0, 9.0], [2.0, 0.0, 0.0], [3.0, 3.0, 0.0], [4.0, 4.0, 4.0]])
    valid = np.array([[1, 1, 1], [1, 0, 0], [1, 1, 0], [1, 1, 1]], bool)
    rewards_garbage = np.where(valid, rewards, np.nan)
    adv, _ = group_advantages(rewards_garbage, valid, mode="mean", decay=1.0)
    # segment 1: member 1 carries 2, member 2 is 3 -> values 5, 2, 3, 4, mean 3.5
    np.testing.assert_allclose(adv[:, 1], [1.5, 0.0, -0.5, 0.5])
    # segment 2: values 9, 2, 3, 4, mean 4.5; only members 0 and 3 executed it
    np.testing.assert_allclose(adv[:, 2], [4.5, 0.0, 0.0, -0.5])
    assert np.isfinite(adv).all()


def test_loo_baseline():
    rewards = np.array([[1.0], [2.0], [3.0], [6.0]])
    adv, _ = group_advantages(rewards, np.ones_like(rewards, bool), mode="loo", decay=1.0)
    np.testing.assert_allclose(adv[:, 0], [1 - 11 / 3, 2 - 10 / 3, 3 - 9 / 3, 6 - 6 / 3])


def test_group_mode_normalises_over_all_executed_segments():
    rewards = np.array([[0.0, 2.0], [4.0, 0.0]])
    valid = np.array([[1, 1], [1, 0]], bool)
    adv, zero_std = group_advantages(rewards, valid, mode="group", decay=0.5, eps=EPS)
    values = np.array([0.0, 2.0, 4.0])  # mean 2, sample std 2
    expected = (values - 2.0) / (2.0 + EPS)
    np.testing.assert_allclose(adv, [[expected[0], 0.5 * expected[1]], [expected[2], 0.0]])
    assert zero_std.shape == (1,) and not zero_std[0]


def test_zero_std_cells_give_zero_advantage_and_are_counted():
    rewards = np.array([[[1.0, 0.0], [1.0, 1.0]], [[2.0, 2.0], [2.0, 2.0]]])  # two groups of 2
    adv, zero_std = group_advantages(rewards, np.ones_like(rewards, bool))
    assert (adv[1] == 0).all() and (adv[0, :, 0] == 0).all()
    assert adv[0, 0, 1] < 0 < adv[0, 1, 1]
    assert zero_std.tolist() == [True, False, True, True]


def test_batched_groups_match_single_groups():
    rng = np.random.default_rng(1)
    rewards = rng.normal(size=(3, 2, 4, 5))
    valid = np.arange(5)[None, None, None, :] < rng.integers(1, 6, size=(3, 2, 4, 1))
    for mode in ("segment", "group", "mean", "loo"):
        batched, _ = group_advantages(rewards, valid, mode=mode)
        single, _ = group_advantages(rewards[2, 1], valid[2, 1], mode=mode)
        np.testing.assert_allclose(batched[2, 1], single)
        assert (batched[~valid] == 0).all()


def test_invalid_arguments():
    r, v = np.zeros((4, 2)), np.ones((4, 2), bool)
    with pytest.raises(ValueError, match="mode"):
        group_advantages(r, v, mode="median")
    with pytest.raises(ValueError, match="decay"):
        group_advantages(r, v, decay=0.0)
    with pytest.raises(ValueError, match="at least 2"):
        group_advantages(r[:1], v[:1])
