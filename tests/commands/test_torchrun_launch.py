"""The documented launch: torchrun's own launcher (static rendezvous on 127.0.0.1) starting 2 gloo ranks of
``sb3-worldvln train`` and of ``sb3-worldvln sft``; rank 0 writes, the ranks agree, the outputs load."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import yaml

from sb3_worldvln.distributed import free_loopback_port


def _torchrun(tmp_path, *command: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc_per_node", "2",
         "--master_addr", "127.0.0.1", "--master_port", str(free_loopback_port()), "-m", "sb3_worldvln.cli", *command],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=240)


@pytest.mark.timeout(300)
def test_grpo_under_torchrun_checks_its_ranks_and_rank_0_saves(tmp_path):
    out = tmp_path / "grpo"
    done = _torchrun(tmp_path, "train", "--preset", "tiny", "--n-envs", "4", "--group-size", "4", "--n-steps", "2",
                     "--batch-size", "8", "--n-epochs", "1", "--timesteps", "32", "--env-kwargs",
                     "{height: 32, width: 32}", "--save-path", str(out), "--no-tensorboard", "--check-sync")
    assert done.returncode == 0, done.stderr[-2000:]
    assert sorted(p.name for p in out.iterdir()) == ["config.yml", "model.zip"]
    assert yaml.safe_load((out / "config.yml").read_text())["world_size"] == 2
    from sb3_worldvln.grpo import GRPO

    model = GRPO.load(out / "model.zip", device="cpu")
    assert model.num_timesteps >= 32  # every rank's segments count toward the one budget


@pytest.mark.timeout(300)
def test_stage_1_under_torchrun_writes_one_model(tmp_path):
    out = tmp_path / "sft"
    done = _torchrun(tmp_path, "sft", "--out", str(out), "--episodes", "4", "--n-envs", "2", "--height", "32",
                     "--width", "32", "--preset", "tiny", "--minutes", "0.02", "--min-main-steps", "2",
                     "--final-eval", "0", "--eval-every", "0")
    assert done.returncode == 0, done.stderr[-2000:]
    assert (out / "model.zip").exists() and (out / "history.json").exists()
    import json

    assert json.loads((out / "history.json").read_text())["world_size"] == 2
