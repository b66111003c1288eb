"""``sb3-worldvln bench gpu``: one line and exit 2 without CUDA, and a CPU smoke run that writes every figure."""

import json

import pytest
import torch

from sb3_worldvln.bench.gpu import result_path
from sb3_worldvln.cli import main

pytestmark = pytest.mark.usefixtures("one_thread")
NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message of a machine without CUDA")


@NO_CUDA
def test_gpu_bench_without_cuda_says_so_and_exits_2(tmp_path, capsys):
    assert main(["bench", "gpu", "--out-dir", str(tmp_path)]) == 2
    out = capsys.readouterr()
    lines = (out.out + out.err).strip().splitlines()
    assert len(lines) == 1 and "CUDA is not available" in lines[0] and "nothing was measured" in lines[0], lines
    assert not list(tmp_path.iterdir())


def test_gpu_bench_cpu_smoke_writes_every_figure(tmp_path):
    out = tmp_path / "smoke.json"
    assert main(["bench", "gpu", "--device", "cpu", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["device"] == "cpu" and report["smoke"] is True and report["card"] == "cpu"
    assert [row["preset"] for row in report["rows"]] == ["tiny"]
    for row in report["rows"]:
        assert row["sft_main_samples_per_s"] > 0 and row["grpo_rollout_segments_per_s"] > 0
        assert row["grpo_update_segments_per_s"] > 0 and row["grpo_optimizer_steps_per_s"] > 0


def test_gpu_bench_names_the_result_file_after_the_card():
    assert result_path("out", "NVIDIA H100 80GB HBM3") == "out/nvidia-h100-80gb-hbm3.json"


def test_gpu_bench_unknown_preset_is_one_line(capsys):
    assert main(["bench", "gpu", "--device", "cpu", "--presets", "huge"]) == 2
    assert "--presets ['huge'] are not presets" in capsys.readouterr().err
