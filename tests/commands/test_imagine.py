import imageio.v2 as imageio
import numpy as np
import pytest

from sb3_worldvln.commands.imagine import add_arguments, gif_frames, run, strip_image
from sb3_worldvln.sft import build_model

pytestmark = pytest.mark.usefixtures("one_thread")


def test_strip_puts_real_frames_above_imagined_ones():
    real = np.full((2, 3, 4, 5, 3), 10, np.uint8)
    imagined = np.full((2, 3, 4, 5, 3), 200, np.uint8)
    real[1, 2] = 50
    strip = strip_image(real, imagined, gap=1)
    # 2 segments of (4 + 1 + 4) rows with 1 row between; 3 frames of 5 columns with 1 between.
    assert strip.shape == (2 * 9 + 1, 3 * 5 + 2, 3)
    assert (strip[0:4, 0:5] == 10).all() and (strip[5:9, 0:5] == 200).all()
    assert (strip[4, :] == 255).all() and (strip[:, 5] == 255).all()
    assert (strip[10:14, 12:17] == 50).all()  # segment 1, frame 2, real row
    frames = gif_frames(real, imagined, scale=2, gap=1)
    assert len(frames) == 6 and frames[0].shape == (2 * 9, 10, 3)
    assert (frames[5][:8] == 50).all() and (frames[5][10:] == 200).all()


def test_imagine_command_writes_png_and_gif(tmp_path, capsys):
    import argparse

    model = build_model({"suite": "uavflow", "height": 32, "width": 32}, "tiny")
    model.save(tmp_path / "model.zip")
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    args = parser.parse_args(["--model", str(tmp_path / "model.zip"), "--episode-id", "3", "--split", "val",
                              "--out", str(tmp_path / "probe"), "--scale", "1"])
    assert run(args) == 0
    png = imageio.imread(tmp_path / "probe" / "imagine_uavflow_val_3.png")
    gif = imageio.mimread(tmp_path / "probe" / "imagine_uavflow_val_3.gif")
    segments = (png.shape[0] + 2) // (2 * 32 + 4)
    assert segments >= 1 and png.shape[1] == 8 * 32 + 7 * 2
    assert len(gif) == 8 * segments and gif[0].shape[:2] == (2 * 32 + 2, 32)
    assert "MSE per segment" in capsys.readouterr().out


def test_real_frames_are_each_segments_newest_frames_up_to_the_last(one_thread):
    """Over several segments, the probe's real block s is the newest K frames after segment s (the last
    one from the terminal observation) of the episode flown alone with the same actions."""
    import numpy as np
    import torch

    from sb3_worldvln.commands.imagine import imagine_episode
    from sb3_worldvln.envs.aerial_vln import AerialVLNEnv
    from sb3_worldvln.envs.spaces import interface_fields

    model = build_model({"suite": "uavflow", "height": 32, "width": 32}, "tiny")
    model.policy.set_deterministic_mode("argmax")  # an untrained head's expected action is a stop
    result = imagine_episode(model, "uavflow", 3, "val", max_segments=3)
    fields = interface_fields(model.observation_space, model.action_space)
    k = fields["segment_len"]
    assert result["real"].shape == result["imagined"].shape == (3, k, 32, 32, 3)
    env = AerialVLNEnv("uavflow", split="val", max_segments=3, **fields)
    obs, _ = env.reset(options={"episode_id": 3})
    for real in result["real"]:
        with torch.no_grad():
            tensor, _ = model.policy.obs_to_tensor({k: v[None] for k, v in obs.items()})
            actions = model.policy.sample_segment(tensor, deterministic=True).actions.numpy()[0]
        obs, *_, info = env.step(actions)
        np.testing.assert_array_equal(real, obs["frames"][-k:])
    assert result["metrics"] == info["metrics"] and not np.array_equal(result["real"][0], result["real"][-1])
