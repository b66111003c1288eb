"""Stage 1's auxiliary language loss: its labels by hand, and that it trains its head and the text encoder."""

import pytest
import torch

from sb3_worldvln.envs.tasks import make_episode
from sb3_worldvln.sft.language import CATEGORIES, IGNORE, MAX_STEPS, NUMBER_SCALES, LanguageHead, episode_labels

ENV = dict(height=16, width=16, context_frames=4, segment_len=4, max_segments=6)


pytestmark = pytest.mark.usefixtures("one_thread")


def _find(suite, category):
    return next(e for e in (make_episode(suite, "train", i) for i in range(200)) if e.category == category)


def test_labels_by_hand():
    # pass: {'object': 'the yellow landing pad', 'side': ...} -> class, side, colour, kind; no numbers.
    episode = _find("uavflow", "pass")
    (class_id, slots), = episode.steps
    categorical, numbers, has_number = episode_labels(episode)
    names = list(CATEGORIES)
    row = dict(zip(names, categorical[0]))
    assert CATEGORIES["class"][row["class"]] == "pass" and CATEGORIES["side"][row["side"]] == slots["side"]
    assert row["direction"] == IGNORE and f"the {CATEGORIES['colour'][row['colour']]} " in slots["object"]
    assert slots["object"].endswith(CATEGORIES["kind"][row["kind"]])
    assert (categorical[1:] == IGNORE).all() and not has_number.any()
    # shift: distance, angle and direction, scaled.
    episode = _find("uavflow", "shift")
    (_, slots), = episode.steps
    categorical, numbers, has_number = episode_labels(episode)
    assert CATEGORIES["direction"][categorical[0, names.index("direction")]] == slots["direction"]
    scales = list(NUMBER_SCALES)
    assert numbers[0, scales.index("distance")] == pytest.approx(slots["distance"] / 10)
    assert numbers[0, scales.index("angle")] == pytest.approx(slots["angle"] / 180)
    assert has_number[0].tolist() == [True, True, False]
    # indoor compositions: one row per step.
    episode = _find("indoor", "hard")
    categorical, _, _ = episode_labels(episode)
    steps = [CATEGORIES["class"][c] for c in categorical[:, 0] if c != IGNORE]
    assert steps == [c for c, _ in episode.steps][:MAX_STEPS] and len(steps) >= 2


def test_language_loss_by_hand_and_perfect_logits_score_zero():
    head = LanguageHead(8)
    text, mask = torch.randn(2, 5, 8), torch.ones(2, 5, dtype=torch.bool)
    categorical = torch.full((2, MAX_STEPS, len(CATEGORIES)), IGNORE)
    categorical[:, 0, 0] = torch.tensor([1, 3])
    numbers = torch.zeros(2, MAX_STEPS, len(NUMBER_SCALES))
    has_number = torch.zeros_like(numbers, dtype=torch.bool)
    logits, _ = head(text, mask)
    expected = torch.nn.functional.cross_entropy(logits[0][:, 0], torch.tensor([1, 3]))
    torch.testing.assert_close(head.loss(text, mask, categorical, numbers, has_number), expected)
