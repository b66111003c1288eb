import importlib.util
import json

import pytest

from sb3_worldvln.cli import main
from sb3_worldvln.envs.text import MINILM_PACKAGE


def test_policy_bench_records_each_preset_and_batch_with_its_overrides(tmp_path, one_thread):
    out = tmp_path / "policy.json"
    args = ["bench", "policy", "--presets", "tiny", "--batches", "1", "2", "--resolution", "32", "32",
            "--min-time", "0.05", "--json", str(out)]
    assert main([*args, "--model", "frame_stem_downsample=16"]) == 0
    records = json.loads(out.read_text())
    assert [(r["preset"], r["batch"]) for r in records] == [("tiny", 1), ("tiny", 2)]
    for r in records:
        assert r["model_overrides"] == {"frame_stem_downsample": 16}
        assert r["ms_per_segment"] > 0 and r["segments_per_s"] == pytest.approx(1000 / r["ms_per_segment"])
    plain = tmp_path / "plain.json"
    assert main([*args[:-1], str(plain), "--batches", "1"]) == 0
    record = json.loads(plain.read_text())[0]
    assert record["model_overrides"] == {} and record["params"] < records[0]["params"]  # the stem's weights


def test_policy_bench_records_the_text_encoders_share_per_tokenizer(tmp_path, one_thread):
    out = tmp_path / "glove.json"
    assert main(["bench", "policy", "--presets", "tiny", "--batches", "1", "--resolution", "32", "32",
                 "--min-time", "0.05", "--tokenizer", "glove", "--json", str(out)]) == 0
    (record,) = json.loads(out.read_text())
    assert record["tokenizer"] == "glove-v1"
    assert 0 < record["ms_text_per_call"] < record["ms_per_call"]


@pytest.mark.skipif(importlib.util.find_spec(MINILM_PACKAGE) is None, reason="the minilm extra is not installed")
def test_policy_bench_times_minilm_per_distinct_instruction(tmp_path, one_thread):
    out = tmp_path / "minilm.json"
    assert main(["bench", "policy", "--presets", "tiny", "--batches", "1", "--resolution", "32", "32",
                 "--min-time", "0.05", "--tokenizer", "minilm", "--json", str(out)]) == 0
    (record,) = json.loads(out.read_text())
    assert record["tokenizer"] == "minilm-v1" and record["ms_text_per_call"] > 0


def test_policy_bench_rejects_a_bad_override_by_name(capsys):
    with pytest.raises(SystemExit):
        main(["bench", "policy", "--model", "frame_stem=16"])
    assert "'frame_stem' is not a WorldVLNConfig field" in capsys.readouterr().err


def test_policy_bench_measures_beside_competing_processes(tmp_path, one_thread):
    out = tmp_path / "compete.json"
    assert main(["bench", "policy", "--presets", "tiny", "--batches", "1", "--resolution", "32", "32",
                 "--min-time", "0.05", "--threads", "1", "2", "--compete", "1", "--json", str(out)]) == 0
    records = json.loads(out.read_text())
    assert [r["threads"] for r in records] == [1, 2]
    for r in records:
        assert r["competing_processes"] == 1 and r["ms_per_segment_competing"] > 0 and r["ms_per_segment"] > 0
