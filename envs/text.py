"""Instruction tokenizers: text -> fixed-length integer ids, numbers digit by digit.

Three named, versioned tokenizers (:func:`get_tokenizer`); the name travels in the observation space
(:class:`~sb3_worldvln.envs.spaces.InstructionIds`) and so in every model zip, and a policy refuses
an env whose tokenizer it was not built for:

* ``"hashed"`` (``hashed-v1``, the default): every word hashed into ``vocab_size`` ids, no fitted
  vocabulary. Any word gets an id, but a word the model never trained on is an arbitrary one.
* ``"glove"`` (``glove-v1``): a fixed vocabulary of 50,018 English words, the rows of the GloVe
  6B 50-d table that ships with the model (``sb3_worldvln.model.text``), so a synonym the model never
  saw in training still lands near its word. Words outside it become :data:`UNK_ID` and are reported
  by :meth:`InstructionTokenizer.unknown_words`. Built by ``tools/build_glove_table.py``.
* ``"minilm"`` (``minilm-v1``, extra ``minilm``): BERT uncased WordPiece over all-MiniLM-L6-v2's
  vocabulary, digits one by one, for the model's frozen MiniLM encoder (:class:`WordPieceTokenizer`).

``hashed`` and ``glove`` share the pieces and the reserved ids below. An instruction becomes
``(length,) int64``, 0 = padding:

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

import functools
import re
import unicodedata
import zlib
from pathlib import Path

import numpy as np

from sb3_worldvln.data_files import MINILM_PACKAGE, minilm_dir, read_pinned  # noqa: F401  (re-exported)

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


def tokenize(text: str, length: int, vocab_size: int, tokenizer: str = "hashed-v1") -> np.ndarray:
    """Token ids of ``text``, padded with 0 or truncated to ``length``.

    :param text: the instruction, any case.
    :param length: L, number of ids returned (>= 1).
    :param vocab_size: ids of the hashed tokenizer lie in ``[0, vocab_size)``; at least
        :data:`MIN_VOCAB_SIZE`, so that words have room beside the :data:`NUM_RESERVED` reserved ids.
        A vocabulary tokenizer ignores it.
    :param tokenizer: the tokenizer's name (:func:`get_tokenizer`).
    :return: ``(length,) int64``; the first ``min(length, n_pieces)`` entries are the piece ids,
        the rest :data:`PAD_ID`.
    """
    return get_tokenizer(tokenizer, vocab_size).encode(text, length)


HASHED = "hashed-v1"
GLOVE = "glove-v1"
MINILM = "minilm-v1"
TOKENIZER_ALIASES = {"hashed": HASHED, "glove": GLOVE, "minilm": MINILM}
"""Short names accepted wherever a tokenizer is chosen -> the versioned name recorded in spaces."""
GLOVE_VOCABULARY_PATH = Path(__file__).parent / "data" / "glove_vocabulary.txt"
GLOVE_VOCABULARY_SHA256 = "83a7d382185cbd2085f74ec5beae632ff862539c27f4b0f0f872a2db8abba4f1"
"""Digest of the ``glove-v1`` word list; the model's table pins the same list."""


class InstructionTokenizer:
    """Turns instructions into ids of one fixed scheme; :func:`get_tokenizer` makes one.

    :ivar name: versioned name (``"hashed-v1"``, ``"glove-v1"``), recorded in the observation space.
    :ivar vocab_size: ids lie in ``[0, vocab_size)``.
    """

    name: str
    vocab_size: int

    def word_ids(self, words: list[str]) -> list[int]:
        """Ids of lowercase words (runs of letters)."""
        raise NotImplementedError

    def encode(self, text: str, length: int) -> np.ndarray:
        """``(length,) int64`` ids of ``text``, padded with :data:`PAD_ID` or truncated."""
        if not isinstance(length, (int, np.integer)) or length < 1:
            raise ValueError(f"length={length!r} must be an integer >= 1")
        pieces = split(text)[:length]
        ids = np.zeros(length, dtype=np.int64)
        words = [p for p in pieces if p[0].isalpha()]
        word_ids = iter(self.word_ids(words))
        ids[: len(pieces)] = [next(word_ids) if p[0].isalpha() else piece_id(p, self.vocab_size) for p in pieces]
        return ids

    def unknown_words(self, text: str) -> list[str]:
        """Words of ``text`` this tokenizer has no id of its own for, in order, without repeats."""
        return []

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.name!r}, vocab_size={self.vocab_size})"


