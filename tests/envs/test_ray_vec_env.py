"""RayVecEnv on a local Ray instance: the SB3 VecEnv contract, bit-exact against the in-process batched
env, GRPO's groups inside one actor, PPO and GRPO learning through it, and actors that die or hang."""

import functools
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

ray = pytest.importorskip("ray")

from sb3_worldvln.env_util import make_vec_env  # noqa: E402
from sb3_worldvln.envs.ray_vec_env import RayVecEnv, RayWorkerError  # noqa: E402
from sb3_worldvln.envs.vec_env import AerialVLNVecEnv  # noqa: E402
from sb3_worldvln.grpo import GRPO  # noqa: E402

SMALL = dict(height=24, width=24, max_segments=4)
# The smallest shapes the WorldVLN tiny preset accepts (as tests/grpo/test_grpo_worldvln.py).
TINY_ENV = dict(height=32, width=32, context_frames=4, segment_len=4, max_segments=2)
TIMEOUT_S = 60.0
# A quarter CPU per actor: the module's envs fit the instance's 2 CPUs together.
QUARTER = dict(timeout_s=TIMEOUT_S, actor_options={"num_cpus": 0.25})

# The actors cannot import this test module: its factories and envs travel to them by value.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

pytestmark = [pytest.mark.usefixtures("one_thread"), pytest.mark.timeout(120)]


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="warning")
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def venv():
    """2 actors x 2 sub-envs: whole GRPO groups of 2 in each."""
    env = RayVecEnv([functools.partial(AerialVLNVecEnv, 2, **SMALL)] * 2, group_size=2, **QUARTER)
    yield env
    env.close()


def _assert_same_step(a, b):
    for k in a[0]:
        np.testing.assert_array_equal(a[0][k], b[0][k], err_msg=k)
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2], b[2])
    for info_a, info_b in zip(a[3], b[3]):
        assert info_a.keys() == info_b.keys()
        for key in ("expert_action", "episode", "success", "TimeLimit.truncated", "distance_to_goal"):
            np.testing.assert_equal(info_a.get(key), info_b.get(key), err_msg=key)
        for k in info_b.get("terminal_observation", {}):
            np.testing.assert_array_equal(info_a["terminal_observation"][k], info_b["terminal_observation"][k])


def test_vec_env_contract(venv):
    assert venv.num_envs == 4 and venv.actor_slices == [slice(0, 2), slice(2, 4)]
    assert venv.supports_exact_reset is True and venv.render_mode is None
    assert venv.seed(5) == [5, 6, 7, 8]
    obs = venv.reset()
    assert len(venv.reset_infos) == 4
    for i in range(4):
        assert venv.observation_space.contains({k: v[i] for k, v in obs.items()})
    stop = np.zeros((4, *venv.action_space.shape), np.float32)  # a zero segment is a stop: every env ends
    obs, rewards, dones, infos = venv.step(stop)
    assert rewards.shape == (4,) and dones.dtype == bool and dones.all() and len(infos) == 4
    for i, info in enumerate(infos):
        assert venv.observation_space.contains(info["terminal_observation"])
        assert info["episode"]["l"] == 1 and info["TimeLimit.truncated"] is False
        assert obs["state"][i][-1] == 0.0  # already the next episode's first observation
        assert info["terminal_observation"]["frames"].flags.writeable and info["expert_action"].flags.writeable
    # Per-sub-env calls route to the actor holding each index and come back in the order asked.
    episodes = venv.env_method("get_episode", indices=[3, 0, 2])
    assert [e.episode_id for e in episodes] == [venv.reset_infos[i]["episode_id"] for i in (3, 0, 2)]
    assert venv.get_attr("supports_exact_reset") == [True] * 4
    assert venv.get_attr("config", indices=1)[0].height == 24
    assert venv.env_is_wrapped(Monitor) == [False] * 4
    with pytest.raises(AttributeError, match="sub-env attribute 'nope' is not available"):
        venv.get_attr("nope")
    with pytest.raises(AttributeError, match="cannot set 'x'"):
        venv.set_attr("x", 1)
    with pytest.raises(ValueError, match="non-finite"):  # the env's own one-line error
        venv.step(np.full_like(stop, np.nan))
    with pytest.raises(IndexError, match="out of range"):
        venv.get_attr("config", indices=[4])
    images = venv.get_images()
    assert len(images) == 4 and images[0].shape == (256, 512, 3)


