"""Instruction grammar: task slots -> English instructions, in Fixed, Open, held-out or user phrasings.

The task code picks a class and its slot values; the grammar turns them into text. Styles
(:data:`STYLES`, or a user file):

* ``"fixed"``: one canonical template per class (UAV-Flow's Fixed style), deterministic.
* ``"open"``: the *train* paraphrases (:data:`OPEN_TRAIN`), drawn from ``rng``: several sentence
  patterns per class, verb and unit synonyms ("fly"/"go"/"move"/"head", "meters"/"m"), direction
  synonyms ("counterclockwise"/"counter-clockwise") and optional lead-ins ("Okay, "). Until the
  phrasing protocol below (:data:`PHRASING_VERSION` 2), ``"open"`` drew from both halves at once:
  Open figures measured before it are on that union, not on the train half.
* ``"heldout"``: the *held-out* paraphrases (:data:`OPEN_HELDOUT`), for evaluation only.
* ``"mixed"``: per instruction, Fixed or Open-train with equal odds (one draw from ``rng``).
* a path to a YAML or JSON user file mapping class id -> list of templates (``str.format`` style,
  ``{object}``): a random template of that class per render. Classes the file does not list keep the
  built-in Fixed template; composed indoor steps are joined with the Fixed connective ", then ".

Every pattern of every style states every slot, so an instruction carries exactly the information of
the Fixed one.

## The phrasing protocol
A policy that only works on the words it was trained on is not following language. The Open grammar
is therefore split in two halves that a policy can be trained on and tested on apart:
``"open"`` (train) and ``"heldout"``. The held-out half is new wording, not a reshuffle: its sentence
patterns, verbs ("travel", "proceed", "pivot", "orbit", ...), nouns ("flank", "terrain", "bearing"),
direction words ("higher"/"lower" for up/down, "anticlockwise", "near"/"far" for the front/back
side), units ("metres", "deg"), lead-ins and connectives ("; afterwards,") appear neither in Fixed nor
in the train half, and the train half uses none of them. Nor does a held-out pattern repeat a Fixed
or train one (of any class) with other words: blank every word but the shared ones below, and every
synonym field, and no two match ("withdraw from {object}" would match "retreat from {object}", so it
is not used). All of it is ordinary English, so a pretrained word-vector table knows it. What both
halves share (:data:`SHARED_WORDS`, checked by a test to be exactly the overlap):

* function words a sentence cannot do without (:data:`SHARED_FUNCTION_WORDS`: the, a, of, to, and,
  it, its, on, at, by, for, from, in, is, with, you, your, and the ``s`` of ``'s``);
* slot values that have no second ordinary spelling (:data:`SHARED_SLOT_WORDS`): ``left`` and
  ``right`` (sides and turn directions) and ``clockwise`` (its opposite is "counterclockwise" in
  train and "anticlockwise" held out);
* what the task code writes: object noun phrases ("the red car", :mod:`~sb3_worldvln.envs.scene`)
  and the digits of numbers.

The train half is the Open grammar from before the split less what moved to the held-out half
("metres", "deg", "anticlockwise"), with three patterns reworded to drop "until": under the default
hashed tokenizer (:mod:`~sb3_worldvln.envs.text`) "until" and the held-out "lower" share an id at
``vocab_size`` 4096. With that, no held-out-only word shares an id with a Fixed, train or object word
at 4096 or 16384 (a test checks both; at 8192 three pairs would), so the held-out ids are unseen too.

Stage 1 (:mod:`sb3_worldvln.sft`), GRPO and ``compare`` refuse the held-out style
(:func:`check_training_source`); evaluation, reset options and the CLIs that only run a policy
accept it. :func:`style_words` lists a built-in style's words.

## Classes and slots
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
import re
import string
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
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


PHRASING_VERSION = 2
"""Version of the built-in Open phrasings: 2 = split into train (``"open"``) and held-out halves."""


@dataclass(frozen=True)
class Phrasing:
    """One half of the Open grammar: everything its paraphrases are drawn from.

    :param patterns: class id -> sentence patterns; every slot of the class appears, any other field
        names a group of ``synonyms``.
    :param synonyms: group -> interchangeable phrases.
    :param directions: raw direction -> how it may read.
    :param sides: raw side -> how it reads.
    :param distance_units, angle_units: ``(unit, probability)`` pairs, units keys of :data:`UNITS`;
        one unit of each kind per instruction.
    :param lead_ins: optional openings ("please, "), used with probability ``lead_in_prob``.
    :param connectives: joints between composed steps (". Then " starts a sentence, itself capitalised).
    """

    patterns: Mapping[str, tuple[str, ...]]
    synonyms: Mapping[str, tuple[str, ...]]
    directions: Mapping[str, tuple[str, ...]]
    sides: Mapping[str, str]
    distance_units: tuple[tuple[str, float], ...]
    angle_units: tuple[tuple[str, float], ...]
    lead_ins: tuple[str, ...]
    lead_in_prob: float
    connectives: tuple[str, ...]


UNITS: dict[str, tuple[str, str]] = {
    "meters": ("meter", "meters"), "m": ("m", "m"), "metres": ("metre", "metres"),
    "degrees": ("degree", "degrees"), "deg": ("deg", "deg"),
}
"""Unit name -> (singular, plural) spelling."""

_IDENTITY_SIDES = {side: side for side in SIDES}
_FIXED_DIRECTIONS = {d: (d,) for values in DIRECTIONS.values() for d in values}
FIXED = Phrasing(
    patterns={class_id: (template,) for class_id, template in FIXED_TEMPLATES.items()}, synonyms={},
    directions=_FIXED_DIRECTIONS, sides=_IDENTITY_SIDES, distance_units=(("meters", 1.0),),
    angle_units=(("degrees", 1.0),), lead_ins=(), lead_in_prob=0.0, connectives=(", then ",),
)
"""The Fixed style as a phrasing (one pattern per class, nothing drawn)."""

OPEN_TRAIN = Phrasing(
    patterns={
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
            "rotate on the spot to face {object}",
            "without moving, turn toward {object}",
            "stay where you are and turn to look at {object}",
            "turn around in place so that you face {object}",
        ),
        "move": (
            "{go} toward {object} and {stop} {distance} from it",
            "approach {object} and {stop} when you are {distance} away from it",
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
            "{go} {direction} on a slope of {angle} from the horizontal, changing height by {distance}",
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
    },
    synonyms={
        "go": ("fly", "go", "move", "head"),
        "face": ("face", "turn to face", "look at"),
        "stop": ("stop", "halt"),
        "stopping": ("stopping", "halting"),
        "beyond": ("continue beyond it", "keep going past it", "carry on beyond it"),
    },
    directions={**_FIXED_DIRECTIONS, "up": ("up", "upward"), "down": ("down", "downward"),
                "counterclockwise": ("counterclockwise", "counter-clockwise")},
    sides=_IDENTITY_SIDES,
    distance_units=(("meters", 0.8), ("m", 0.2)),
    angle_units=(("degrees", 1.0),),
    lead_ins=("please, ", "now, ", "okay, ", "next, ", "alright, "),
    lead_in_prob=0.3,
    connectives=(", then ", " and then ", ", after that ", ". Then ", ", and then ", ". After that, ", ", next "),
)
"""The train half of the Open grammar: style ``"open"``."""

OPEN_HELDOUT = Phrasing(
    patterns={
        "approach": (
            "{travel} to {object}'s {side} flank and {aim} it",
            "reach the {side} flank of {object} and {aim} it",
            "finish at the {side} flank of {object}, with the camera aimed at it",
            "settle beside {object} at its {side} flank and {aim} it",
        ),
        "retreat": (
            "withdraw to a greater distance from {object}",
            "increase your distance from {object}",
            "put some distance between you and {object}",
            "{travel} outward, widening the gap to {object}",
        ),
        "pass": (
            "skirt {object}'s {side} flank and {onward}",
            "{travel} alongside {object}'s {side} flank and {onward}",
            "bypass {object} via its {side} flank and {onward}",
            "slip by {object} on its {side} flank and {onward}",
        ),
        "land": (
            "settle onto the terrain at {object}'s {side} flank",
            "bring the drone to rest on the terrain by the {side} flank of {object}",
            "{travel} to the {side} flank of {object} and settle on the terrain",
            "lower the drone onto the terrain beside {object}, at its {side} flank",
        ),
        "turn": (
            "pivot until the camera is aimed at {object}",
            "swivel to {aim} {object}",
            "staying put, swing round until {object} is centred in the image",
            "hover and pivot until {object} is centred in the image",
        ),
        "move": (
            "{travel} nearer to {object} and {pause} {distance} short of it",
            "come to {distance} from {object} and {pause}",
            "{travel} nearer {object}, finishing {distance} short of it",
            "draw near {object} but remain {distance} short of it",
        ),
        "shift": (
            "{travel} {distance} on a bearing {angle} {direction} of your nose, but do not swivel",
            "holding your orientation, {travel} {distance} on a course {angle} {direction} of your nose",
            "drift {distance} on a bearing {angle} {direction} of your nose, nose fixed",
            "sidestep {distance} at a bearing {angle} {direction} of your nose, not swivelling",
        ),
        "rotate": (
            "pivot {angle} {direction} while hovering",
            "staying put, swivel {direction} through {angle}",
            "hover and swing {angle} {direction}",
            "alter your orientation by {angle}, pivoting {direction}",
        ),
        "surround": (
            "orbit {object} {direction}, {radius} out from it, until you reach its opposite flank",
            "trace an arc {direction} about {object}, {radius} out from it, ending on its opposite flank",
            "swing {direction} about {object} to its opposite flank at a distance of {radius}",
            "with {object} {radius} from you, orbit it {direction} until you reach its opposite flank",
        ),
        "ascend_descend": (
            "{travel} {direction} by {distance} on a course {angle} from level flight",
            "finish {distance} {direction} than you started, on a course {angle} from level flight",
            "with a flight angle of {angle} from level, get {distance} {direction}",
            "alter your altitude by {distance}, ending {direction} than you started, {angle} from level flight",
        ),
        "forward": (
            "{travel} onward for {distance}",
            "push on for {distance}",
            "{travel} {distance} nose first",
            "press on for {distance}",
        ),
        "yaw": (
            "swing {direction} through {angle}",
            "alter your orientation by {angle}, pivoting {direction}",
            "hover and pivot {angle}, nose swinging {direction}",
            "swivel through {angle} with your nose swinging {direction}",
        ),
        "vertical": (
            "hover {distance} {direction} than at present",
            "{travel} {direction}, {distance} in all",
            "alter your altitude by {distance}, ending {direction}",
            "finish {distance} {direction} than you started",
        ),
        "lateral": (
            "sidestep {direction} for {distance}",
            "drift {direction} by {distance}, nose fixed",
            "{travel} {distance} to your {direction}, no swivelling",
            "edge {distance} to your {direction}, nose fixed",
        ),
    },
    synonyms={
        "travel": ("travel", "proceed", "cruise"),
        "aim": ("aim the camera at", "direct the camera at", "fix your gaze on"),
        "pause": ("pause", "hold"),
        "onward": ("press on once clear of it", "proceed onward", "cruise on further"),
    },
    directions={"left": ("left",), "right": ("right",), "up": ("higher",), "down": ("lower",),
                "clockwise": ("clockwise",), "counterclockwise": ("anticlockwise",)},
    sides={"front": "near", "back": "far", "left": "left", "right": "right"},
    distance_units=(("metres", 1.0),),
    angle_units=(("deg", 1.0),),
    lead_ins=("hey, ", "well, ", "listen, "),
    lead_in_prob=0.3,
    connectives=("; afterwards, ", ". Afterwards, ", ", and afterwards ", ", once done, ",
                 "; subsequently, ", ". Subsequently, "),
)
"""The held-out half of the Open grammar: style ``"heldout"``, for evaluation only."""

PHRASINGS: dict[str, Phrasing] = {"fixed": FIXED, "open": OPEN_TRAIN, "heldout": OPEN_HELDOUT}
"""Built-in style -> its phrasing."""
HELDOUT_STYLES = ("heldout",)
"""Styles that training must never see."""
STYLES = ("fixed", "open", "heldout", "mixed")
"""Built-in styles; any other source is a user file."""
OPEN_PATTERNS = OPEN_TRAIN.patterns
"""The train half's patterns (before :data:`PHRASING_VERSION` 2 these were all of Open)."""
DIRECTION_PHRASES = OPEN_TRAIN.directions
"""Raw direction -> how the train half may read it (Fixed and user files use the raw value)."""

