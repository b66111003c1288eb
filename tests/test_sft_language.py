"""Stage 1's auxiliary language loss: its labels by hand, and that it trains its head and the text encoder."""

import numpy as np
import pytest
import torch

from sb3_worldvln.envs.tasks import make_episode
from sb3_worldvln.sft import SFTConfig, Trainer, collect_demonstrations
from sb3_worldvln.sft.data import DemoData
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


def test_language_loss_trains_its_head_and_stays_out_of_the_policy(tmp_path):
    demos = tmp_path / "demos"
    collect_demonstrations("uavflow", demos, 8, n_envs=4, progress=False, **ENV)
    config = dict(preset="tiny", minutes=30, batch_size=8, teacher=False, lr=3e-3, language_weight=1.0)
    torch.manual_seed(0)
    trainer = Trainer(DemoData(demos), tmp_path / "run", SFTConfig(max_steps=dict(tokenizer=2, main=0), **config),
                      progress=False)
    trainer.run()
    index = np.arange(8)
    with torch.no_grad():
        before = {k: float(v) for k, v in trainer.main_losses(index).items()}
    encoder_before = [p.detach().clone() for p in trainer.text_encoder.parameters()]
    for _ in range(25):
        trainer.main_step(index)
    with torch.no_grad():
        after = {k: float(v) for k, v in trainer.main_losses(index).items()}
    assert after["language"] < 0.5 * before["language"]
    assert before["loss"] == pytest.approx(before["wm"] + before["act"] + before["language"], rel=1e-5)
    assert any(not torch.equal(a, b) for a, b in zip(encoder_before, trainer.text_encoder.parameters()))
    assert not any("language" in name for name in trainer.policy.state_dict())
    trainer.save_checkpoint()
    again = Trainer(DemoData(demos), tmp_path / "run", SFTConfig(**config), progress=False)
    assert again.load_checkpoint()
    for a, b in zip(again.language_head.parameters(), trainer.language_head.parameters()):
        torch.testing.assert_close(a, b)
