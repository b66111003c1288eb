"""``sb3-worldvln fly``: the README's path (a model trained at 32x32, flown with --dry-run), one-line
errors for what cannot be matched, and a flight against ``sim-vehicle`` running in another process."""

import socket
import subprocess
import sys
import time
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from gymnasium import spaces

from sb3_worldvln.cli import main

pytestmark = pytest.mark.filterwarnings("ignore:The `render_mode` attribute")


@pytest.fixture(scope="module")
def model_32(tmp_path_factory):
    """A tiny policy trained for a few steps at the demo's 32x32 (other sizes the simulator's defaults)."""
    from stable_baselines3 import PPO

    from sb3_worldvln.envs.vec_env import AerialVLNVecEnv
    from sb3_worldvln.policy import WorldVLNPolicy

    path = tmp_path_factory.mktemp("model") / "model.zip"
    env = AerialVLNVecEnv(2, height=32, width=32)
    PPO(WorldVLNPolicy, env, n_steps=2, batch_size=4, n_epochs=1, policy_kwargs={"preset": "tiny"}).learn(4).save(path)
    return str(path)


def test_dry_run_flies_a_model_trained_at_32x32(model_32, tmp_path, capsys):
    import torch

    before = torch.get_num_threads()
    try:
        code = main(["fly", "--dry-run", "--model", model_32, "--instruction", "fly forward 3 meters",
                     "--max-segments", "1", "--threads", "2", "--log-dir", str(tmp_path / "logs")])
        assert torch.get_num_threads() == 2  # the policy ran on the threads asked for
    finally:
        torch.set_num_threads(before)
    out = capsys.readouterr().out
    assert code == 0, out
    assert "model: 32x32 frames, 8 context frames, K=8" in out and "2 torch thread(s)" in out
    assert "episode 0 ended" in out


def test_dry_run_flies_a_glove_model_on_its_own_ids_and_names_unknown_words(tmp_path, capsys):
    from stable_baselines3 import PPO

    from sb3_worldvln.envs.vec_env import AerialVLNVecEnv
    from sb3_worldvln.policy import WorldVLNPolicy

    env = AerialVLNVecEnv(2, height=32, width=32, context_frames=4, segment_len=4, tokenizer="glove")
    path = tmp_path / "glove.zip"
    PPO(WorldVLNPolicy, env, n_steps=2, batch_size=4, n_epochs=1, policy_kwargs={"preset": "tiny"}).learn(4).save(path)
    code = main(["fly", "--dry-run", "--model", str(path), "--instruction", "glide forward 3 metres, zorblax",
                 "--max-segments", "1", "--log-dir", str(tmp_path / "logs")])
    out, err = capsys.readouterr()
    assert code == 0, out
    assert "instructions of 48 glove-v1 tokens" in out and "episode 0 ended" in out
    assert "does not know these words of --instruction: zorblax (tokenizer glove-v1)" in err


def test_what_fly_cannot_match_is_one_line(monkeypatch, capsys):
    odd = SimpleNamespace(
        observation_space=spaces.Dict(frames=spaces.Box(0, 255, (9, 32, 32, 3), np.uint8),
                                      instruction=spaces.Box(0, 4095, (48,), np.int64),
                                      state=spaces.Box(-np.inf, np.inf, (7,), np.float32)),
        action_space=spaces.Box(-1, 1, (8, 4), np.float32))
    monkeypatch.setattr("sb3_worldvln.checkpoints.load_model", lambda path, device="cpu": odd)
    assert main(["fly", "--dry-run", "--model", "odd.zip", "--instruction", "hover"]) == 2
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 2 and out[-1].startswith("sb3-worldvln fly: error: cannot fly this model: its observation "
                                                "'state'")
    odd.action_space = spaces.Box(-1, 1, (8, 3), np.float32)
    assert main(["fly", "--dry-run", "--model", "odd.zip", "--instruction", "hover"]) == 2
    out = capsys.readouterr().out.strip().splitlines()
    assert out == ["sb3-worldvln fly: error: cannot fly odd.zip: the model's spaces are not the simulator's "
                   "(frames (T, H, W, 3), action (K, 4)): " + f"{odd.observation_space}, {odd.action_space}"]


def test_fly_against_sim_vehicle_in_another_process_first_reset(tmp_path, monkeypatch, capsys):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        free_port = s.getsockname()[1]
    video = str(tmp_path / "clip.avi")
    writer = cv2.VideoWriter(video, cv2.VideoWriter_fourcc(*"MJPG"), 10, (32, 32))
    for i in range(300):  # 30 s, played in real time
        writer.write(np.full((32, 32, 3), (i % 255, 80, 160), np.uint8))
    writer.release()
    vehicle = subprocess.Popen([sys.executable, "-m", "sb3_worldvln.cli", "sim-vehicle", "--connect",
                                f"udpin://127.0.0.1:{free_port}", "--duration", "60"],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert "documented-behaviour" in vehicle.stdout.readline()  # it is listening
        monkeypatch.setattr("builtins.input", lambda prompt: "go")
        t0 = time.monotonic()
        code = main(["fly", "--connect", f"udpout://127.0.0.1:{free_port}", "--camera", video, "--model", "hover",
                     "--instruction", "hover", "--allow-arming", "--max-segments", "2",
                     "--log-dir", str(tmp_path / "logs")])
        out = capsys.readouterr()
        assert code == 0, out.out + out.err
        assert "episode 0 ended: stop" in out.out and time.monotonic() - t0 < 40
    finally:
        vehicle.terminate()
        vehicle.wait(timeout=10)
