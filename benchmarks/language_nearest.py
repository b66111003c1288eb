"""Where a model's text features put wording it never trained on: nearest-neighbour class agreement.

For every test episode's instruction in each style (``fixed``, ``open``, ``heldout``), the nearest
instruction (cosine) among the train split's Fixed and Open-train instructions, in two feature
spaces: the model's own text encoder (its ``TextEncoder`` output averaged over the real tokens, what
the world model reads) and, for a ``minilm`` model, the frozen MiniLM outputs before the trained
projection. The scores are the fractions of queries whose neighbour has the query's class (``class``;
about 0.1 is chance on UAVFlow's ten classes) and its class plus side and direction slots (``parse``,
the words a paraphrase must carry over; numbers and objects are the same words in every style and are
left out): 1 means the features sort new wording by meaning. A high MiniLM
score beside a low one for the model says the trained layers, not the pretrained vectors, lose the
meaning of new wording.

    python benchmarks/language_nearest.py --model runs/s0/model.zip --json nearest.json
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from sb3_worldvln.checkpoints import load_model
from sb3_worldvln.envs.core import SimulatorCore
from sb3_worldvln.envs.instructions import InstructionGrammar
from sb3_worldvln.envs.tasks import make_episode, num_episodes
from sb3_worldvln.envs.text import get_tokenizer
from sb3_worldvln.io import atomic_write_text

BANK_STYLES = ("fixed", "open")
QUERY_STYLES = ("fixed", "open", "heldout")


def instructions(suite: str, split: str, n: int, style: str) -> tuple[list[str], dict[str, list[str]]]:
    """The first ``n`` episodes' instruction texts in ``style`` (as the env renders them) and their
    labels: ``class`` (the steps' classes) and ``parse`` (each step's class, side and direction)."""
    grammar = InstructionGrammar(style)
    texts, labels = [], {"class": [], "parse": []}
    for i in range(n):
        episode = make_episode(suite, split, i)
        texts.append(SimulatorCore._instruction_text(grammar, episode))
        labels["class"].append("+".join(class_id for class_id, _ in episode.steps))
        labels["parse"].append("+".join(f"{class_id}/{slots.get('side', '')}/{slots.get('direction', '')}"
                                        for class_id, slots in episode.steps))
    return texts, labels


@torch.no_grad()
def features(policy, texts: list[str], batch: int = 64) -> dict[str, np.ndarray]:
    """(N, D) unit vectors per feature space: ``model`` (the text encoder) and ``minilm`` (if it has one)."""
    config = policy.config
    tokenizer = get_tokenizer(config.tokenizer, config.vocab_size)
    encoder = policy.features_extractor.text_encoder.eval()
    frozen = getattr(encoder.embedding, "encoder", None)
    out: dict[str, list[np.ndarray]] = {"model": []} | ({"minilm": []} if frozen is not None else {})
    for start in range(0, len(texts), batch):
        chunk = texts[start:start + batch]
        ids = torch.as_tensor(np.stack([tokenizer.encode(t, config.instruction_len) for t in chunk]))
        tokens, valid = encoder(ids)
        out["model"].append(_mean(tokens, valid))
        if frozen is not None:
            out["minilm"].append(_mean(frozen(ids), ids != 0))
    return {name: np.concatenate(parts) for name, parts in out.items()}


def _mean(tokens: torch.Tensor, valid: torch.Tensor) -> np.ndarray:
    pooled = (tokens * valid[..., None]).sum(1) / valid.sum(1, keepdim=True).clamp(min=1)
    return torch.nn.functional.normalize(pooled, dim=-1).numpy()


def agreement(queries: np.ndarray, query_labels: list[str], bank: np.ndarray, bank_labels: list[str]) -> float:
    """Fraction of queries whose nearest bank row (cosine; rows are unit vectors) has their label."""
    nearest = (queries @ bank.T).argmax(1)
    return float(np.mean([query_labels[i] == bank_labels[j] for i, j in enumerate(nearest)]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", required=True)
    parser.add_argument("--suite", default="uavflow", choices=("uavflow", "indoor"))
    parser.add_argument("--bank-episodes", type=int, default=1000, help="train episodes per bank style")
    parser.add_argument("--json", required=True)
    args = parser.parse_args()
    policy = load_model(args.model).policy
    bank_texts, bank_labels = [], {"class": [], "parse": []}
    for style in BANK_STYLES:
        texts, labels = instructions(args.suite, "train", args.bank_episodes, style)
        bank_texts += texts
        for key in bank_labels:
            bank_labels[key] += labels[key]
    bank = features(policy, bank_texts)
    n_test = num_episodes(args.suite, "test")
    report = {"model": args.model, "suite": args.suite, "bank": {"split": "train", "styles": BANK_STYLES,
              "episodes_per_style": args.bank_episodes}, "test_episodes": n_test, "agreement": {}}
    for style in QUERY_STYLES:
        texts, labels = instructions(args.suite, "test", n_test, style)
        query = features(policy, texts)
        report["agreement"][style] = {f"{name}_{key}": agreement(query[name], labels[key], bank[name], bank_labels[key])
                                      for name in query for key in labels}
        print(style, {name: round(value, 3) for name, value in report["agreement"][style].items()})
    atomic_write_text(args.json, json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
