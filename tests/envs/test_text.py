import subprocess
import sys
import zlib

import numpy as np
import pytest

from sb3_worldvln.envs import text
from sb3_worldvln.envs.text import (
    APOSTROPHE_ID,
    COMMA_ID,
    DASH_ID,
    DECIMAL_POINT_ID,
    DIGIT_IDS,
    NUM_RESERVED,
    PAD_ID,
    PERIOD_ID,
    UNK_ID,
    tokenize,
)

SENTENCE = "Fly forward 2.5 meters, then turn left 90 degrees."


def test_split_pieces():
    assert text.split("Fly 3.5m to the Red car's left.") == [
        "fly", "3", "<decimal>", "5", "m", "to", "the", "red", "car", "'", "s", "left", ".",
    ]
    assert text.split("counter-clockwise, -2") == ["counter", "-", "clockwise", ",", "-", "2"]


def test_numbers_digit_by_digit():
    ids = tokenize("17.25 -3", 8, 4096)
    d = DIGIT_IDS
    np.testing.assert_array_equal(ids, [d[1], d[7], DECIMAL_POINT_ID, d[2], d[5], DASH_ID, d[3], PAD_ID])
    assert tuple(range(2, 12)) == DIGIT_IDS


def test_sentence_period_differs_from_decimal_point():
    ids = tokenize("Climb 5. Then 5.5", 8, 4096)
    assert ids[2] == PERIOD_ID
    np.testing.assert_array_equal(ids[4:7], [DIGIT_IDS[5], DECIMAL_POINT_ID, DIGIT_IDS[5]])


def test_words_are_crc32_hashed_into_the_word_range():
    vocab = 4096
    ids = tokenize("Zyxwvut quokka fly", 4, vocab)
    expected = [NUM_RESERVED + zlib.crc32(w.encode()) % (vocab - NUM_RESERVED) for w in ["zyxwvut", "quokka"]]
    assert list(ids[:2]) == expected
    # Case never matters.
    assert tokenize("FLY", 1, vocab)[0] == tokenize("fly", 1, vocab)[0] == ids[2]


@pytest.mark.parametrize("vocab", [64, 100, 4096, 1 << 20])
def test_unseen_words_map_inside_the_vocabulary(vocab):
    rng = np.random.default_rng(0)
    letters = np.array(list("abcdefghijklmnopqrstuvwxyz"))
    words = ["".join(rng.choice(letters, size=rng.integers(1, 12))) for _ in range(300)]
    ids = tokenize(" ".join(words), 300, vocab)
    assert ids.dtype == np.int64 and ids.shape == (300,)
    assert ids.min() >= NUM_RESERVED and ids.max() < vocab


def test_punctuation_and_unknown_symbols():
    ids = tokenize("a, b; c! d? x @ y's", 12, 4096)
    assert ids[1] == COMMA_ID and ids[5] == PERIOD_ID and ids[7] == PERIOD_ID
    assert ids[9] == UNK_ID and ids[11] == APOSTROPHE_ID
    # The degree sign reads as the word "degrees".
    np.testing.assert_array_equal(tokenize("90\u00b0", 3, 4096), tokenize("90 degrees", 3, 4096))


def test_padding_and_truncation():
    full = tokenize(SENTENCE, 48, 4096)
    n = len(text.split(SENTENCE))
    assert n == 14
    assert np.all(full[:n] > 0) and np.all(full[n:] == PAD_ID)
    np.testing.assert_array_equal(tokenize(SENTENCE, 5, 4096), full[:5])
    np.testing.assert_array_equal(tokenize("", 4, 4096), np.zeros(4, dtype=np.int64))


def test_direction_words_do_not_collide_at_default_vocab():
    words = ["left", "right", "up", "down", "front", "back", "forward", "backward"]
    words += ["clockwise", "counterclockwise"]
    ids = [tokenize(w, 1, 4096)[0] for w in words]
    assert len(set(ids)) == len(words)


def test_deterministic_across_processes():
    # Load the module by path: importing the package would pull in torch and SB3 (seconds per process).
    code = (
        "import importlib.util as u;"
        f"s = u.spec_from_file_location('text', {text.__file__!r}); t = u.module_from_spec(s);"
        "s.loader.exec_module(t);"
        f"print(','.join(map(str, t.tokenize({SENTENCE!r}, 48, 4096))))"
    )
    outputs = set()
    for seed in ("0", "123"):
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, check=True,
            env={"PYTHONHASHSEED": seed, "PATH": ""},
        ).stdout.strip()
        outputs.add(out)
    assert outputs == {",".join(map(str, tokenize(SENTENCE, 48, 4096)))}


@pytest.mark.parametrize("vocab", [0, 32, 63, 10.5])
def test_vocab_size_validation(vocab):
    with pytest.raises(ValueError, match=r"vocab_size=.* must be an integer >= 64"):
        tokenize("fly", 4, vocab)


@pytest.mark.parametrize("length", [0, -1, 2.0])
def test_length_validation(length):
    with pytest.raises(ValueError, match=r"length=.* must be an integer >= 1"):
        tokenize("fly", length, 4096)
