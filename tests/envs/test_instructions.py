import json
import re
from pathlib import Path

import numpy as np
import pytest

from sb3_worldvln.envs import instructions as ins
from sb3_worldvln.envs.instructions import (
    CLASS_SLOTS,
    DIRECTIONS,
    INDOOR_STEP_SLOTS,
    PHRASINGS,
    UAVFLOW_CLASS_SLOTS,
    InstructionGrammar,
)
from sb3_worldvln.envs.text import split

SLOT_VALUES = {"object": "the red car", "side": "left", "distance": 3.5, "radius": 2.5, "angle": 35.0}


def _slots(class_id, direction_index=0):
    slots = {}
    for name in CLASS_SLOTS[class_id]:
        slots[name] = DIRECTIONS[class_id][direction_index] if name == "direction" else SLOT_VALUES[name]
    return slots


def test_public_class_slots():
    assert UAVFLOW_CLASS_SLOTS == {
        "approach": ("object", "side"), "retreat": ("object",), "pass": ("object", "side"),
        "land": ("object", "side"), "turn": ("object",), "move": ("object", "distance"),
        "shift": ("distance", "angle", "direction"), "rotate": ("angle", "direction"),
        "surround": ("object", "radius", "direction"), "ascend_descend": ("direction", "distance", "angle"),
    }
    assert INDOOR_STEP_SLOTS == {
        "forward": ("distance",), "yaw": ("angle", "direction"),
        "vertical": ("distance", "direction"), "lateral": ("distance", "direction"),
    }
    assert set(DIRECTIONS) == {c for c, s in CLASS_SLOTS.items() if "direction" in s}


@pytest.mark.parametrize(
    ("value", "unit", "text"),
    [(3.5, "meters", "3.5 meters"), (90.0, "degrees", "90 degrees"), (1.0, "meters", "1 meter"),
     (1, "metres", "1 metre"), (2.25, "m", "2.25 m"), (10.0, "deg", "10 deg"), (0.8, "meters", "0.8 meters"),
     (100.0, "degrees", "100 degrees")],
)
def test_format_quantity(value, unit, text):
    assert ins.format_quantity(value, unit) == text


def test_fixed_canonical_texts():
    g = InstructionGrammar("fixed")
    assert g.render("approach", {"object": "the red car", "side": "left"}) == (
        "Fly to the left side of the red car and face it.")
    assert g.render("rotate", {"angle": 90.0, "direction": "left"}) == (
        "Rotate in place 90 degrees to the left.")
    surround = {"object": "the blue tree", "radius": 3.0, "direction": "counterclockwise"}
    assert g.render("surround", surround) == (
        "Fly half a circle counterclockwise around the blue tree at a radius of 3 meters.")
    assert g.render("ascend_descend", {"direction": "up", "distance": 4.5, "angle": 90.0}) == (
        "Fly up 4.5 meters vertically along a path 90 degrees from the horizontal.")


@pytest.mark.parametrize("class_id", list(CLASS_SLOTS))
def test_fixed_renders_every_class_deterministically(class_id):
    g = InstructionGrammar("fixed")
    a = g.render(class_id, _slots(class_id))
    b = g.render(class_id, _slots(class_id), np.random.default_rng(1))
    c = InstructionGrammar("fixed").render(class_id, _slots(class_id), np.random.default_rng(2))
    assert a == b == c
    assert a[0].isupper() and a.endswith(".") and "{" not in a


def _expected_words(style, class_id, slots, text):
    """Every slot's information must be in the text (numbers as digits with one of the style's units,
    direction and side as the style writes them)."""
    low = text.lower()
    phrasing = PHRASINGS[style]
    units = [s for unit, _ in phrasing.distance_units + phrasing.angle_units for s in ins.UNITS[unit]]
    for name, value in slots.items():
        if name == "object":
            assert value in low
        elif name == "side":
            assert re.search(rf"\b{phrasing.sides[value]}\b", low), (value, text)
        elif name == "direction":
            assert any(re.search(rf"\b{p}\b", low) for p in phrasing.directions[value]), (value, text)
        else:
            assert re.search(rf"\b{ins.format_number(value)} ({'|'.join(units)})\b", low), text


@pytest.mark.parametrize("style", ["open", "heldout"])
@pytest.mark.parametrize("class_id", list(CLASS_SLOTS))
def test_open_styles_vary_and_keep_all_slot_information(style, class_id):
    g = InstructionGrammar(style)
    rng = np.random.default_rng(0)
    for direction_index in range(len(DIRECTIONS.get(class_id, [None]))):
        slots = _slots(class_id, direction_index)
        if class_id == "pass":
            slots["side"] = "right"
        texts = {g.render(class_id, slots, rng) for _ in range(60)}
        assert len(texts) >= 4
        for text in texts:
            _expected_words(style, class_id, slots, text)
            assert text[0].isupper() and text.endswith(".") and "{" not in text and text.isascii()


