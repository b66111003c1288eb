"""Which words of a user's instructions a policy does not know, so commands can say so up front.

A word is unknown to a policy when its text encoder holds no meaningful vector for it: with the
``glove`` tokenizer, a word outside the GloVe vocabulary (it reads as the unknown id); with ``minilm``,
a word its word pieces cannot spell (rare: they spell any Latin-alphabet word); with learned
embeddings (the ``hashed`` tokenizer), a word whose id stage 1 and RL never showed the encoder (its
vector is its random initialisation). Success rates on such wording measure guessing, not language.
"""

from __future__ import annotations

import os
import string
import sys
from collections.abc import Iterable

import torch

from sb3_worldvln.envs.instructions import load_user_templates
from sb3_worldvln.envs.text import get_tokenizer, split
from sb3_worldvln.policy import WorldVLNPolicy


def unknown_words(policy: WorldVLNPolicy, texts: Iterable[str]) -> list[str]:
    """Words of ``texts`` (in first-seen order, without repeats) that ``policy`` does not know."""
    words = list(dict.fromkeys(piece for text in texts for piece in split(text) if piece[0].isalpha()))
    if not words:
        return []
    tokenizer = get_tokenizer(policy.config.tokenizer, policy.config.vocab_size)
    encoder = policy.features_extractor.text_encoder
    ids = torch.as_tensor(tokenizer.word_ids(words), device=encoder.trained_ids.device)
    known = encoder.known_ids(ids).tolist()
    return [word for word, is_known in zip(words, known) if not is_known]


def template_texts(path: str | os.PathLike) -> list[str]:
    """The literal text of every template in a user instruction file, fields (``{object}``) left out."""
    return ["".join(literal for literal, *_ in string.Formatter().parse(template))
            for templates in load_user_templates(path).values() for template in templates]


def warn_unknown_words(model, texts: Iterable[str], source: str) -> list[str]:
    """Print one warning line to stderr naming the words of ``texts`` that ``model`` (an SB3 model or
    a policy) does not know; nothing for a model that is not a WorldVLN policy (PPO's MLP, baselines).

    :param source: what the texts are, for the message (``"--instruction"``, a file name).
    :return: the unknown words.
    """
    policy = getattr(model, "policy", model)
    if not isinstance(policy, WorldVLNPolicy):
        return []
    unknown = unknown_words(policy, texts)
    if unknown:
        print(f"warning: the model does not know these words of {source}: {', '.join(unknown)} "
              f"(tokenizer {policy.config.tokenizer}); it reads them as meaningless ids", file=sys.stderr)
    return unknown
