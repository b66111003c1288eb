"""``sb3-worldvln bench ddp``: world sizes 1 and 2 of the tiny preset on loopback, and the scaling model."""

import json

import pytest

from sb3_worldvln.cli import main
from sb3_worldvln.model.config import PRESETS


@pytest.mark.slow  # 10 to 25 s: spawned ranks import torch and build GRPO (tests/grpo/test_distributed.py covers DDP)
@pytest.mark.timeout(120)
def test_ddp_bench_times_world_sizes_1_and_2_and_models_every_preset(tmp_path, one_thread):
    out = tmp_path / "ddp.json"
    assert main(["bench", "ddp", "--presets", "tiny", "--n-envs", "2", "--group-size", "2", "--n-steps", "1",
                 "--n-epochs", "1", "--updates", "1", "--reps", "1", "--height", "32", "--width", "32",
                 "--workers", "8", "--json", str(out)]) == 0
    setup, *records = json.loads(out.read_text())
    assert setup["setup"]["presets"] == "tiny" and "json" not in setup["setup"] and "benchmark" not in setup["setup"]
    measured = [r for r in records if "world_size" in r]
    assert [(r["preset"], r["world_size"]) for r in measured] == [("tiny", 1), ("tiny", 2)]
    assert all(r["step_ms"] > 0 and r["trained_segments_per_s"] > 0 for r in measured)
    assert measured[0]["allreduce_ms"] == 0.0 and measured[1]["allreduce_ms"] > 0  # one rank reduces nothing
    model = {r["preset"]: r for r in records if "trainable_parameters" in r}
    assert set(model) == set(PRESETS)
    assert 0 < model["tiny"]["efficiency_8"] <= 1 and model["small"]["efficiency_8"] is None
    assert model["tiny"]["allreduce_bytes"] == 4 * model["tiny"]["trainable_parameters"]


def test_ddp_bench_unknown_preset_is_one_line(capsys):
    assert main(["bench", "ddp", "--presets", "tiny,huge"]) == 2
    assert "--presets ['huge'] are not presets" in capsys.readouterr().err


@pytest.mark.slow  # about 10 s: demonstrations, then spawned ranks build stage 1 (tests/test_sft_distributed.py)
@pytest.mark.timeout(180)
def test_ddp_sft_bench_times_world_sizes_1_and_2(tmp_path, one_thread):
    out = tmp_path / "ddp_sft.json"
    assert main(["bench", "ddp-sft", "--presets", "tiny", "--episodes", "4", "--height", "32", "--width", "32",
                 "--batch-size", "4", "--warmup", "1", "--steps", "2", "--reps", "1", "--repeats", "1",
                 "--json", str(out)]) == 0
    setup, *measured = json.loads(out.read_text())
    assert setup["setup"]["presets"] == "tiny" and "json" not in setup["setup"] and setup["setup"]["cores"] >= 1
    assert [(r["preset"], r["world_size"]) for r in measured] == [("tiny", 1), ("tiny", 2)]
    assert all(r["samples_per_s_best"] > 0 and r["step_ms_median"] > 0 for r in measured)
    assert measured[0]["allreduce_ms"] == 0.0 and measured[1]["allreduce_ms"] > 0
    assert measured[1]["allreduce_bytes"] > 0
