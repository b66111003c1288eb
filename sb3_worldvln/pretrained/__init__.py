"""Pretrained policies shipped inside the package: loadable by name, with no training.

::

    from stable_baselines3 import PPO
    from sb3_worldvln import pretrained

    pretrained.names()                               # ['uavflow-small', ...]
    pretrained.info("uavflow-small")["scores"]       # the success rates recorded with it
    model = PPO.load(pretrained.path("uavflow-small"))  # a stage-1 model; GRPO.load for a GRPO one

On the command line ``pretrained:NAME`` stands for the zip wherever a model zip is given
(``eval --model``, ``fly --model``, ``imagine --model``, ``train --init``, ``sft --tokenizer-from``):
the commands pass what the user typed through :func:`resolve`.

The registry is ``models.json`` beside this file: per name its zip (in this folder), the suite, preset,
tokenizer, the command that trained it, the zip's SHA-256 and size, and the scores measured on it when
it was released (``tools/release_pretrained.py`` writes the entry). Every lookup checks the zip's digest,
so a truncated or replaced file is a one-line error, never a silently different policy. Nothing here
imports torch or Stable-Baselines3.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any

from sb3_worldvln.errors import UsageError
from sb3_worldvln.io import atomic_write_text

FOLDER = Path(__file__).resolve().parent
"""Where the registry and its zips live; tests point it at a temporary folder."""
REGISTRY = "models.json"
FORMAT = 1
PREFIX = "pretrained:"
MAX_BYTES = 10_000_000
"""Largest zip the package ships (10 MB): the wheel carries every registered model."""
SLICE_SPLIT = "test"
SLICE_EPISODES = 60
"""The recorded slice: the first 60 episodes of the test split in ``eval``'s class-balanced order,
deterministic actions (``sb3-worldvln eval --split test --episodes 60``)."""
NAME_PATTERN = re.compile(r"[a-z0-9][a-z0-9-]*")
"""Names are file stems and table labels: no dots (``eval`` labels a model by its file name's stem)."""


def _folder(folder: str | os.PathLike | None) -> Path:
    return FOLDER if folder is None else Path(folder)


def registry(folder: str | os.PathLike | None = None) -> dict[str, dict[str, Any]]:
    """Name -> entry of every registered model (empty when ``models.json`` is absent or lists none).

    :raises UsageError: (one line) for a ``models.json`` that is not the registry's format.
    """
    file = _folder(folder) / REGISTRY
    if not file.exists():
        return {}
    try:
        data = json.loads(file.read_text())
    except json.JSONDecodeError as err:
        raise UsageError(f"{file} is not valid JSON ({err}); reinstall sb3-worldvln") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT or not isinstance(data.get("models"), dict):
        raise UsageError(f"{file} is not a format-{FORMAT} registry of pretrained models; reinstall sb3-worldvln")
    return data["models"]


def names(folder: str | os.PathLike | None = None) -> list[str]:
    """The registered model names, sorted."""
    return sorted(registry(folder))


def info(name: str, folder: str | os.PathLike | None = None) -> dict[str, Any]:
    """A copy of ``name``'s registry entry: ``file``, ``suite``, ``algo``, ``preset``, ``tokenizer``,
    ``extras`` (of sb3-worldvln, needed to load it: ``minilm`` for the MiniLM tokenizer), ``height``/``width``
    (pixels), ``trained_with`` (the command line), ``sha256``, ``size`` (bytes),
    ``released`` (UTC date), ``torch`` (the version that measured the scores), ``training`` (from the run's
    ``history.json`` where sft wrote one beside the zip: demonstrations, each phase's steps and seconds) and
    ``scores`` (``slice`` and, when recorded, ``test``: ``split``, ``episodes``, ``rows``: style -> ``sr``,
    ``sr_1m``, ``ne``, ``ndtw`` and ``classes``, the SR per class).

    :raises UsageError: (a ValueError) naming the valid names, for a name that is not registered.
    """
    models = registry(folder)
    if name not in models:
        valid = ", ".join(sorted(models)) or "none are registered in this version"
        raise UsageError(f"no pretrained model {name!r}; valid: {valid}")
    return json.loads(json.dumps(models[name]))


def path(name: str, folder: str | os.PathLike | None = None) -> str:
    """The zip of ``name`` inside the installed package, for ``PPO.load`` / ``GRPO.load`` (the entry's
    ``algo``) or :func:`sb3_worldvln.checkpoints.load_model`.

    :raises UsageError: (one line) for an unknown name, a missing zip, or one whose SHA-256 is not the
        registered one.
    """
    entry = info(name, folder)
    file = _folder(folder) / entry["file"]
    if not file.is_file():
        raise UsageError(f"pretrained model {name!r}: its file {file} is missing; reinstall sb3-worldvln")
    if sha256_of(file) != entry["sha256"]:
        raise UsageError(f"pretrained model {name!r}: {file} is not the released file (SHA-256 differs); "
                         "reinstall sb3-worldvln")
    return str(file)


def resolve(spec: str, flag: str = "--model", folder: str | os.PathLike | None = None) -> str:
    """What a command should open for a model argument: the zip of ``pretrained:NAME``, else ``spec``
    unchanged (a path, or a baseline name the command handles itself).

    :param flag: the option the user gave ``spec`` to, for the message.
    :raises UsageError: (one line, ``flag`` and ``spec`` in it) for a name :func:`path` refuses.
    """
    if not spec.startswith(PREFIX):
        return spec
    try:
        return path(spec[len(PREFIX):], folder)
    except UsageError as err:
        raise UsageError(f"{flag} {spec!r}: {err}") from None


def sha256_of(file: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(file, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def check_name(name: str) -> None:
    """:raises UsageError: for a name that is not lowercase letters, digits and dashes."""
    if not NAME_PATTERN.fullmatch(name):
        raise UsageError(f"pretrained model name {name!r} must be lowercase letters, digits and '-' "
                         "(e.g. uavflow-small)")


def register(name: str, entry: dict[str, Any], folder: str | os.PathLike | None = None) -> None:
    """Write (or replace) ``name``'s entry in the registry atomically; the other entries are kept.
    The zip ``entry["file"]`` must already be in the folder (the release tool writes it first)."""
    check_name(name)
    models = {**registry(folder), name: entry}
    text = json.dumps({"format": FORMAT, "models": dict(sorted(models.items()))}, indent=2) + "\n"
    atomic_write_text(_folder(folder) / REGISTRY, text)


def slice_eval_argv(model: str, suite: str, styles: list[str], episodes: int = SLICE_EPISODES) -> list[str]:
    """The ``sb3-worldvln eval`` arguments that measure ``model`` (a zip or ``pretrained:NAME``) on the
    recorded slice: the test split's first ``episodes`` episodes, deterministic, one row per style."""
    return ["eval", "--model", model, "--suite", suite, "--split", SLICE_SPLIT, "--episodes", str(episodes),
            "--instructions", ",".join(styles)]


def format_table(folder: str | os.PathLike | None = None) -> str:
    """Markdown table of every registered model and its recorded SR (%) per instruction style, on the
    slice and, where recorded, on the whole test split (``python -m sb3_worldvln.pretrained`` prints it)."""
    styles = ("fixed", "open", "heldout")
    lines = ["| Model | Suite | Preset | Tokenizer | Size (MB) | Measured on | " + " | ".join(styles) + " |",
             "|---|---|---|---|---|---|" + "---|" * len(styles)]
    for name, entry in sorted(registry(folder).items()):
        for scores in (entry["scores"][key] for key in ("slice", "test") if key in entry["scores"]):
            cells = [f"{scores['rows'][s]['sr']:.1f}" if s in scores["rows"] else "-" for s in styles]
            lines.append(f"| {name} | {entry['suite']} | {entry['preset']} | {entry['tokenizer']} | "
                         f"{entry['size'] / 1e6:.1f} | {scores['split']}, {scores['episodes']} episodes | "
                         + " | ".join(cells) + " |")
    return "\n".join(lines)
