"""benchmarks/language_ab.py: its arm grammar (the runs themselves are minutes long)."""

import importlib.util
from pathlib import Path

import pytest

_PATH = Path(__file__).parents[1] / "benchmarks" / "language_ab.py"
_spec = importlib.util.spec_from_file_location("language_ab", _PATH)
language_ab = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(language_ab)


def test_arms_parse_and_bad_arms_name_the_grammar():
    arm = language_ab.parse_arm("glove:mixed:lang:tune")
    assert (arm["name"], arm["tokenizer"], arm["instructions"], arm["lang"], arm["tune"]) == (
        "glove_mixed_lang_tune", "glove", "mixed", True, True)
    assert language_ab.parse_arm("hashed:fixed")["lang"] is False
    assert language_ab.parse_arm("minilm:mixed:lang")["tokenizer"] == "minilm"
    for bad in ("hashed", "bert:fixed", "glove:heldout", "glove:mixed:fast", "hashed:mixed:tune", "minilm:mixed:tune"):
        with pytest.raises(ValueError, match=r"must be \(hashed\|glove\|minilm\):\(fixed\|mixed\)"):
            language_ab.parse_arm(bad)