SHARED_FUNCTION_WORDS = frozenset({
    "the", "a", "of", "to", "and", "it", "its", "on", "at", "by", "for", "from", "in", "is", "with", "you", "your",
    "s",
})
"""Function words both halves (and Fixed) write: a sentence cannot do without them."""
SHARED_SLOT_WORDS = frozenset({"left", "right", "clockwise"})
"""Slot values both halves write: no second ordinary spelling (see the module docstring)."""
SHARED_WORDS = SHARED_FUNCTION_WORDS | SHARED_SLOT_WORDS
"""Every word the held-out half shares with Fixed or the train half (object phrases and digits aside)."""

_MIXED_OPEN_PROB = 0.5
_NUMBER_SLOTS = ("distance", "radius", "angle")
_WORD_RE = re.compile(r"[^\W\d_]+")


def format_number(value: float) -> str:
    """``value`` with at most two decimals and no trailing zeros: 3.5 -> "3.5", 90.0 -> "90"."""
    return f"{value:.2f}".rstrip("0").rstrip(".")


def format_quantity(value: float, unit: str) -> str:
    """``value`` followed by ``unit`` (a key of :data:`UNITS`), singular for 1."""
    singular, plural = UNITS[unit]
    text = format_number(value)
    return f"{text} {singular if text == '1' else plural}"


