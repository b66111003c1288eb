"""Instruction grammar: task slots -> English instructions, in Fixed, Open or user-file phrasings.

The task code picks a class and its slot values; the grammar turns them into text:

* ``"fixed"``: one canonical template per class (UAV-Flow's Fixed style), deterministic.
* ``"open"``: paraphrases drawn from ``rng``: several sentence patterns per class (different word
  orders), verb and unit synonyms ("fly"/"go"/"head", "meters"/"metres"/"m"), direction synonyms
  ("counterclockwise"/"anticlockwise") and optional lead-ins ("Okay, "). Every pattern states every
  slot, so an Open instruction carries exactly the information of the Fixed one.
* a path to a YAML or JSON user file mapping class id -> list of templates (``str.format`` style,
  ``{object}``): a random template of that class per render. Classes the file does not list keep the
  built-in Fixed template; composed indoor steps are joined with the Fixed connective ", then ".

Classes and slots (a public interface, :data:`CLASS_SLOTS`): see :data:`UAVFLOW_CLASS_SLOTS` and
:data:`INDOOR_STEP_SLOTS`. Raw slot values, as the task code passes them: ``object`` an already
rendered noun phrase ("the red car"); ``side`` one of front/back/left/right (``pass``: left/right);
``direction`` one of :data:`DIRECTIONS` for the class; ``distance`` and ``radius`` metres > 0;
``angle`` degrees in [0, 360]. In templates, numbers render with their units ("3.5 meters",
"90 degrees"; up to two decimals, integers without ".0", "1 meter" singular).
"""

from __future__ import annotations

import json
import math
import os
import string
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import yaml

UAVFLOW_CLASS_SLOTS: dict[str, tuple[str, ...]] = {
    "approach": ("object", "side"),
    "retreat": ("object",),
    "pass": ("object", "side"),
    "land": ("object", "side"),
    "turn": ("object",),
    "move": ("object", "distance"),
    "shift": ("distance", "angle", "direction"),
    "rotate": ("angle", "direction"),
    "surround": ("object", "radius", "direction"),
    "ascend_descend": ("direction", "distance", "angle"),
}
"""UAV-Flow classes (outdoor) -> the slots their templates must use."""

INDOOR_STEP_SLOTS: dict[str, tuple[str, ...]] = {
    "forward": ("distance",),
    "yaw": ("angle", "direction"),
    "vertical": ("distance", "direction"),
    "lateral": ("distance", "direction"),
}
"""IndoorUAV motion steps -> slots; an instruction composes 1-3 of them (:meth:`render_sequence`)."""

CLASS_SLOTS: dict[str, tuple[str, ...]] = {**UAVFLOW_CLASS_SLOTS, **INDOOR_STEP_SLOTS}

SIDES = ("front", "back", "left", "right")
SIDES_BY_CLASS = {"approach": SIDES, "land": SIDES, "pass": ("left", "right")}

DIRECTIONS: dict[str, tuple[str, ...]] = {
    "shift": ("left", "right"),
    "rotate": ("left", "right"),  # left = counter-clockwise
    "surround": ("clockwise", "counterclockwise"),
    "ascend_descend": ("up", "down"),
    "yaw": ("left", "right"),
    "vertical": ("up", "down"),
    "lateral": ("left", "right"),
}
"""Class -> the raw ``direction`` values it accepts."""

DIRECTION_PHRASES: dict[str, tuple[str, ...]] = {
    "left": ("left",),
    "right": ("right",),
    "up": ("up", "upward"),
    "down": ("down", "downward"),
    "clockwise": ("clockwise",),
    "counterclockwise": ("counterclockwise", "counter-clockwise", "anticlockwise"),
}
"""Raw direction -> how it may read; Fixed and user files use the first, Open draws one."""

