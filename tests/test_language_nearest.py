"""benchmarks/language_nearest.py: its labels, texts and nearest-neighbour score (a run takes a minute)."""

import importlib.util
from pathlib import Path

import numpy as np

from sb3_worldvln.envs.aerial_vln import AerialVLNEnv

_PATH = Path(__file__).parents[1] / "benchmarks" / "language_nearest.py"
_spec = importlib.util.spec_from_file_location("language_nearest", _PATH)
language_nearest = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(language_nearest)


def test_agreement_counts_queries_whose_nearest_row_shares_the_label():
    bank = np.array([[1.0, 0.0], [0.0, 1.0], [0.6, 0.8]])
    queries = np.array([[0.8, 0.6], [0.0, 1.0], [0.5, 0.866]])
    # nearest rows: 2 (0.96 > 0.8), 1, 2 -> labels b, c, b against a, c, a
    assert language_nearest.agreement(queries, ["a", "c", "a"], bank, ["a", "c", "b"]) == 1 / 3
    assert language_nearest.agreement(queries, ["b", "c", "b"], bank, ["a", "c", "b"]) == 1.0


def test_instructions_are_the_envs_texts_with_the_episodes_labels():
    env = AerialVLNEnv(height=32, width=32)
    for style in ("fixed", "heldout"):
        texts, labels = language_nearest.instructions("uavflow", "test", 3, style)
        for i, text in enumerate(texts):
            _, info = env.reset(options={"episode_id": i, "split": "test", "instructions": style})
            assert text == info["instruction_text"]
        assert len(labels["class"]) == len(labels["parse"]) == 3
    fixed, fixed_labels = language_nearest.instructions("uavflow", "test", 3, "fixed")
    held, held_labels = language_nearest.instructions("uavflow", "test", 3, "heldout")
    assert fixed != held and fixed_labels == held_labels
    assert all(parse.startswith(cls + "/") for cls, parse in zip(fixed_labels["class"], fixed_labels["parse"]))