class HashedTokenizer(InstructionTokenizer):
    """``hashed-v1``: CRC-32 word ids in ``[NUM_RESERVED, vocab_size)``; never an unknown word."""

    name = HASHED

    def __init__(self, vocab_size: int = 4096) -> None:
        if not isinstance(vocab_size, (int, np.integer)) or vocab_size < MIN_VOCAB_SIZE:
            raise ValueError(
                f"vocab_size={vocab_size!r} is too small; it must be an integer >= {MIN_VOCAB_SIZE} "
                f"({NUM_RESERVED} reserved ids for padding, digits and punctuation, the rest for hashed words)"
            )
        self.vocab_size = int(vocab_size)

    def word_ids(self, words: list[str]) -> list[int]:
        return [word_id(w, self.vocab_size) for w in words]


class VocabularyTokenizer(InstructionTokenizer):
    """A fixed word list: word ``i`` of the list has id ``NUM_RESERVED + i``, others :data:`UNK_ID`.

    :param name: versioned name of the list.
    :param words: the vocabulary, lowercase, no repeats.
    """

    def __init__(self, name: str, words: list[str]) -> None:
        self.name = name
        self.ids = {w: NUM_RESERVED + i for i, w in enumerate(words)}
        if len(self.ids) != len(words):
            raise ValueError(f"vocabulary {name!r} repeats words")
        self.vocab_size = NUM_RESERVED + len(words)

    def word_ids(self, words: list[str]) -> list[int]:
        return [self.ids.get(w, UNK_ID) for w in words]

    def unknown_words(self, text: str) -> list[str]:
        pieces = [p for p in split(text) if p[0].isalpha() and p not in self.ids]
        return list(dict.fromkeys(pieces))


@functools.cache
def _glove_tokenizer() -> VocabularyTokenizer:
    data = read_pinned(GLOVE_VOCABULARY_PATH, GLOVE_VOCABULARY_SHA256, f"the {GLOVE} word list")
    return VocabularyTokenizer(GLOVE, data.decode("utf-8").split())


MINILM_VOCABULARY_SHA256 = "07eced375cec144d27c900241f3e339478dec958f92fddbc551f295c992038a3"
"""Digest of all-MiniLM-L6-v2's ``vocab.txt`` (upstream's, the same file its published pins name)."""
MINILM_PAD_ID, MINILM_UNK_ID, MINILM_CLS_ID, MINILM_SEP_ID = 0, 100, 101, 102
"""BERT uncased's ``[PAD]``, ``[UNK]``, ``[CLS]`` and ``[SEP]`` ids."""
MINILM_FIRST_DIGIT_ID = 1014
"""BERT uncased's ids of ``"0"``..``"9"`` are consecutive from this (checked when the vocabulary loads)."""
MINILM_PERIOD_ID = 1012
"""BERT's ``"."``: its decimal point and its sentence end alike (BERT has no separate decimal id)."""
_MINILM_MAX_WORD_CHARS = 100  # BERT's WordPiece reads a longer word as [UNK]


_CJK_RANGES = ((0x4E00, 0x9FFF), (0x3400, 0x4DBF), (0x20000, 0x2A6DF), (0x2A700, 0x2B73F), (0x2B740, 0x2B81F),
               (0x2B820, 0x2CEAF), (0xF900, 0xFAFF), (0x2F800, 0x2FA1F))


def _bert_splits(char: str) -> bool:
    """Whether BERT's basic tokenizer makes ``char`` a piece of its own: any non-alphanumeric ASCII
    symbol, Unicode punctuation (category P*) and CJK ideographs."""
    code = ord(char)
    return 33 <= code <= 47 or 58 <= code <= 64 or 91 <= code <= 96 or 123 <= code <= 126 \
        or unicodedata.category(char).startswith("P") or any(lo <= code <= hi for lo, hi in _CJK_RANGES)


def bert_basic_split(text: str) -> list[str]:
    """BERT uncased's basic tokenizer, then digits one by one: ``"Fly 3.5m, NOW!"`` ->
    ``fly 3 . 5 m , now !``.

    Control characters are dropped, text is lowercased and stripped of accents (NFD, marks removed),
    split on whitespace, and every punctuation character, CJK ideograph and digit becomes a piece of
    its own (BERT keeps ``"90"`` whole; the project reads magnitudes digit by digit). ``°`` reads as
    ``degrees``, as with the other tokenizers.
    """
    pieces: list[str] = []
    for word in text.lower().split():
        word = "".join(c for c in unicodedata.normalize("NFD", word)
                       if unicodedata.category(c) != "Mn" and not unicodedata.category(c).startswith("C"))
        current = ""
        for char in word:
            if _bert_splits(char) or char.isdigit() or char in _SYMBOL_WORDS:
                pieces += [current] if current else []
                pieces.append(_SYMBOL_WORDS.get(char, char))
                current = ""
            else:
                current += char
        pieces += [current] if current else []
    return pieces


