"""Every env of the project keeps one reset and action contract: the drone simulator and the highway tasks
reject a misspelt reset option, a non-int episode id and a non-finite action with the same messages."""

import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("highway_env")

import sb3_worldvln  # noqa: E402, F401 - registers the ids

ENV_IDS = {
    "worldvln/UAVFlow-v0": dict(height=16, width=16),
    "worldvln/HighwayInstruct-v0": dict(height=16, width=16),
    "worldvln/ParkingInstruct-v0": dict(height=16, width=16),
}


@pytest.fixture(scope="module", params=list(ENV_IDS))
def env(request):
    env = gym.make(request.param, **ENV_IDS[request.param]).unwrapped
    yield env
    env.close()


@pytest.mark.parametrize("options, message", [
    ({"episode_idd": 3}, r"unknown reset options \['episode_idd'\]; valid: episode_id, split, instructions"),
    ({"episode_id": 3.7}, "episode_id must be an int, got 3.7"),
    ({"episode_id": True}, "episode_id must be an int, got True"),
    ({"episode_id": 0, "split": "tset"}, "split='tset' is not valid"),
])
def test_bad_reset_options_are_rejected_naming_the_valid_ones(env, options, message):
    with pytest.raises(ValueError, match=message):
        env.reset(options=options)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_a_non_finite_action_is_named_as_such(env, bad):
    env.reset(options={"episode_id": 0, "split": "val"})
    action = np.zeros(env.action_space.shape, np.float32)
    action[-1, 1] = bad
    index = [env.action_space.shape[0] - 1, 1]
    with pytest.raises(ValueError, match=rf"non-finite values \(NaN or inf; first at index \[[0, ]*{index[0]}, 1\]\)"):
        env.step(action)


def test_a_wrong_action_shape_names_both_shapes(env):
    env.reset(options={"episode_id": 0, "split": "val"})
    with pytest.raises(ValueError, match=r"actions have shape \((1, )?3,?\); expected"):
        env.step(np.zeros(3, np.float32))


def test_highway_env_creation_prints_nothing_on_stderr():
    # SDL probed the display servers on the viewer's first render; Wayland's probe printed
    # "error: XDG_RUNTIME_DIR is invalid or not set in the environment." where there is none.
    code = ("import gymnasium as gym, sb3_worldvln, os\n"
            "env = gym.make('worldvln/HighwayInstruct-v0', height=16, width=16)\n"
            "env.reset(options={'episode_id': 0})\n"
            "assert 'SDL_VIDEODRIVER' not in os.environ\n")
    environ = {k: v for k, v in os.environ.items() if k not in ("XDG_RUNTIME_DIR", "SDL_VIDEODRIVER")}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=environ, timeout=120)
    assert result.returncode == 0, result.stderr
    assert result.stderr == ""
