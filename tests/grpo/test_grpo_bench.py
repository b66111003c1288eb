import argparse
import json

import pytest

pytest.importorskip("sb3_worldvln.envs.vec_env")

from sb3_worldvln.grpo import bench  # noqa: E402


@pytest.mark.slow
def test_throughput_bench_writes_grpo_and_ppo_records(tmp_path):
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    args = parser.parse_args(["--n-envs", "4", "--n-steps", "2", "--height", "16", "--width", "16"])
    args.json = str(tmp_path / "grpo.json")
    assert bench.run(args) == 0
    records = json.loads((tmp_path / "grpo.json").read_text())
    assert [r["algo"] for r in records] == ["GRPO", "PPO"]
    assert all(r["segments_per_s"] > 0 and r["optimizer_steps_per_s"] > 0 for r in records)
