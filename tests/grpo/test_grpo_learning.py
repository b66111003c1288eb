"""GRPO must learn: on the toy env the expert (straight to the goal) is optimal; an untrained
policy outputs ~0, stops at once and stays ~2 m from the goal."""

import pytest
import torch as th
from grpo_toy_env import evaluate, make_vec_env

from sb3_worldvln.grpo import GRPO


def _train(total_timesteps: int, seed: int, **kwargs) -> tuple[tuple[float, float], tuple[float, float]]:
    th.manual_seed(seed)
    config = dict(
        learning_rate=1e-3, n_steps=4, n_rounds=2, batch_size=64, n_epochs=4,
        policy_kwargs=dict(net_arch=[32, 32]), seed=seed,
    )
    model = GRPO("MultiInputPolicy", make_vec_env(16), **{**config, **kwargs})
    before = evaluate(model)
    model.learn(total_timesteps)
    return before, evaluate(model)


def test_grpo_raises_reward_fast():
    (dist_before, sr_before), (dist_after, sr_after) = _train(2_500, seed=0)
    assert dist_before > 1.5 and sr_before == 0.0
    assert dist_after < 0.5 * dist_before
    assert sr_after >= 0.5


def test_no_learning_without_updates():
    """The same run with a zero learning rate must not improve: the test above can fail."""
    (dist_before, _), (dist_after, sr_after) = _train(2_500, seed=0, learning_rate=0.0)
    assert dist_after == pytest.approx(dist_before) and sr_after == 0.0


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["segment", "group", "mean", "loo"])
@pytest.mark.parametrize("seed", [1, 2])
def test_grpo_learns_from_the_task_reward_alone(mode, seed):
    """No expert term: the goal distance (and the reference prior) are the only rewards. "mean" (no
    std division) gets advantages ~10x smaller here and, at the same learning rate, only halves the
    distance in this budget (measured SR ~0.2 against >= 0.5 for the normalised modes)."""
    (dist_before, _), (dist_after, sr_after) = _train(8_000, seed=seed, advantage_mode=mode, traj_weight=0.0)
    assert dist_after < 0.5 * dist_before
    if mode != "mean":
        assert sr_after >= 0.5