FIXED_TEMPLATES: dict[str, str] = {
    "approach": "Fly to the {side} side of {object} and face it.",
    "retreat": "Back away from {object}.",
    "pass": "Fly past {object} on its {side} side and continue beyond it.",
    "land": "Land on the ground at the {side} side of {object}.",
    "turn": "Turn in place to face {object}.",
    "move": "Fly toward {object} and stop {distance} from it.",
    "shift": "Without turning, fly {distance} in a direction {angle} to the {direction} of straight ahead.",
    "rotate": "Rotate in place {angle} to the {direction}.",
    "surround": "Fly half a circle {direction} around {object} at a radius of {radius}.",
    "ascend_descend": "Fly {direction} {distance} vertically along a path {angle} from the horizontal.",
    "forward": "Fly forward {distance}.",
    "yaw": "Turn {direction} {angle}.",
    "vertical": "Fly {direction} {distance}.",
    "lateral": "Fly {distance} to the {direction}.",
}
"""The canonical (Fixed) template of every class."""

# Open patterns: every slot of the class appears; the other fields are synonym groups (_SYNONYMS).
OPEN_PATTERNS: dict[str, tuple[str, ...]] = {
    "approach": (
        "{go} to the {side} side of {object} and {face} it",
        "approach {object} from its {side} side and {face} it",
        "{go} to {object}'s {side} side, facing it",
        "{go} over to the {side} of {object} and {face} it",
        "position yourself on the {side} side of {object}, facing it",
        "{go} up to {object}, {stop} on its {side} side and {face} it",
    ),
    "retreat": (
        "back away from {object}",
        "{go} backward, away from {object}",
        "retreat from {object}",
        "back off from {object}",
        "reverse away from {object}",
    ),
    "pass": (
        "{go} past {object} on its {side} side and {beyond}",
        "pass {object} on the {side} and {beyond}",
        "{go} by the {side} side of {object} and {beyond}",
        "keeping to the {side} of {object}, {go} past it and {beyond}",
        "overtake {object} on its {side} side and {beyond}",
    ),
    "land": (
        "land on the ground at the {side} side of {object}",
        "touch down at the {side} side of {object}",
        "{go} to the {side} side of {object} and land there",
        "land next to {object}, on its {side} side",
        "descend and land on the ground to the {side} side of {object}",
    ),
    "turn": (
        "turn in place to face {object}",
        "rotate on the spot until you face {object}",
        "without moving, turn toward {object}",
        "stay where you are and turn to look at {object}",
        "turn around in place so that you face {object}",
    ),
    "move": (
        "{go} toward {object} and {stop} {distance} from it",
        "approach {object} until you are {distance} away from it",
        "{go} in the direction of {object}, {stopping} {distance} before it",
        "close in on {object} and {stop} when it is {distance} away",
        "{go} to a point {distance} from {object}, on your way toward it",
    ),
    "shift": (
        "without turning, {go} {distance} in a direction {angle} to the {direction} of straight ahead",
        "keeping your heading, {go} {distance} at {angle} to the {direction} of straight ahead",
        "{go} {distance} along a line {angle} {direction} of straight ahead, without turning",
        "shift {distance} in a direction {angle} {direction} of your heading, keeping that heading",
        "slide {distance}, angled {angle} to the {direction} of straight ahead, facing the same way",
    ),
    "rotate": (
        "rotate in place {angle} to the {direction}",
        "turn {direction} by {angle} without moving",
        "on the spot, turn {angle} to your {direction}",
        "yaw {angle} to the {direction} in place",
        "stay in place and rotate {direction} by {angle}",
    ),
    "surround": (
        "{go} half a circle {direction} around {object} at a radius of {radius}",
        "circle halfway around {object} {direction}, keeping {radius} from it",
        "make a half circle around {object}, {direction}, with a radius of {radius}",
        "{go} {direction} around {object} in a semicircle of radius {radius}",
        "keeping {radius} from {object}, {go} half a circle around it {direction}",
    ),
    "ascend_descend": (
        "{go} {direction} {distance} vertically along a path {angle} from the horizontal",
        "{go} {direction} by {distance} in height along a path at {angle} to the horizontal",
        "change height by {distance}, going {direction} along a line {angle} from the horizontal",
        "following a path {angle} from the horizontal, {go} {direction} {distance} in height",
        "{go} {direction} on a slope of {angle} from the horizontal until your height has changed by "
        "{distance}",
    ),
    "forward": (
        "{go} forward {distance}",
        "{go} straight ahead for {distance}",
        "advance {distance}",
        "{go} {distance} forward",
        "move ahead {distance}",
    ),
    "yaw": (
        "turn {direction} {angle}",
        "rotate {angle} to the {direction}",
        "yaw {direction} by {angle}",
        "turn {angle} to your {direction}",
        "spin {direction} by {angle}",
    ),
    "vertical": (
        "{go} {direction} {distance}",
        "{go} {direction} by {distance}",
        "{go} {distance} {direction}",
        "change height by {distance}, going {direction}",
    ),
    "lateral": (
        "{go} {distance} to the {direction}",
        "shift {direction} {distance}",
        "slide {distance} to your {direction}",
        "strafe {direction} {distance}",
        "{go} sideways {distance} to the {direction}",
    ),
}

