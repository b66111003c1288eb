"""Stage 1's auxiliary language loss: read each instruction step's class and slots off the
instruction encoding.

The simulator knows what every instruction says (an episode's ``steps``: class id and slot values),
so stage 1 can ask the text encoder for it directly: a small head on the encoder's pooled output
predicts, for each of up to :data:`MAX_STEPS` steps, the class, the side, the direction, the named
object's colour and kind (categorical) and the distance, angle and radius (regressed, scaled). The
action loss alone lets the text encoder keep whatever template cue predicts the action; this loss
asks for the content, which is what carries over to wording it never saw (a text -> class-and-slots
probe over the encoder's token vectors transferred to phrasings written outside the grammar).
Privileged, stage 1 only: no policy input holds the labels, and the head is not part of the model.
"""

from __future__ import annotations

import re

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from sb3_worldvln.envs.instructions import CLASS_SLOTS, DIRECTIONS, SIDES
from sb3_worldvln.envs.procgen import INDOOR_KINDS, OUTDOOR_KINDS
from sb3_worldvln.envs.scene import COLOURS
from sb3_worldvln.envs.tasks import Episode, make_episode

MAX_STEPS = 3
"""Steps per instruction the head reads (IndoorUAV composes 1-3; UAV-Flow instructions have one)."""
CATEGORIES: dict[str, tuple[str, ...]] = {
    "class": tuple(CLASS_SLOTS),
    "side": SIDES,
    "direction": tuple(dict.fromkeys(d for values in DIRECTIONS.values() for d in values)),
    "colour": tuple(COLOURS),
    "kind": OUTDOOR_KINDS + INDOOR_KINDS,
}
"""Categorical slot -> its values; a step without the slot is ignored for it (label -1)."""
NUMBER_SCALES: dict[str, float] = {"distance": 10.0, "angle": 180.0, "radius": 10.0}
"""Regressed slot -> the divisor that brings its values near [0, 2] (metres, degrees, metres)."""
IGNORE = -1


def _object_labels(phrase: str) -> tuple[int, int]:
    """(colour, kind) indices named by an object phrase such as ``"the yellow landing pad"``."""
    words = re.findall(r"[a-z]+", phrase.lower())
    colour = next((CATEGORIES["colour"].index(w) for w in words if w in COLOURS), IGNORE)
    kinds = [i for i, kind in enumerate(CATEGORIES["kind"]) if re.search(rf"\b{kind}\b", phrase.lower())]
    kind = max(kinds, key=lambda i: len(CATEGORIES["kind"][i])) if kinds else IGNORE  # "landing pad" over "pad"
    return colour, kind


def episode_labels(episode: Episode) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What an episode's instruction says, as targets.

    :return: ``categorical`` (MAX_STEPS, len(CATEGORIES)) int64 value indices (-1: absent),
        ``numbers`` (MAX_STEPS, len(NUMBER_SCALES)) float32 scaled values and ``has_number``
        (MAX_STEPS, len(NUMBER_SCALES)) bool.
    """
    categorical = np.full((MAX_STEPS, len(CATEGORIES)), IGNORE, np.int64)
    numbers = np.zeros((MAX_STEPS, len(NUMBER_SCALES)), np.float32)
    has_number = np.zeros((MAX_STEPS, len(NUMBER_SCALES)), bool)
    for s, (class_id, slots) in enumerate(episode.steps[:MAX_STEPS]):
        row = {"class": CATEGORIES["class"].index(class_id)}
        for name in ("side", "direction"):
            if name in slots:
                row[name] = CATEGORIES[name].index(slots[name])
        if "object" in slots:
            row["colour"], row["kind"] = _object_labels(slots["object"])
        for c, name in enumerate(CATEGORIES):
            categorical[s, c] = row.get(name, IGNORE)
        for n, (name, scale) in enumerate(NUMBER_SCALES.items()):
            if name in slots:
                numbers[s, n], has_number[s, n] = float(slots[name]) / scale, True
    return categorical, numbers, has_number


class LanguageHead(nn.Module):
    """Class and slots of every step from the pooled instruction encoding.

    :param width: the text encoder's width.
    """

    def __init__(self, width: int) -> None:
        super().__init__()
        self.sizes = [len(values) for values in CATEGORIES.values()]
        out = MAX_STEPS * (sum(self.sizes) + len(NUMBER_SCALES))
        self.net = nn.Sequential(nn.LayerNorm(width), nn.Linear(width, 2 * width), nn.GELU(), nn.Linear(2 * width, out))

    def forward(self, text: torch.Tensor, mask: torch.Tensor) -> tuple[list[torch.Tensor], torch.Tensor]:
        """:param text: (B, L, width) encoder output (zero at padding). :param mask: (B, L) bool.
        :return: per categorical slot (B, MAX_STEPS, n_values) logits, and (B, MAX_STEPS, n_numbers)."""
        pooled = text.sum(1) / mask.sum(1, keepdim=True).clamp(min=1)
        out = self.net(pooled).view(len(text), MAX_STEPS, -1)
        *logits, numbers = out.split([*self.sizes, len(NUMBER_SCALES)], dim=-1)
        return logits, numbers

    def loss(self, text: torch.Tensor, mask: torch.Tensor, categorical: torch.Tensor, numbers: torch.Tensor,
             has_number: torch.Tensor) -> torch.Tensor:
        """Mean cross-entropy over the present categorical slots plus smooth L1 over the present numbers.

        :param categorical: (B, MAX_STEPS, len(CATEGORIES)) int64, -1 where absent.
        :param numbers, has_number: (B, MAX_STEPS, len(NUMBER_SCALES)) scaled targets and presence.
        """
        logits, predicted = self(text, mask)
        terms = [F.cross_entropy(lg.flatten(0, 1), categorical[..., c].flatten(), ignore_index=IGNORE, reduction="sum")
                 for c, lg in enumerate(logits)]
        n_categorical = (categorical != IGNORE).sum().clamp(min=1)
        number_loss = F.smooth_l1_loss(predicted[has_number], numbers[has_number]) if has_number.any() else 0.0
        return sum(terms) / n_categorical + number_loss


def demo_language_labels(suite: str, split: str, episode_ids: np.ndarray, device: torch.device | str = "cpu"
                         ) -> tuple[torch.Tensor, ...]:
    """:func:`episode_labels` of every demonstration episode, rebuilt from the episode ids (the
    demonstrations store nothing new), stacked: (E, MAX_STEPS, ...) tensors on ``device``."""
    rows = [episode_labels(make_episode(suite, split, int(i))) for i in episode_ids]
    return tuple(torch.as_tensor(np.stack(column), device=device) for column in zip(*rows))
