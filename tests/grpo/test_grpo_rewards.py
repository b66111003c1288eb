import numpy as np
import pytest

from sb3_worldvln.grpo.rewards import RewardConfig, segment_rewards, trajectory_distance


def test_trajectory_distance_weights_xyz_yaw_all():
    executed = np.zeros((2, 4))
    expert = np.zeros((2, 4))
    expert[0, 0] = 1.0  # one xyz error of 1 out of 6 xyz values
    expert[1, 3] = 2.0  # one yaw error of 2 out of 2 yaw values
    mse_xyz, mse_yaw, mse_all = 1.0 / 6, 4.0 / 2, 5.0 / 8
    expected = 0.45 * mse_xyz + 0.45 * mse_yaw + 0.1 * mse_all
    assert trajectory_distance(executed, expert, RewardConfig()) == pytest.approx(expected)


def test_trajectory_distance_batches_over_leading_dims():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(3, 5, 2, 4)), rng.normal(size=(3, 5, 2, 4))
    d = trajectory_distance(a, b, RewardConfig())
    assert d.shape == (3, 5)
    assert d[1, 2] == pytest.approx(trajectory_distance(a[1, 2], b[1, 2], RewardConfig()))


def _inputs(j=3, n=2, k=2, a=2):
    return dict(
        executed=np.zeros((j, n, k, a)),
        expert=np.zeros((j, n, k, a)),
        has_expert=np.ones((j, n), bool),
        goal_distance=np.zeros((j, n)),
        has_distance=np.ones((j, n), bool),
        env_reward=np.zeros((j, n)),
        ref_log_prob=np.zeros((j, n)),
        success=np.zeros(n, bool),
        valid=np.ones((j, n), bool),
    )


def test_dense_task_reward_and_weighted_total():
    x = _inputs()
    x["goal_distance"][:, 0] = [3.0, 1.0, 0.0]
    x["expert"][:, 0] = 1.0  # d = 0.45 + 0.45 + 0.1 = 1 -> r_traj = 0.5 for member 0
    x["ref_log_prob"][:, 0] = -2.0
    terms = segment_rewards(**x, config=RewardConfig())
    np.testing.assert_allclose(terms["task"][:, 0], [0.25, 0.5, 1.0])
    np.testing.assert_allclose(terms["traj"][:, 0], 0.5)
    expected = 0.2 * 0.5 + 0.7 * np.array([0.25, 0.5, 1.0]) + 0.1 * -2.0
    np.testing.assert_allclose(terms["total"][:, 0], expected)
    np.testing.assert_allclose(terms["total"][:, 1], 0.2 + 0.7)


def test_final_distance_is_broadcast_when_not_reported_every_step():
    x = _inputs()
    x["has_distance"][:] = False
    x["has_distance"][2, 0] = True
    x["goal_distance"][2, 0] = 1.0
    x["env_reward"][:] = 7.0
    terms = segment_rewards(**x, config=RewardConfig())
    np.testing.assert_allclose(terms["task"][:, 0], 0.5)  # outcome reward on every segment
    np.testing.assert_allclose(terms["task"][:, 1], 7.0)  # no distance at all: the env's reward


def test_success_bonus_and_missing_expert_and_mask():
    x = _inputs()
    x["success"][1] = True
    x["has_expert"][0, 0] = False
    x["valid"][2, 1] = False
    x["goal_distance"][2, 1] = np.nan  # garbage after the member's end must not leak
    terms = segment_rewards(**x, config=RewardConfig(success_bonus=2.0))
    np.testing.assert_allclose(terms["task"][:, 1], [3.0, 3.0, 0.0])
    assert terms["traj"][0, 0] == 0.0 and terms["traj"][1, 0] == 1.0
    assert all(terms[name][2, 1] == 0.0 for name in terms)


@pytest.mark.parametrize("field", ["traj_weight", "task_weight", "ref_weight", "success_bonus"])
def test_config_rejects_negative_weights(field):
    with pytest.raises(ValueError, match=field):
        RewardConfig(**{field: -0.1})


def test_config_rejects_all_zero_mix():
    with pytest.raises(ValueError, match="at least one"):
        RewardConfig(xyz_weight=0.0, yaw_weight=0.0, all_weight=0.0)
