"""``sb3-worldvln average``: the weight mean by hand, what it refuses, and the CLI's saved zip."""

import pytest
import torch

from sb3_worldvln.average import average_state_dicts
from sb3_worldvln.checkpoints import load_model
from sb3_worldvln.cli import main

ENV = dict(height=32, width=32, context_frames=4, segment_len=4, max_segments=2)


def test_mean_of_floats_and_last_of_integers():
    states = [{"w": torch.tensor([1.0, 2.0]), "count": torch.tensor([3])},
              {"w": torch.tensor([2.0, 4.0]), "count": torch.tensor([5])},
              {"w": torch.tensor([6.0, 0.0]), "count": torch.tensor([7])}]
    averaged = average_state_dicts(states)
    torch.testing.assert_close(averaged["w"], torch.tensor([3.0, 2.0]))
    assert averaged["count"].tolist() == [7] and averaged["w"].dtype == torch.float32


@pytest.mark.parametrize("states, match", [
    ([{"w": torch.zeros(2)}], "at least 2"),
    ([{"w": torch.zeros(2)}, {"v": torch.zeros(2)}], "'v'"),
    ([{"w": torch.zeros(2)}, {"w": torch.zeros(3)}], r"shape \(2,\)"),
])
def test_refuses_what_is_not_one_architecture(states, match):
    with pytest.raises(ValueError, match=match):
        average_state_dicts(states)


def test_cli_writes_a_loadable_zip_with_the_mean_weights(tmp_path):
    from stable_baselines3 import PPO

    from sb3_worldvln.envs.vec_env import AerialVLNVecEnv
    from sb3_worldvln.policy import WorldVLNPolicy

    torch.set_num_threads(1)
    env = AerialVLNVecEnv(2, **ENV)
    paths = []
    for seed in (0, 1):
        model = PPO(WorldVLNPolicy, env, n_steps=2, batch_size=4, n_epochs=1, policy_kwargs={"preset": "tiny"},
                    seed=seed)
        paths.append(str(tmp_path / f"snapshot{seed}.zip"))
        model.save(paths[-1])
    out = tmp_path / "average.zip"
    assert main(["average", *paths, "--out", str(out)]) == 0

    first, second = (load_model(p).policy.state_dict() for p in paths)
    averaged = load_model(str(out))
    state = averaged.policy.state_dict()
    name = next(n for n, v in first.items() if v.is_floating_point() and not torch.equal(v, second[n]))
    torch.testing.assert_close(state[name], (first[name] + second[name]) / 2)
    obs = env.reset()
    actions, _ = averaged.predict(obs, deterministic=True)
    assert actions.shape == (2, 4, 4)


def test_cli_refuses_a_single_snapshot(tmp_path):
    with pytest.raises(ValueError, match="at least 2"):
        main(["average", str(tmp_path / "only.zip"), "--out", str(tmp_path / "out.zip")])
