import argparse
import json

import pytest

pytest.importorskip("sb3_worldvln.envs.vec_env")

from sb3_worldvln.bench import grpo as bench  # noqa: E402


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


def test_ablation_records_every_mode_and_kl(tmp_path):
    out = tmp_path / "ablation.json"
    argv = ["bench", "grpo", "--what", "ablation", "--policy", "sb3_worldvln.policy.WorldVLNPolicy",
            "--preset", "tiny", "--n-envs", "4", "--n-steps", "2", "--timesteps", "8", "--modes", "segment,loo",
            "--kl", "0,0.04", "--eval-episodes", "2", "--height", "32", "--width", "32", "--json", str(out)]
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    args = parser.parse_args(argv[2:-2])
    args.json = str(out)
    assert bench.run(args) == 0
    records = json.loads(out.read_text())
    assert [(r["mode"], r["kl_coef"]) for r in records] == [("segment", 0.0), ("segment", 0.04), ("loo", 0.0),
                                                             ("loo", 0.04)]
    # Every run starts from the same policy, so the "before" scores are one measurement.
    assert len({(r["sr_before"], r["ne_before"]) for r in records}) == 1
    assert all(0 <= r["sr_after"] <= 100 and r["train_s"] > 0 for r in records)