_SYNONYMS: dict[str, tuple[str, ...]] = {
    "go": ("fly", "go", "move", "head"),
    "face": ("face", "turn to face", "look at"),
    "stop": ("stop", "halt"),
    "stopping": ("stopping", "halting"),
    "beyond": ("continue beyond it", "keep going past it", "carry on beyond it"),
}
_LEAD_INS = ("please, ", "now, ", "okay, ", "next, ", "alright, ")
_LEAD_IN_PROB = 0.3
# Open connectives between composed steps (". Then " starts a new sentence, itself capitalised).
_CONNECTIVES = (", then ", " and then ", ", after that ", ". Then ", ", and then ", ". After that, ",
                ", next ")
_FIXED_CONNECTIVE = ", then "
_DISTANCE_UNITS = {"meters": ("meter", "meters"), "metres": ("metre", "metres"), "m": ("m", "m")}
_DISTANCE_UNIT_PROBS = (0.5, 0.3, 0.2)
_ANGLE_UNITS = {"degrees": ("degree", "degrees"), "deg": ("deg", "deg")}
_ANGLE_UNIT_PROBS = (0.8, 0.2)
_FIXED_UNITS = ("meters", "degrees")
_NUMBER_SLOTS = ("distance", "radius", "angle")


def format_number(value: float) -> str:
    """``value`` with at most two decimals and no trailing zeros: 3.5 -> "3.5", 90.0 -> "90"."""
    return f"{value:.2f}".rstrip("0").rstrip(".")


def format_quantity(value: float, unit: str) -> str:
    """``value`` followed by ``unit`` (a key of the distance or angle units), singular for 1."""
    singular, plural = {**_DISTANCE_UNITS, **_ANGLE_UNITS}[unit]
    text = format_number(value)
    return f"{text} {singular if text == '1' else plural}"