def test_bit_exact_against_the_in_process_env_for_seeds_options_and_auto_resets(venv):
    local = AerialVLNVecEnv(4, **SMALL)
    try:
        rng = np.random.default_rng(0)
        # seed(), per-sub-env options (GRPO's exact groups), and GRPO's per-sub-env pending seeds.
        resets = [lambda e: e.seed(11),
                  lambda e: e.set_options([{"episode_id": i, "split": "val"} for i in (3, 3, 8, 8)]),
                  lambda e: setattr(e, "_seeds", [21, 21, 40, 40])]
        dones_seen = 0
        for set_up in resets:
            set_up(venv)
            set_up(local)
            obs_r, obs_l = venv.reset(), local.reset()
            for k in obs_l:
                np.testing.assert_array_equal(obs_r[k], obs_l[k], err_msg=k)
            for a, b in zip(venv.reset_infos, local.reset_infos):
                assert a["episode_id"] == b["episode_id"] and a["split"] == b["split"]
            for _ in range(5):  # past max_segments: truncations, stops and auto-resets
                experts = np.stack([info["expert_action"] for info in local.reset_infos])
                actions = np.where(rng.random((4, 1, 1)) < 0.3, experts, rng.uniform(-1, 1, experts.shape))
                step_r, step_l = venv.step(actions.astype(np.float32)), local.step(actions.astype(np.float32))
                _assert_same_step(step_r, step_l)
                for i in np.flatnonzero(step_l[2]):
                    assert venv.reset_infos[i]["episode_id"] == local.reset_infos[i]["episode_id"]
                dones_seen += int(step_l[2].sum())
        assert dones_seen >= 4
    finally:
        local.close()


def test_grpo_groups_share_one_episode_inside_one_actor_and_learn(venv, tmp_path):
    model = GRPO("MultiInputPolicy", venv, group_size=2, n_steps=3, batch_size=32, n_epochs=1, seed=0,
                 policy_kwargs=dict(net_arch=[16]))
    assert model._exact
    model._reset_groups(venv)
    ids = [e.episode_id for e in venv.env_method("get_episode")]
    assert ids[0] == ids[1] and ids[2] == ids[3] and ids[0] != ids[2]
    model.learn(24)
    buf = model.rollout_buffer
    first = buf.observations["frames"][0, 0].reshape(2, 2, -1)
    assert (first == first[:, :1]).all() and not (first[0, 0] == first[1, 0]).all()
    assert buf.has_expert[buf.valid].all() and buf.has_distance[buf.valid].all()
    assert np.isfinite(buf.advantages).all()


def test_make_vec_env_ray_splits_n_envs_into_actors_and_matches_the_batched_env():
    env = make_vec_env("worldvln/UAVFlow-v0", n_envs=4, seed=7, vec_env_cls="ray", n_actors=2, env_kwargs=SMALL,
                       ray_kwargs=dict(group_size=2, **{**QUARTER, "timeout_s": 30.0}))
    local = make_vec_env("worldvln/UAVFlow-v0", n_envs=4, seed=7, env_kwargs=SMALL)
    try:
        assert isinstance(env, RayVecEnv) and env.actor_slices == [slice(0, 2), slice(2, 4)]
        assert env.timeout_s == 30.0  # ray_kwargs reach RayVecEnv
        obs_r, obs_l = env.reset(), local.reset()
        for k in obs_l:
            np.testing.assert_array_equal(obs_r[k], obs_l[k], err_msg=k)
        actions = np.stack([info["expert_action"] for info in local.reset_infos])
        _assert_same_step(env.step(actions), local.step(actions))
    finally:
        env.close()
        local.close()


def test_whole_groups_per_actor_are_required():
    with pytest.raises(ValueError, match=r"actor 0 holds 3 sub-envs, not a multiple of group_size=2"):
        RayVecEnv([functools.partial(DummyVecEnv, [_cartpole] * 3)], group_size=2, **QUARTER)