def check_training_source(source: str | os.PathLike | None, where: str) -> None:
    """Refuse a held-out style as training data (the phrasing protocol of the module docstring).

    :param source: an instruction source (None: the caller's default, allowed).
    :param where: what named it, for the message (``"SFT instructions"``, ``"--instructions"`` ...).
    :raises ValueError: ``source`` is one of :data:`HELDOUT_STYLES`.
    """
    if source is not None and str(source) in HELDOUT_STYLES:
        raise ValueError(
            f"{where}={str(source)!r} is the held-out phrasing style: it is for evaluation only, so that "
            "held-out scores measure wording a policy never trained on; train on 'fixed', 'open', 'mixed' "
            "or a file of user templates"
        )


def style_words(style: str) -> frozenset[str]:
    """Every word a built-in style can write, besides object noun phrases and numbers (lowercase
    runs of letters, as the tokenizer splits them: ``counter-clockwise`` -> counter, clockwise).

    :param style: ``"fixed"``, ``"open"``, ``"heldout"`` or ``"mixed"`` (Fixed and Open together).
    """
    if style == "mixed":
        return style_words("fixed") | style_words("open")
    if style not in PHRASINGS:
        raise ValueError(f"style={style!r} is not a built-in style; valid: {', '.join(PHRASINGS)}, mixed")
    p = PHRASINGS[style]
    texts = [literal for patterns in p.patterns.values() for pattern in patterns
             for literal, _, _, _ in string.Formatter().parse(pattern)]
    texts += [*(s for group in p.synonyms.values() for s in group), *(d for ds in p.directions.values() for d in ds),
              *p.sides.values(), *p.lead_ins, *p.connectives,
              *(s for unit, _ in p.distance_units + p.angle_units for s in UNITS[unit])]
    return frozenset(w for text in texts for w in _WORD_RE.findall(text.lower()))


