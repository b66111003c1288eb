import json
from dataclasses import asdict

import pytest

pytest.importorskip("highway_env")

from sb3_worldvln.bench import highway  # noqa: E402

PARKING = "worldvln/ParkingInstruct-v0"
TINY = dict(timesteps=8, n_envs=4, group_size=4, n_steps=2, batch_size=4, n_epochs=1, eval_episodes=2,
            height=16, width=16)


@pytest.mark.parametrize("algo", ["grpo", "ppo", "expert"])
def test_run_one_record(algo, one_thread):
    config = highway.HighwayBenchConfig(**TINY)
    record = highway.run_one(PARKING, algo, 0, config)
    assert {"task", "algo", "seed", "timesteps", "sr", "classes", "class_counts", "wall_s", "config"} <= set(record)
    assert (record["task"], record["algo"], record["seed"]) == (PARKING, algo, 0)
    assert record["timesteps"] >= (8 if algo != "expert" else 0)
    assert 0.0 <= record["sr"] <= 100.0
    assert all(0.0 <= v <= 100.0 for v in record["classes"].values())
    assert sum(record["class_counts"].values()) == 2
    assert set(record["classes"]) <= {"park_top", "park_bottom"}
    assert record["wall_s"] >= record["train_s"] >= 0.0
    assert record["config"] == asdict(config)
    json.dumps(record)  # must be JSON-serialisable as written


def test_eval_episodes_are_fixed():
    """Every run is scored on the same test episodes: two random-action runs with one seed agree."""
    config = highway.HighwayBenchConfig(**TINY)
    a = highway.run_one(PARKING, "random", 3, config)
    b = highway.run_one(PARKING, "random", 3, config)
    assert a["class_counts"] == b["class_counts"]
    assert a["segments"] == b["segments"]


def _record(task, algo, seed, sr, classes):
    return {"task": task, "algo": algo, "seed": seed, "timesteps": 100 + seed, "sr": sr, "classes": classes,
            "class_counts": {c: 2 for c in classes}, "wall_s": 10.0 * (seed + 1)}


def test_aggregate_mean_std_per_task_and_algo():
    records = [
        _record("A", "grpo", 0, 50.0, {"exit": 100.0, "lane_left": 0.0}),
        _record("A", "grpo", 1, 100.0, {"exit": 100.0, "lane_left": 100.0}),
        _record("A", "ppo", 0, 0.0, {"exit": 0.0, "lane_left": 0.0}),
        _record("B", "grpo", 0, 25.0, {"park_top": 50.0}),
    ]
    rows = highway.aggregate(records)
    assert [(r["task"], r["algo"], r["seeds"]) for r in rows] == [("A", "grpo", 2), ("A", "ppo", 1), ("B", "grpo", 1)]
    grpo = rows[0]
    assert grpo["sr_mean"] == pytest.approx(75.0)
    assert grpo["sr_std"] == pytest.approx(25.0)  # population std of (50, 100)
    # Display order follows the env's class list, not the records' order.
    assert list(grpo["classes"]) == ["lane_left", "exit"]
    assert grpo["classes"]["lane_left"] == pytest.approx((50.0, 50.0))
    assert grpo["classes"]["exit"] == pytest.approx((100.0, 0.0))
    assert grpo["timesteps"] == pytest.approx(100.5)
    assert grpo["wall_s"] == pytest.approx(15.0)
    assert rows[1]["sr_std"] == 0.0
    table = highway.markdown_table(rows)
    assert "| grpo | 2 | 100 | 75.0 ± 25.0 | 50.0 ± 50.0 | 100.0 ± 0.0 | 15 |" in table
    assert "**B**" in table


def test_load_or_run_reuses_matching_record_only(tmp_path, monkeypatch):
    config = highway.HighwayBenchConfig(**TINY)
    calls = []

    def fake_run_one(task, algo, seed, cfg):
        calls.append((task, algo, seed))
        return {**_record(task, algo, seed, 40.0, {"park_top": 40.0}), "config": asdict(cfg)}

    monkeypatch.setattr(highway, "run_one", fake_run_one)
    first = highway.load_or_run(str(tmp_path), PARKING, "ppo", 1, config)
    again = highway.load_or_run(str(tmp_path), PARKING, "ppo", 1, config)
    assert calls == [(PARKING, "ppo", 1)]
    assert again == first
    changed = highway.HighwayBenchConfig(**{**TINY, "timesteps": 16})
    highway.load_or_run(str(tmp_path), PARKING, "ppo", 1, changed)
    assert len(calls) == 2
    assert (tmp_path / "parkinginstruct_ppo_s1.json").exists()


@pytest.mark.parametrize("bad", [dict(n_envs=6), dict(group_size=1), dict(timesteps=0), dict(learning_rate=0.0),
                                 dict(preset="huge"), dict(height=8)])
def test_config_rejects_bad_values(bad):
    with pytest.raises(ValueError, match=next(iter(bad))):
        highway.HighwayBenchConfig(**bad)
