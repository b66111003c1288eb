"""``sb3-worldvln bench ray``: a tiny in-process vs one-actor run, and the one-line error without Ray."""

import json
import sys

import pytest

from sb3_worldvln.cli import main

TINY = ["bench", "ray", "--n-envs", "4", "--group-size", "2", "--actors", "1", "--n-steps", "2", "--repeats", "1",
        "--min-time-s", "0", "--height", "16", "--width", "16"]


@pytest.mark.timeout(120)
def test_ray_bench_records_the_in_process_env_and_each_actor_count(tmp_path, one_thread):
    pytest.importorskip("ray")
    out = tmp_path / "ray.json"
    assert main([*TINY, "--json", str(out)]) == 0
    records = json.loads(out.read_text())
    assert [(r["env"], r["actors"]) for r in records] == [("in-process", 0), ("ray", 1)]
    for r in records:
        assert r["n_envs"] == 4 and r["preset"] == "tiny" and r["segment_bytes"] > 0
        assert r["segments_per_s"] >= r["segments_per_s_median"] > 0 and r["env_only_segments_per_s"] > 0


def test_ray_bench_without_ray_names_the_extra(monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # what `import ray` sees where it is not installed
    assert main(TINY) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].endswith("pip install 'sb3-worldvln[ray]'"), err


@pytest.mark.parametrize("actors", ["3", "0", "one"])
def test_ray_bench_actor_count_that_splits_no_groups_is_one_line(actors, capsys):
    assert main([*TINY[:6], "--actors", actors]) == 2
    assert f"--actors {actors}:" in capsys.readouterr().err
