"""The console script: sub-commands are listed, the env benchmark writes its JSON records."""

import json
import subprocess
import sys

from sb3_worldvln.cli import COMMANDS, build_parser


def test_help_lists_every_command():
    out = subprocess.run([sys.executable, "-m", "sb3_worldvln.cli", "--help"], capture_output=True, text=True,
                         check=True, timeout=120).stdout
    for name in COMMANDS:
        assert name in out


def test_bench_env_records(tmp_path, capsys):
    from sb3_worldvln.cli import main

    path = tmp_path / "env.json"
    assert main(["bench", "env", "--n-envs", "2", "--kinds", "batched", "dummy", "--seconds", "0.3",
                 "--resolution", "24", "24", "--json", str(path)]) == 0
    records = json.loads(path.read_text())
    assert {r["vec_env"] for r in records} == {"batched", "dummy"}
    for r in records:
        assert r["n_envs"] == 2 and r["segments_per_s"] > 0 and r["frames_per_s"] == r["segments_per_s"] * 8
    assert "speedup_vs_dummy" in capsys.readouterr().out


def test_unknown_benchmark_is_rejected():
    parser = build_parser()
    try:
        parser.parse_args(["bench", "warp-drive"])
    except SystemExit as e:
        assert e.code == 2
    else:
        raise AssertionError("an unknown benchmark must be rejected")