class InstructionGrammar:
    """Renders task slots as instructions in one phrasing style.

    :param source: ``"fixed"`` (canonical templates), ``"open"`` (random paraphrases) or a path to a
        YAML / JSON file of user templates, ``{class_id: [template, ...]}``. User templates must use
        every slot of their class and no other (e.g. ``"Head to the {side} of {object}, face it"``);
        classes the file leaves out keep the built-in Fixed template. A bad file raises
        ``ValueError`` naming the file, class, template and slot at fault.

    ``rng`` draws (the paraphrase, template, synonyms) depend on the style, so give rendering its own
    generator, seeded per episode, to keep the rest of an episode independent of the style.
    """

    def __init__(self, source: str | os.PathLike = "fixed") -> None:
        self.source = str(source)
        self.path: Path | None = None
        self.user_templates: dict[str, tuple[str, ...]] = {}
        if self.source in ("fixed", "open"):
            self.style = self.source
        else:
            self.style = "file"
            self.path = Path(source)
            self.user_templates = load_user_templates(self.path)

    def __repr__(self) -> str:
        return f"InstructionGrammar({self.source!r})"

    def render(self, class_id: str, slots: Mapping, rng: np.random.Generator | None = None) -> str:
        """One instruction sentence for ``class_id`` (any UAV-Flow class or one indoor step).

        :param slots: the raw values of exactly the class's slots (see the module docstring).
        :param rng: draws the paraphrase; needed by ``"open"`` and user files, unused by ``"fixed"``.
        """
        return self.render_sequence([(class_id, slots)], rng)

    def render_sequence(
        self, steps: Sequence[tuple[str, Mapping]], rng: np.random.Generator | None = None
    ) -> str:
        """One instruction composing ``steps`` in order, ``[(class_id, slots), ...]`` (1 or more).

        Fixed: "Fly forward 2.5 meters, then turn left 90 degrees." Open draws a connective per
        junction (", then", "and then", ", after that" ...).
        """
        if len(steps) == 0:
            raise ValueError("render_sequence needs at least one (class_id, slots) step")
        if self.style != "fixed" and rng is None:
            raise ValueError(f"{self!r} draws phrasings and needs an rng (np.random.Generator)")
        units = _FIXED_UNITS
        if self.style == "open":
            units = (
                str(rng.choice(list(_DISTANCE_UNITS), p=_DISTANCE_UNIT_PROBS)),
                str(rng.choice(list(_ANGLE_UNITS), p=_ANGLE_UNIT_PROBS)),
            )
        phrases = [self._phrase(class_id, slots, units, rng) for class_id, slots in steps]
        text = phrases[0]
        for phrase in phrases[1:]:
            connective = _FIXED_CONNECTIVE if self.style != "open" else str(rng.choice(_CONNECTIVES))
            text += connective + phrase
        if self.style == "open" and rng.random() < _LEAD_IN_PROB:
            text = str(rng.choice(_LEAD_INS)) + text
        return _capitalise(text) + "."

    def _phrase(self, class_id: str, slots: Mapping, units: tuple[str, str], rng) -> str:
        """One step's text: lowercase start, no final punctuation."""
        values = _check_slots(class_id, slots)
        open_style = self.style == "open"
        rendered = {}
        for name, value in values.items():
            if name in ("distance", "radius"):
                rendered[name] = format_quantity(value, units[0])
            elif name == "angle":
                rendered[name] = format_quantity(value, units[1])
            elif name == "direction":
                options = DIRECTION_PHRASES[value]
                rendered[name] = str(rng.choice(options)) if open_style else options[0]
            else:
                rendered[name] = value
        if open_style:
            pattern = str(rng.choice(OPEN_PATTERNS[class_id]))
            for field in _fields(pattern):
                if field not in rendered:
                    rendered[field] = str(rng.choice(_SYNONYMS[field]))
        elif class_id in self.user_templates:
            templates = self.user_templates[class_id]
            pattern = templates[int(rng.integers(len(templates)))] if len(templates) > 1 else templates[0]
        else:
            pattern = FIXED_TEMPLATES[class_id]
        return _decapitalise(pattern.format(**rendered).strip().rstrip(".!?").strip())