class InstructionGrammar:
    """Renders task slots as instructions in one phrasing style.

    :param source: a built-in style (``"fixed"``, ``"open"``, ``"heldout"``, ``"mixed"``: see the
        module docstring) or a path to a YAML / JSON file of user templates,
        ``{class_id: [template, ...]}``. User templates must use every slot of their class and no other
        (e.g. ``"Head to the {side} of {object}, face it"``); classes the file leaves out keep the
        built-in Fixed template. A bad file raises ``ValueError`` naming the file, class, template and
        slot at fault.

    ``rng`` draws (the paraphrase, template, synonyms) depend on the style, so give rendering its own
    generator, seeded per episode, to keep the rest of an episode independent of the style.
    """

    def __init__(self, source: str | os.PathLike = "fixed") -> None:
        self.source = str(source)
        self.path: Path | None = None
        self.user_templates: dict[str, tuple[str, ...]] = {}
        if self.source in STYLES:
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
        :param rng: draws the paraphrase; needed by every style but ``"fixed"``.
        """
        return self.render_sequence([(class_id, slots)], rng)

    def render_sequence(
        self, steps: Sequence[tuple[str, Mapping]], rng: np.random.Generator | None = None
    ) -> str:
        """One instruction composing ``steps`` in order, ``[(class_id, slots), ...]`` (1 or more).

        Fixed: "Fly forward 2.5 meters, then turn left 90 degrees." Open styles draw a connective per
        junction (", then", "and then", "; afterwards," ...).
        """
        if len(steps) == 0:
            raise ValueError("render_sequence needs at least one (class_id, slots) step")
        if self.style != "fixed" and rng is None:
            raise ValueError(f"{self!r} draws phrasings and needs an rng (np.random.Generator)")
        style = self.style
        if style == "mixed":
            style = "open" if rng.random() < _MIXED_OPEN_PROB else "fixed"
        drawn = style in ("open", "heldout")
        phrasing = PHRASINGS.get(style, FIXED)
        units = (_draw(phrasing.distance_units, rng), _draw(phrasing.angle_units, rng))
        phrases = [self._phrase(class_id, slots, phrasing, units, rng, drawn) for class_id, slots in steps]
        text = phrases[0]
        for phrase in phrases[1:]:
            text += (str(rng.choice(phrasing.connectives)) if drawn else phrasing.connectives[0]) + phrase
        if drawn and rng.random() < phrasing.lead_in_prob:
            text = str(rng.choice(phrasing.lead_ins)) + text
        return _capitalise(text) + "."

    def _phrase(self, class_id: str, slots: Mapping, phrasing: Phrasing, units: tuple[str, str], rng,
                drawn: bool) -> str:
        """One step's text: lowercase start, no final punctuation; ``drawn``: a paraphrase from ``rng``."""
        values = _check_slots(class_id, slots)
        rendered = {}
        for name, value in values.items():
            if name in ("distance", "radius"):
                rendered[name] = format_quantity(value, units[0])
            elif name == "angle":
                rendered[name] = format_quantity(value, units[1])
            elif name == "direction":
                options = phrasing.directions[value]
                rendered[name] = str(rng.choice(options)) if drawn else options[0]
            elif name == "side":
                rendered[name] = phrasing.sides[value]
            else:
                rendered[name] = value
        if drawn:
            pattern = str(rng.choice(phrasing.patterns[class_id]))
            for field in _fields(pattern):
                if field not in rendered:
                    rendered[field] = str(rng.choice(phrasing.synonyms[field]))
        elif class_id in self.user_templates:
            templates = self.user_templates[class_id]
            pattern = templates[int(rng.integers(len(templates)))] if len(templates) > 1 else templates[0]
        else:
            pattern = FIXED_TEMPLATES[class_id]
        return _decapitalise(pattern.format(**rendered).strip().rstrip(".!?").strip())