def test_heldout_reads_front_and_back_as_near_and_far():
    g = InstructionGrammar("heldout")
    rng = np.random.default_rng(0)
    texts = [g.render("approach", {"object": "the red car", "side": side}, rng) for side in ("front", "back")]
    assert "near flank" in texts[0] and "far flank" in texts[1], texts


def test_mixed_draws_fixed_or_open_train_per_instruction():
    g, fixed = InstructionGrammar("mixed"), InstructionGrammar("fixed")
    rng = np.random.default_rng(0)
    slots = _slots("shift")
    texts = [g.render("shift", slots, rng) for _ in range(200)]
    n_fixed = texts.count(fixed.render("shift", slots))
    assert 60 <= n_fixed <= 140  # about half
    open_words = ins.style_words("open")
    for text in texts:
        words = set(re.findall(r"[^\W\d_]+", text.lower()))
        assert words <= open_words | ins.style_words("fixed"), text


def test_open_is_reproducible_from_the_rng_seed():
    g = InstructionGrammar("open")
    slots = _slots("shift")
    a = [g.render("shift", slots, np.random.default_rng(7)) for _ in range(3)]
    assert len(set(a)) == 1


@pytest.mark.parametrize("style", ["open", "heldout"])
def test_open_patterns_and_fixed_templates_are_complete(style):
    # Every built-in phrasing must state every slot: the same check a user file gets.
    for class_id, template in ins.FIXED_TEMPLATES.items():
        ins._check_template(Path("<builtin>"), class_id, template)
    phrasing = PHRASINGS[style]
    assert set(phrasing.patterns) == set(CLASS_SLOTS) == set(ins.FIXED_TEMPLATES)
    assert set(phrasing.directions) == {d for values in DIRECTIONS.values() for d in values}
    assert set(phrasing.sides) == set(ins.SIDES)
    for units in (phrasing.distance_units, phrasing.angle_units):
        assert sum(p for _, p in units) == pytest.approx(1.0)
    for class_id, patterns in phrasing.patterns.items():
        assert len(patterns) >= 4
        for pattern in patterns:
            fields = set(ins._fields(pattern))
            assert set(CLASS_SLOTS[class_id]) <= fields, pattern
            assert fields - set(CLASS_SLOTS[class_id]) <= set(phrasing.synonyms), pattern


INDOOR_STEPS = [
    ("forward", {"distance": 2.5}),
    ("yaw", {"angle": 90.0, "direction": "left"}),
    ("vertical", {"distance": 1.2, "direction": "down"}),
]


def test_render_sequence_fixed():
    g = InstructionGrammar("fixed")
    assert g.render_sequence(INDOOR_STEPS[:2]) == "Fly forward 2.5 meters, then turn left 90 degrees."
    assert g.render_sequence(INDOOR_STEPS) == (
        "Fly forward 2.5 meters, then turn left 90 degrees, then fly down 1.2 meters.")
    assert g.render_sequence(INDOOR_STEPS[:1]) == g.render(*INDOOR_STEPS[0]) == "Fly forward 2.5 meters."


@pytest.mark.parametrize("style", ["open", "heldout"])
def test_render_sequence_open_keeps_step_order_and_fits_the_token_budget(style):
    g = InstructionGrammar(style)
    rng = np.random.default_rng(3)
    longest = 0
    steps = INDOOR_STEPS + [("lateral", {"distance": 1.5, "direction": "right"})]
    for _ in range(200):
        chosen = [steps[i] for i in rng.permutation(4)[:3]]
        text = g.render_sequence(chosen, rng)
        numbers = re.findall(r"\d+(?:\.\d+)?", text)
        magnitudes = [next(v for k, v in s.items() if k != "direction") for _, s in chosen]
        assert numbers == [ins.format_number(v) for v in magnitudes]
        assert "  " not in text and text.endswith(".")
        longest = max(longest, len(split(text)))
    assert longest <= 48  # the env's default instruction length: Hard instructions are never truncated


@pytest.mark.parametrize(
    ("class_id", "slots", "match"),
    [
        ("hover", {}, r"unknown class 'hover'; valid classes: approach, retreat"),
        ("approach", {"object": "the red car"}, r"class 'approach' takes slots \('object', 'side'\)"),
        ("retreat", {"object": "the car", "distance": 5.0}, "takes slots"),
        ("pass", {"object": "the car", "side": "front"},
         r"side='front' is not valid; choose one of \('left', 'right'\)"),
        ("surround", {"object": "the car", "radius": 2.0, "direction": "left"},
         r"direction='left' is not valid"),
        ("move", {"object": "the car", "distance": -1.0},
         r"distance=-1.0 is not valid; expected a number, metres"),
        ("move", {"object": "the car", "distance": float("nan")}, "distance=nan is not valid"),
        ("rotate", {"angle": True, "direction": "left"}, "angle=True is not valid"),
        ("rotate", {"angle": 400.0, "direction": "left"}, r"degrees in \[0, 360\]"),
        ("turn", {"object": ""}, "non-empty noun phrase"),
    ],
)
def test_bad_slots_raise(class_id, slots, match):
    with pytest.raises(ValueError, match=match):
        InstructionGrammar("fixed").render(class_id, slots)