class WordPieceTokenizer(InstructionTokenizer):
    """``minilm-v1``: BERT uncased basic + WordPiece tokens over all-MiniLM-L6-v2's 30,522-entry
    vocabulary, as ``[CLS] pieces... [SEP]`` then ``[PAD]`` = 0; digits are single tokens (their ids
    are consecutive from :data:`MINILM_FIRST_DIGIT_ID`). A word WordPiece cannot spell from the
    vocabulary (an unknown character) becomes ``[UNK]`` (100) and is reported by :meth:`unknown_words`.

    :param name: versioned name.
    :param vocabulary: the lines of ``vocab.txt``: line i is the token of id i.
    """

    def __init__(self, name: str, vocabulary: list[str]) -> None:
        self.name = name
        self.ids = {token: i for i, token in enumerate(vocabulary)}
        self.vocab_size = len(vocabulary)
        digits = [self.ids.get(str(d)) for d in range(10)]
        expected = list(range(MINILM_FIRST_DIGIT_ID, MINILM_FIRST_DIGIT_ID + 10))
        specials = [self.ids.get(t) for t in ("[PAD]", "[UNK]", "[CLS]", "[SEP]", ".")]
        if digits != expected or specials != [MINILM_PAD_ID, MINILM_UNK_ID, MINILM_CLS_ID, MINILM_SEP_ID,
                                              MINILM_PERIOD_ID]:
            raise ValueError(f"vocabulary {name!r} does not have BERT uncased's digit and special ids")

    def word_pieces(self, word: str) -> list[int]:
        """Greedy longest-match-first WordPiece ids of one basic piece; ``[UNK]`` alone if none fits."""
        if len(word) > _MINILM_MAX_WORD_CHARS:
            return [MINILM_UNK_ID]
        ids, start = [], 0
        while start < len(word):
            for end in range(len(word), start, -1):
                piece = word[start:end] if start == 0 else "##" + word[start:end]
                if piece in self.ids:
                    ids.append(self.ids[piece])
                    start = end
                    break
            else:
                return [MINILM_UNK_ID]
        return ids

    def word_ids(self, words: list[str]) -> list[int]:
        """One id per word: its first word piece, or ``[UNK]``."""
        return [self.word_pieces(w)[0] for w in words]

    def encode(self, text: str, length: int) -> np.ndarray:
        if not isinstance(length, (int, np.integer)) or length < 3:
            raise ValueError(f"length={length!r} must be an integer >= 3 ([CLS], a token, [SEP])")
        pieces = [i for word in bert_basic_split(text) for i in self.word_pieces(word)][: length - 2]
        ids = np.zeros(length, dtype=np.int64)
        ids[: len(pieces) + 2] = [MINILM_CLS_ID, *pieces, MINILM_SEP_ID]
        return ids

    def unknown_words(self, text: str) -> list[str]:
        words = [w for w in bert_basic_split(text) if self.word_pieces(w) == [MINILM_UNK_ID]]
        return list(dict.fromkeys(words))


@functools.cache
def _minilm_tokenizer() -> WordPieceTokenizer:
    data = read_pinned(minilm_dir() / "vocab.txt", MINILM_VOCABULARY_SHA256,
                       f"all-MiniLM-L6-v2's vocabulary ({MINILM})", "reinstall with pip install 'sb3-worldvln[minilm]'")
    return WordPieceTokenizer(MINILM, data.decode("utf-8").splitlines())


def canonical_tokenizer_name(name: str) -> str:
    """``"hashed"`` / ``"hashed-v1"`` -> ``"hashed-v1"`` (and so on); ValueError for an unknown name."""
    canonical = TOKENIZER_ALIASES.get(name, name)
    if canonical not in TOKENIZER_ALIASES.values():
        valid = sorted({*TOKENIZER_ALIASES, *TOKENIZER_ALIASES.values()})
        raise ValueError(f"tokenizer={name!r} is not one of {valid}")
    return canonical


def get_tokenizer(name: str = HASHED, vocab_size: int = 4096) -> InstructionTokenizer:
    """The tokenizer called ``name`` (a short or versioned name, see :data:`TOKENIZER_ALIASES`).

    :param vocab_size: size of the hashed vocabulary; a vocabulary tokenizer has its own fixed size
        and ignores it.
    """
    canonical = canonical_tokenizer_name(name)
    if canonical == HASHED:
        return HashedTokenizer(vocab_size)
    if canonical == MINILM:
        return _minilm_tokenizer()
    return _glove_tokenizer()