def test_ppo_and_grpo_learn_with_the_worldvln_policy_through_it():
    env = RayVecEnv([functools.partial(AerialVLNVecEnv, 2, **TINY_ENV)], group_size=2, **QUARTER)
    try:
        ppo = PPO(_worldvln_policy(), env, n_steps=2, batch_size=4, n_epochs=1, seed=0,
                  policy_kwargs={"preset": "tiny"})
        ppo.learn(4)
        assert ppo.num_timesteps >= 4
        grpo = GRPO("WorldVLNPolicy", env, group_size=2, n_steps=2, batch_size=8, n_epochs=1,
                    learning_rate=1e-3, seed=0, policy_kwargs={"preset": "tiny"})
        assert grpo._latent_mode and grpo._exact
        grpo.learn(4)
        assert grpo.num_timesteps >= 4
    finally:
        env.close()


def test_a_dead_actor_or_a_hung_one_is_a_clear_error_within_the_bound():
    env = RayVecEnv([functools.partial(DummyVecEnv, [_stuck]), functools.partial(DummyVecEnv, [_cartpole])],
                    **QUARTER)
    try:
        env.reset()
        env.set_attr("marker", 7, indices=[1])
        assert env.get_attr("marker", indices=[1]) == [7]
        # OrderEnforcing, not TimeLimit: importing rl_zoo3 (other tests do) replaces gymnasium's TimeLimit with
        # its PatchedTimeLimit in this process only, so the actors' CartPoles are wrapped by another class.
        assert env.env_is_wrapped(gym.wrappers.OrderEnforcing) == [True, True]
        assert env.env_is_wrapped(gym.wrappers.RecordEpisodeStatistics) == [False, False]
        env.timeout_s = 2
        ray.kill(env._actors[1])
        start = time.monotonic()
        # Reported at once, although actor 0 is still busy with its step.
        with pytest.raises(RayWorkerError, match=r"^Ray actor 1 of RayVecEnv \(sub-envs 1 to 1\) died during "
                                                 r"step: .*ray\.kill"):
            env.step(np.zeros(2, np.int64))
        assert time.monotonic() - start < 1.5
        with pytest.raises(TimeoutError, match=r"^Ray actor 0 of RayVecEnv \(sub-envs 0 to 0\) did not finish "
                                               r"get_attr within 2 s"):
            env.get_attr("render_mode", indices=0)
        assert time.monotonic() - start < 5
    finally:
        start = time.monotonic()
        env.close()
        env.close()
        assert time.monotonic() - start < 5
    with pytest.raises(RuntimeError, match="closed"):
        env.reset()


def test_a_factory_that_builds_no_vec_env_is_named():
    with pytest.raises(RayWorkerError, match="actor 0 .* died during start: .*must return an SB3 VecEnv"):
        RayVecEnv([_cartpole], **QUARTER)


def test_a_driver_attaches_to_a_running_cluster_by_address_and_leaves_it_running():
    # A second driver process, as on a cluster node: RayVecEnv(address=...) joins this module's instance.
    code = (
        "import functools, gymnasium as gym, numpy as np, ray\n"
        "from stable_baselines3.common.vec_env import DummyVecEnv\n"
        "from sb3_worldvln.envs.ray_vec_env import RayVecEnv\n"
        "make = functools.partial(DummyVecEnv, [functools.partial(gym.make, 'CartPole-v1')] * 2)\n"
        f"env = RayVecEnv([make], address={ray.get_runtime_context().gcs_address!r}, actor_options={{'num_cpus': 0}})\n"
        "assert env.num_envs == 2 and env.reset().shape == (2, 4)\n"
        "env.step(np.zeros(2, np.int64))\n"
        "env.close()\n"
        "assert not ray.is_initialized()\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=90)
    assert result.returncode == 0, result.stderr[-2000:]
    assert ray.cluster_resources()["CPU"] == 2  # the cluster is still up for this driver


def test_without_ray_the_error_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # what `import ray` sees where it is not installed
    with pytest.raises(ImportError, match=r"^RayVecEnv needs Ray, which is not installed: "
                                          r"pip install 'sb3-worldvln\[ray\]'$"):
        RayVecEnv([_cartpole])


def _worldvln_policy():
    from sb3_worldvln.policy import WorldVLNPolicy

    return WorldVLNPolicy


def _cartpole() -> gym.Env:
    return gym.make("CartPole-v1")


class _Stuck(gym.Wrapper):
    """A CartPole whose steps never finish in time."""

    def step(self, action):
        time.sleep(60)
        return super().step(action)


def _stuck() -> gym.Env:
    return _Stuck(_cartpole())
