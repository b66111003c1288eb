"""Instruction tokenizer: hashed word ids and digit-by-digit numbers, with no fitted vocabulary.

An instruction becomes a fixed-length vector of integer ids, ``(length,) int64``, 0 = padding:

* Text is lowercased, then split into pieces: runs of letters (words), single digits, and single
  punctuation characters. ``"Fly 3.5 m to the red car's left."`` splits into
  ``fly 3 . 5 m to the red car ' s left .``.
* Digits ``0``-``9``, the decimal point (a ``.`` between two digits), ``-``, ``,`` and sentence-end
  punctuation have reserved ids (:data:`RESERVED_IDS`), so a magnitude never seen in training (say
  "17.25 meters") still reads as a sequence of known digit ids.
* Every word is hashed with CRC-32 (stable across processes, platforms and Python versions, unlike
  the salted built-in ``hash``) into ``[NUM_RESERVED, vocab_size)``. Any word, seen in training or
  not, lands on a valid id; the model's embedding table has exactly ``vocab_size`` rows.

Sub-word choice: one hashed id per word, with compounds split at apostrophes and hyphens (``car's``
-> ``car ' s``; ``counter-clockwise`` -> ``counter - clockwise``) and letters split from digits
(``3.5m`` -> ``3 . 5 m``). Hashed prefix/suffix pieces on top of the word id would roughly double the
id count per word, and the longest (Hard, three-step, Open-style) instructions already take up to 36
of the default 48 ids (measured over 2,000 draws); pieces would truncate exactly the instructions that
need every word. The magnitudes, the part of an instruction that must generalise to unseen values, are
digit-level already. Hash collisions are the price of no vocabulary: among the ~130 words of the
built-in grammars, 3 pairs share an id at vocab_size 4096 and none at 16384.
"""

from __future__ import annotations

import re
import zlib

import numpy as np

PAD_ID = 0
"""Padding after the last piece."""
UNK_ID = 1
"""Any character that is neither a letter, a digit nor a known punctuation mark (``@``, ``#`` ...)."""
DIGIT_IDS = tuple(range(2, 12))
"""``DIGIT_IDS[d]`` is the id of digit ``d``."""
DECIMAL_POINT_ID = 12
"""A ``.`` between two digits (``3.5``)."""
DASH_ID = 13
"""``-``: a minus sign or a hyphen."""
COMMA_ID = 14
"""``,``: separates composed steps ("fly forward 2 meters, then turn left")."""
PERIOD_ID = 15
"""Sentence end: ``.`` not between digits, ``!`` and ``?``."""
CLAUSE_ID = 16
"""``;`` and ``:``."""
APOSTROPHE_ID = 17
"""``'`` (possessives: ``car's`` -> ``car ' s``)."""
NUM_RESERVED = 32
"""Ids below this are reserved (18-31 are kept free for future symbols); words hash into the rest."""
MIN_VOCAB_SIZE = 64

RESERVED_IDS: dict[str, int] = {
    "<pad>": PAD_ID,
    "<unk>": UNK_ID,
    **{str(d): DIGIT_IDS[d] for d in range(10)},
    "<decimal>": DECIMAL_POINT_ID,
    "-": DASH_ID,
    ",": COMMA_ID,
    ".": PERIOD_ID,
    ";": CLAUSE_ID,
    "'": APOSTROPHE_ID,
}
"""Name -> id of every reserved piece (``"."`` is the sentence end, ``"<decimal>"`` the decimal point)."""

_PUNCTUATION_IDS = {
    "-": DASH_ID,
    ",": COMMA_ID,
    ".": PERIOD_ID,
    "!": PERIOD_ID,
    "?": PERIOD_ID,
    ";": CLAUSE_ID,
    ":": CLAUSE_ID,
    "'": APOSTROPHE_ID,
    "\u2019": APOSTROPHE_ID,  # typographic apostrophe, common in pasted text
}
# Symbols that stand for a word: "90°" reads like "90 degrees".
_SYMBOL_WORDS = {"\u00b0": "degrees"}

# A number (digits with an optional fractional part), a run of letters, or one other non-space char.
_PIECE_RE = re.compile(r"(\d+(?:\.\d+)?)|([^\W\d_]+)|(\S)")


def split(text: str) -> list[str]:
    """The pieces ``text`` is tokenised into, in order (lowercased; for inspection and tests).

    Decimal points appear as ``"<decimal>"`` so that they differ from sentence-end periods.
    """
    pieces: list[str] = []
    for number, word, other in _PIECE_RE.findall(text.lower()):
        if number:
            pieces.extend("<decimal>" if c == "." else c for c in number)
        elif word:
            pieces.append(word)
        else:
            pieces.append(_SYMBOL_WORDS.get(other, other))
    return pieces


def word_id(word: str, vocab_size: int) -> int:
    """Stable hashed id of a (lowercase) word, in ``[NUM_RESERVED, vocab_size)``."""
    return NUM_RESERVED + zlib.crc32(word.encode("utf-8")) % (vocab_size - NUM_RESERVED)


def piece_id(piece: str, vocab_size: int) -> int:
    """Id of one piece as returned by :func:`split`."""
    if piece == "<decimal>":
        return DECIMAL_POINT_ID
    if len(piece) == 1 and piece.isdecimal():
        return DIGIT_IDS[int(piece)]
    if piece in _PUNCTUATION_IDS:
        return _PUNCTUATION_IDS[piece]
    if piece[0].isalpha():
        return word_id(piece, vocab_size)
    return UNK_ID


def tokenize(text: str, length: int, vocab_size: int) -> np.ndarray:
    """Token ids of ``text``, padded with 0 or truncated to ``length``.

    :param text: the instruction, any case.
    :param length: L, number of ids returned (>= 1).
    :param vocab_size: ids lie in ``[0, vocab_size)``; at least :data:`MIN_VOCAB_SIZE`, so that
        words have room beside the :data:`NUM_RESERVED` reserved ids.
    :return: ``(length,) int64``; the first ``min(length, n_pieces)`` entries are the piece ids,
        the rest :data:`PAD_ID`.
    """
    if not isinstance(length, (int, np.integer)) or length < 1:
        raise ValueError(f"length={length!r} must be an integer >= 1")
    if not isinstance(vocab_size, (int, np.integer)) or vocab_size < MIN_VOCAB_SIZE:
        raise ValueError(
            f"vocab_size={vocab_size!r} is too small; it must be an integer >= {MIN_VOCAB_SIZE} "
            f"({NUM_RESERVED} reserved ids for padding, digits and punctuation, the rest for hashed words)"
        )
    ids = np.zeros(length, dtype=np.int64)
    pieces = split(text)[:length]
    ids[: len(pieces)] = [piece_id(p, vocab_size) for p in pieces]
    return ids