def _draw(choices: tuple[tuple[str, float], ...], rng) -> str:
    """One unit name of ``(unit, probability)`` pairs; a single choice draws nothing."""
    if len(choices) == 1:
        return choices[0][0]
    names, probs = zip(*choices)
    return str(rng.choice(list(names), p=list(probs)))


def load_user_templates(path: str | os.PathLike) -> dict[str, tuple[str, ...]]:
    """Read and validate a user instruction file (``.json``: JSON; anything else: YAML).

    :return: class id -> templates, for the classes the file lists.
    :raises ValueError: (one line) unreadable or unparsable file, unknown class, empty or non-list entry,
        non-string template, bad braces, a slot the class does not have, a missing slot.
    """
    path = Path(path)
    if not path.is_file():
        raise ValueError(
            f"instruction source {str(path)!r} is neither a built-in style ({', '.join(STYLES)}) nor an "
            "existing YAML/JSON file"
        )
    is_json = path.suffix.lower() == ".json"
    try:
        text = path.read_text(encoding="utf-8")
        data = json.loads(text) if is_json else yaml.safe_load(text)
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not UTF-8 text ({exc.reason} at byte {exc.start})") from exc
    except OSError as exc:
        raise ValueError(f"{path}: cannot be read ({exc.strerror})") from exc
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise ValueError(f"{path}: not valid {'JSON' if is_json else 'YAML'}: {_parse_error(exc)}") from exc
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


def _parse_error(exc: Exception) -> str:
    """A JSON or YAML parse error in one line: where it is and what is wrong (PyYAML's own text spans
    several lines and quotes the file)."""
    if isinstance(exc, json.JSONDecodeError):
        return f"line {exc.lineno}, column {exc.colno}: {exc.msg}"
    mark = getattr(exc, "problem_mark", None)
    problem = getattr(exc, "problem", None) or getattr(exc, "context", None) or type(exc).__name__
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
    return where + " ".join(str(problem).split())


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
