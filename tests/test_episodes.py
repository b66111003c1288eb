"""The env-agnostic evaluation loop: exact episodes on any VecEnv, records from the final infos, the guard."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

from sb3_worldvln.episodes import HoverPolicy, OraclePolicy, RandomPolicy, SB3Policy, run_episodes, summarize


class CountdownEnv(gym.Env):
    """Episode i lasts i + 1 steps of reward 1 and succeeds when i is even; ``endless`` never ends."""

    supports_exact_reset = True

    def __init__(self):
        self.observation_space = spaces.Box(-1.0, 1e3, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (3, 2), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        options = options or {}
        self.episode_id = options.get("episode_id", int(self.np_random.integers(100, 200)))
        self.endless = options.get("endless", False)
        self.t = 0
        return self._obs(), self._info()

    def step(self, action):
        assert action.shape == (3, 2)
        self.t += 1
        done = not self.endless and self.t > self.episode_id
        info = self._info()
        if done:
            info.update(is_success=self.episode_id % 2 == 0, class_id="even" if self.episode_id % 2 == 0 else "odd")
        return self._obs(), 1.0, done, False, info

    def _obs(self):
        return np.array([self.episode_id, self.t], np.float32)

    def _info(self):
        return {"episode_id": self.episode_id, "distance_to_goal": float(self.episode_id - self.t),
                "expert_action": np.full((3, 2), 0.5, np.float32)}


def _venv(n):
    return DummyVecEnv([CountdownEnv] * n)


def test_exact_episodes_run_to_their_end_in_order_with_refills():
    ids = [4, 0, 3, 1, 2]
    records = run_episodes(HoverPolicy(), _venv(2), [{"episode_id": i} for i in ids])
    assert [r["episode_id"] for r in records] == ids
    assert [r["length"] for r in records] == [i + 1 for i in ids]
    assert [r["return"] for r in records] == [float(i + 1) for i in ids]
    assert [r["success"] for r in records] == [i % 2 == 0 for i in ids]
    assert all(r["end_reason"] == "terminated" and r["distance_to_goal"] == -1.0 for r in records)
    stats = summarize(records, "class_id")
    assert stats["sr"] == 60.0 and stats["classes"]["even"]["n"] == 3 and stats["classes"]["odd"]["sr"] == 0.0


def test_a_count_takes_the_auto_reset_episodes_of_the_seeded_env():
    venv = _venv(3)
    venv.seed(7)
    first = run_episodes(OraclePolicy(), venv, 7)
    venv.seed(7)
    again = run_episodes(OraclePolicy(), venv, 7)
    assert len(first) == 7 and [r["episode_id"] for r in first] == [r["episode_id"] for r in again]
    assert all(100 <= r["episode_id"] < 200 and r["length"] == r["episode_id"] + 1 for r in first)


def test_the_guard_ends_an_endless_episode_and_the_run_goes_on():
    episodes = [{"episode_id": 1, "endless": True}, {"episode_id": 2}, {"episode_id": 0, "endless": True}]
    records = run_episodes(RandomPolicy(0, spaces.Box(-1, 1, (3, 2))), _venv(2), episodes, max_steps=5)
    assert [(r["end_reason"], r["length"]) for r in records] == [("max_steps", 5), ("terminated", 3), ("max_steps", 5)]
    assert records[0]["success"] is None
    with pytest.raises(ValueError, match="max_steps=0 must be >= 1"):
        run_episodes(HoverPolicy(), _venv(1), 1, max_steps=0)


def test_deterministic_flag_reaches_the_model():
    class Model:
        def __init__(self):
            self.flags = []

        def predict(self, obs, deterministic):
            self.flags.append(deterministic)
            return np.zeros((len(obs), 3, 2), np.float32), None

    for deterministic in (True, False):
        model = Model()
        run_episodes(SB3Policy(model, deterministic=deterministic), _venv(2), [{"episode_id": 1}] * 3)
        assert model.flags and set(model.flags) == {deterministic}
        direct = Model()  # a model passed as it is
        run_episodes(direct, _venv(2), [{"episode_id": 1}] * 3, deterministic=deterministic)
        assert direct.flags == model.flags


def test_bad_episodes_and_a_wrapper_that_would_miss_refills_are_named():
    with pytest.raises(ValueError, match="episodes=0 must be >= 1"):
        run_episodes(HoverPolicy(), _venv(1), 0)
    with pytest.raises(ValueError, match="reset-options dict or None"):
        run_episodes(HoverPolicy(), _venv(1), [3])
    with pytest.raises(ValueError, match="VecMonitor wrapper would not see"):
        run_episodes(HoverPolicy(), VecMonitor(_venv(1)), [{"episode_id": 0}, {"episode_id": 1}])
    # Options that fit in the first reset pass through a wrapper.
    records = run_episodes(HoverPolicy(), VecMonitor(_venv(2)), [{"episode_id": 0}, {"episode_id": 1}])
    assert [r["length"] for r in records] == [1, 2]
    with pytest.raises(ValueError, match="sub-envs \\[0\\] have none"):
        OraclePolicy().act(None, [{}])