def load_user_templates(path: str | os.PathLike) -> dict[str, tuple[str, ...]]:
    """Read and validate a user instruction file (``.json``: JSON; anything else: YAML).

    :return: class id -> templates, for the classes the file lists.
    :raises ValueError: unreadable or unparsable file, unknown class, empty or non-list entry,
        non-string template, bad braces, a slot the class does not have, a missing slot.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(
            f"instruction source {str(path)!r} is neither 'fixed', 'open' nor an existing YAML/JSON file"
        )
    is_json = path.suffix.lower() == ".json"
    try:
        text = path.read_text(encoding="utf-8")
        data = json.loads(text) if is_json else yaml.safe_load(text)
    except (UnicodeDecodeError, json.JSONDecodeError, yaml.YAMLError) as exc:
        raise ValueError(f"{path}: not valid {'JSON' if is_json else 'YAML'}: {exc}") from exc
    valid_classes = ", ".join(CLASS_SLOTS)
    if not isinstance(data, dict) or not data:
        raise ValueError(
            f"{path}: expected a mapping of class id -> list of templates, got {type(data).__name__}; "
            f"valid classes: {valid_classes}"
        )
    out: dict[str, tuple[str, ...]] = {}
    for class_id, templates in data.items():
        if class_id not in CLASS_SLOTS:
            raise ValueError(f"{path}: unknown class {class_id!r}; valid classes: {valid_classes}")
        if not isinstance(templates, list) or not templates:
            raise ValueError(
                f"{path}: class {class_id!r} needs a non-empty list of template strings, got {templates!r}"
            )
        for template in templates:
            _check_template(path, class_id, template)
        out[class_id] = tuple(templates)
    return out


def _check_template(path: Path, class_id: str, template) -> None:
    slots = CLASS_SLOTS[class_id]
    where = f"{path}: class {class_id!r}, template {template!r}"
    valid = f"valid slots for {class_id!r}: {', '.join('{' + s + '}' for s in slots)}"
    if not isinstance(template, str):
        raise ValueError(f"{where}: templates must be strings, got {type(template).__name__}")
    try:
        parsed = list(string.Formatter().parse(template))
    except ValueError as exc:
        raise ValueError(f"{where}: bad braces ({exc}); write a literal brace as {{{{ or }}}}") from exc
    used = set()
    for _, field, spec, conversion in parsed:
        if field is None:
            continue
        if field not in slots:
            raise ValueError(f"{where}: slot {{{field}}} is not a slot of this class; {valid}")
        if spec or conversion:
            raise ValueError(
                f"{where}: slot {{{field}}} has a format spec or conversion; slots render as text "
                f"with their units, write plain {{{field}}}"
            )
        used.add(field)
    missing = [s for s in slots if s not in used]
    if missing:
        raise ValueError(
            f"{where}: missing slot(s) {', '.join('{' + s + '}' for s in missing)}; every slot must appear "
            f"so the instruction is unambiguous; {valid}"
        )


def _check_slots(class_id: str, slots: Mapping) -> dict:
    """Validated raw slot values of one step (ValueError naming the bad slot and valid values)."""
    if class_id not in CLASS_SLOTS:
        raise ValueError(f"unknown class {class_id!r}; valid classes: {', '.join(CLASS_SLOTS)}")
    expected = CLASS_SLOTS[class_id]
    if set(slots) != set(expected):
        raise ValueError(f"class {class_id!r} takes slots {expected}, got {tuple(slots)}")
    values = {}
    for name in expected:
        value = slots[name]
        if name in _NUMBER_SLOTS:
            is_number = isinstance(value, (int, float, np.number)) and not isinstance(value, bool)
            in_range = is_number and (0.0 <= value <= 360.0 if name == "angle" else 0.0 < value < math.inf)
            if not in_range:
                valid = "degrees in [0, 360]" if name == "angle" else "metres, finite and > 0"
                raise ValueError(f"{class_id}: {name}={value!r} is not valid; expected a number, {valid}")
            value = float(value)
        elif name == "object":
            if not isinstance(value, str) or not value.strip():
                raise ValueError(
                    f"{class_id}: object={value!r} must be a non-empty noun phrase such as 'the red car'"
                )
        else:
            allowed = SIDES_BY_CLASS[class_id] if name == "side" else DIRECTIONS[class_id]
            if value not in allowed:
                raise ValueError(f"{class_id}: {name}={value!r} is not valid; choose one of {allowed}")
        values[name] = value
    return values


def _fields(pattern: str) -> list[str]:
    return [field for _, field, _, _ in string.Formatter().parse(pattern) if field]


def _capitalise(text: str) -> str:
    return text[:1].upper() + text[1:]


def _decapitalise(text: str) -> str:
    # Keep acronyms and "I" as written; only a capitalised first word is lowered for composition.
    if len(text) > 1 and text[0].isupper() and not text[1].isupper() and not text.startswith("I "):
        return text[0].lower() + text[1:]
    return text
