"""Benchmark protocol: baselines, summaries, tables, class-balanced subsets."""

import numpy as np
import pytest

from sb3_worldvln import evaluation as ev
from sb3_worldvln.envs.tasks import UAVFLOW_CLASSES, episode_category

SMALL = {"height": 24, "width": 24}


def test_balanced_order_covers_every_class_early_and_every_id_once():
    order = ev.balanced_order("uavflow", "test")
    assert sorted(order) == list(range(273))
    assert {episode_category("uavflow", "test", i) for i in order[:10]} == set(UAVFLOW_CLASSES)


def test_oracle_hover_random_on_a_subset():
    ids = ev.balanced_order("uavflow", "val")[:10]
    oracle = ev.evaluate(ev.OraclePolicy(), "uavflow", "val", episodes=ids, n_envs=4, progress=False, **SMALL)
    hover = ev.evaluate(ev.HoverPolicy(), "uavflow", "val", episodes=ids, n_envs=4, progress=False, **SMALL)
    s_oracle, s_hover = oracle.summary(), hover.summary()
    assert s_oracle["sr"] == 100.0 and s_oracle["ndtw"] == pytest.approx(1.0)
    assert s_hover["sr"] == 0.0 and s_hover["episodes"] == 10
    assert sorted(r["episode_id"] for r in oracle.episodes) == sorted(ids)
    assert set(s_oracle["classes"]) == set(UAVFLOW_CLASSES)
    for stats in s_oracle["classes"].values():
        assert set(stats) >= {"n", "sr", "ne", "ndtw"}
    # NE of hover is the mean start-to-goal distance, which is what the oracle travels in the end.
    assert s_hover["ne"] == pytest.approx(np.mean([r["ne"] for r in hover.episodes]))
    # Records carry the end poses (start frame): hover never leaves the origin, the oracle ends where
    # its reference ends, and NE is the distance between the two ends for hover.
    for r in hover.episodes:
        assert r["final_pose"] == [0.0, 0.0, 0.0, 0.0]
        assert np.linalg.norm(r["reference_end_pose"][:3]) == pytest.approx(r["ne"], abs=0.3)
    for r in oracle.episodes:
        np.testing.assert_allclose(r["final_pose"], r["reference_end_pose"], atol=1e-4)


def test_indoor_summary_uses_difficulties_and_weighted_ndtw():
    result = ev.evaluate(ev.OraclePolicy(), "worldvln/IndoorUAV-v0", "test", episodes=3, n_envs=2,
                         progress=False, **SMALL)
    summary = result.summary()
    assert set(summary["classes"]) == {"easy", "medium", "hard"}
    assert summary["ndtw"] == pytest.approx(1.0)
    table = ev.format_table([summary])
    assert table.splitlines()[0] == "| Policy | Instr. | Easy | Medium | Hard | Avg |"
    assert "| oracle | fixed | 100.0 | 100.0 | 100.0 | 100.0 |" in table


def test_random_policy_is_reproducible_given_its_seed():
    a = ev.evaluate(ev.RandomPolicy(3), "uavflow", "val", episodes=4, n_envs=2, progress=False, **SMALL)
    b = ev.evaluate(ev.RandomPolicy(3), "uavflow", "val", episodes=4, n_envs=2, progress=False, **SMALL)
    assert [r["ne"] for r in a.episodes] == [r["ne"] for r in b.episodes]


@pytest.mark.parametrize("kwargs,match", [
    ({"suite": "mars"}, "suite"), ({"suite": "uavflow", "split": "train"}, "open-ended"),
    ({"suite": "uavflow", "episodes": 0}, "episodes"),
])
def test_bad_arguments_are_named(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ev.evaluate(ev.HoverPolicy(), progress=False, **kwargs)


def test_batched_refills_score_each_episode_as_one_env_alone_does():
    """Episodes that finish at different segments are refilled one sub-env at a time: each record is
    that of the same episode flown alone in an ``AerialVLNEnv``."""
    from sb3_worldvln.envs.aerial_vln import AerialVLNEnv

    ids = ev.balanced_order("uavflow", "val")[:5]
    batched = ev.evaluate(ev.OraclePolicy(), "uavflow", "val", episodes=ids, n_envs=2, progress=False, **SMALL)
    assert len({r["length"] for r in batched.episodes}) > 1, "the episodes must end at different segments"
    env = AerialVLNEnv("uavflow", split="val", **SMALL)
    for record in batched.episodes:
        _, info = env.reset(options={"episode_id": record["episode_id"]})
        length, done = 0, False
        while not done:
            _, _, terminated, truncated, info = env.step(info["expert_action"])
            length, done = length + 1, terminated or truncated
        assert (record["length"], record["instruction"]) == (length, info["instruction_text"])
        assert record["final_pose"] == info["trajectory"][-1].tolist() and record["ndtw"] == info["metrics"]["ndtw"]