@pytest.mark.parametrize("style", ["open", "heldout", "mixed"])
def test_drawn_styles_need_an_rng_and_sequences_need_steps(style):
    with pytest.raises(ValueError, match="needs an rng"):
        InstructionGrammar(style).render("turn", {"object": "the car"})
    with pytest.raises(ValueError, match="at least one"):
        InstructionGrammar("fixed").render_sequence([])


def test_user_yaml_file(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text(
        "approach:\n"
        "  - 'Hover near the {side} flank of {object}, nose toward it'\n"
        "  - 'Get to the {side} of {object} and look at it.'\n"
        "forward:\n"
        "  - 'Advance by {distance}'\n"
    )
    g = InstructionGrammar(path)
    assert g.style == "file" and set(g.user_templates) == {"approach", "forward"}
    rng = np.random.default_rng(0)
    texts = {g.render("approach", {"object": "the red car", "side": "back"}, rng) for _ in range(30)}
    assert texts == {"Hover near the back flank of the red car, nose toward it.",
                     "Get to the back of the red car and look at it."}
    # Classes the file leaves out keep the built-in Fixed phrasing; composed steps use ", then".
    assert g.render("turn", {"object": "the tree"}, rng) == "Turn in place to face the tree."
    assert g.render_sequence(INDOOR_STEPS[:2], rng) == "Advance by 2.5 meters, then turn left 90 degrees."


def test_user_json_file(tmp_path):
    path = tmp_path / "mine.json"
    path.write_text(json.dumps({"rotate": ["Spin {direction} through {angle}."]}))
    g = InstructionGrammar(str(path))
    assert g.render("rotate", {"angle": 45, "direction": "right"}, np.random.default_rng(0)) == (
        "Spin right through 45 degrees.")


@pytest.mark.parametrize(
    ("name", "content", "match"),
    [
        ("a.yaml", "hover:\n  - 'Hover {object}'\n",
         r"a\.yaml: unknown class 'hover'; valid classes: approach, retreat, pass, .*, lateral"),
        ("a.yaml", "move:\n  - 'Fly to {object} at {speed}'\n",
         r"class 'move', template 'Fly to \{object\} at \{speed\}': slot \{speed\} is not a slot of this "
         r"class; valid slots for 'move': \{object\}, \{distance\}"),
        ("a.yaml", "surround:\n  - 'Circle {object} {direction}'\n",
         r"class 'surround', template 'Circle \{object\} \{direction\}': missing slot\(s\) \{radius\}"),
        ("a.yaml", "turn: []\n", r"class 'turn' needs a non-empty list of template strings"),
        ("a.yaml", "turn: 'Face {object}'\n", r"class 'turn' needs a non-empty list"),
        ("a.yaml", "turn:\n  - 42\n", r"class 'turn', template 42: templates must be strings, got int"),
        ("a.yaml", "turn:\n  - 'Face {object'\n", r"template 'Face \{object': bad braces"),
        ("a.yaml", "move:\n  - 'Go {distance:.1f} to {object}'\n", r"slot \{distance\} has a format spec"),
        ("a.yaml", "turn:\n  - 'Face {}'\n", r"slot \{\} is not a slot of this class"),
        ("a.yaml", "turn: [unclosed\n", r"a\.yaml: not valid YAML"),
        ("a.yaml", "- 'Face {object}'\n", r"expected a mapping of class id -> list of templates, got list"),
        ("a.yaml", "", r"expected a mapping .* got NoneType"),
        ("a.json", '{"turn": ["Face {object}"],}', r"a\.json: not valid JSON"),
    ],
)
def test_bad_user_files(tmp_path, name, content, match):
    path = tmp_path / name
    path.write_text(content)
    with pytest.raises(ValueError, match=match):
        InstructionGrammar(path)


def test_missing_user_file(tmp_path):
    styles = r"is neither a built-in style \(fixed, open, heldout, mixed\) nor an existing YAML/JSON file"
    with pytest.raises(ValueError, match=styles):
        InstructionGrammar(str(tmp_path / "nope.yaml"))


def test_unreadable_user_file_is_a_value_error(tmp_path, monkeypatch):
    path = tmp_path / "locked.yaml"
    path.write_text("turn: ['Face {object}']\n")

    def refuse(self, *args, **kwargs):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "read_text", refuse)
    with pytest.raises(ValueError, match=r"locked\.yaml: cannot be read \(Permission denied\)"):
        InstructionGrammar(path)
