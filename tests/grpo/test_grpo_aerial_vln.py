"""GRPO on the real simulator VecEnv: the env contract it relies on (exact resets through
``set_options``, ``reset_infos`` with the expert, per-step distance, class ids) holds end to end."""

import numpy as np
import pytest
from stable_baselines3.common.logger import configure

from sb3_worldvln.grpo import GRPO

vec_env = pytest.importorskip("sb3_worldvln.envs.vec_env")


def test_grpo_runs_on_the_simulator_with_exact_groups(tmp_path):
    env = vec_env.AerialVLNVecEnv(8, height=16, width=16, context_frames=1, max_segments=3)
    model = GRPO("MultiInputPolicy", env, n_steps=3, batch_size=32, n_epochs=1, seed=0,
                 policy_kwargs=dict(net_arch=[16]))
    assert model._exact
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(48)
    buf = model.rollout_buffer
    first = buf.observations["frames"][0, 0].reshape(2, 4, -1)
    assert (first == first[:, :1]).all() and not (first[0, 0] == first[1, 0]).all()
    instruction = buf.observations["instruction"][0, 0].reshape(2, 4, -1)
    assert (instruction == instruction[:, :1]).all()
    assert buf.has_expert[buf.valid].all() and buf.has_distance[buf.valid].all()
    assert np.isfinite(buf.advantages).all()
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    assert any(key.startswith("rollout/success_rate/") for key in header)
