"""The phrasing protocol: the held-out phrasings share no wording or sentence pattern with Fixed or
the train phrasings, and stage 1 and GRPO never train on them (checked on the ids they train on)."""

import re
import string

import numpy as np
import pytest
from stable_baselines3.common.callbacks import BaseCallback

from sb3_worldvln.envs import highway
from sb3_worldvln.envs import instructions as ins
from sb3_worldvln.envs.config import EnvConfig
from sb3_worldvln.envs.core import SimulatorCore
from sb3_worldvln.envs.procgen import INDOOR_KINDS, OUTDOOR_KINDS
from sb3_worldvln.envs.scene import COLOURS
from sb3_worldvln.envs.text import tokenize
from sb3_worldvln.envs.vec_env import AerialVLNVecEnv
from sb3_worldvln.grpo import GRPO
from sb3_worldvln.sft import DemoData, collect_demonstrations

ENV = dict(height=16, width=16, context_frames=2, segment_len=2, max_segments=2)
OBJECT_WORDS = frozenset({"the", *COLOURS, *(w for kind in OUTDOOR_KINDS + INDOOR_KINDS for w in kind.split())})
TRAIN_WORDS = ins.style_words("fixed") | ins.style_words("open")
HELDOUT_ONLY = ins.style_words("heldout") - TRAIN_WORDS - OBJECT_WORDS
HELDOUT_REFUSED = "is the held-out phrasing style: it is for evaluation only"


def _words(text: str) -> set[str]:
    return set(re.findall(r"[^\W\d_]+", text.lower()))


def _ids(words, vocab_size: int) -> set[int]:
    """The tokenizer's id of each word (a lone word's first id)."""
    return {int(tokenize(w, 4, vocab_size)[0]) for w in words}


def _heldout_ids(vocab_size: int = EnvConfig.vocab_size) -> set[int]:
    return _ids(HELDOUT_ONLY, vocab_size)


# ----------------------------------------------------------------------------------------- grammar


def test_heldout_words_meet_fixed_and_train_only_in_the_listed_shared_words():
    assert ins.style_words("heldout") & TRAIN_WORDS == ins.SHARED_WORDS
    assert ins.SHARED_WORDS == ins.SHARED_FUNCTION_WORDS | ins.SHARED_SLOT_WORDS
    assert {d for values in ins.DIRECTIONS.values() for d in values} | set(ins.SIDES) >= ins.SHARED_SLOT_WORDS
    assert not HELDOUT_ONLY & OBJECT_WORDS
    # The examples the protocol names: new synonyms, not a reshuffle of the train ones.
    assert {"travel", "proceed", "cruise", "metres", "deg", "anticlockwise", "higher", "lower"} <= HELDOUT_ONLY
    assert {"fly", "meters", "degrees", "counterclockwise", "up", "down"} <= TRAIN_WORDS - ins.style_words("heldout")
    assert len(HELDOUT_ONLY) >= 80


def _skeleton(pattern: str) -> str:
    """A pattern with every word but the shared ones, and every synonym field, blanked."""
    tokens = []
    for literal, field, _, _ in string.Formatter().parse(pattern):
        tokens += [w if w in ins.SHARED_WORDS else "_" for w in re.findall(r"[^\W\d_]+", literal.lower())]
        if field:
            tokens.append("{" + field + "}" if field in {s for slots in ins.CLASS_SLOTS.values() for s in slots}
                          else "_")
    return " ".join(tokens)


def test_no_heldout_sentence_pattern_repeats_a_fixed_or_train_one():
    train = {_skeleton(p) for c in ins.CLASS_SLOTS for p in (*ins.OPEN_TRAIN.patterns[c], ins.FIXED_TEMPLATES[c])}
    heldout = {_skeleton(p): p for patterns in ins.OPEN_HELDOUT.patterns.values() for p in patterns}
    assert not set(heldout) & train, [heldout[s] for s in set(heldout) & train]
    assert _skeleton("withdraw from {object}") in train  # the check sees a verb swapped into a train pattern
    for a, b in ((ins.OPEN_TRAIN, ins.OPEN_HELDOUT), (ins.FIXED, ins.OPEN_HELDOUT)):
        assert not set(a.connectives) & set(b.connectives) and not set(a.lead_ins) & set(b.lead_ins)


@pytest.mark.parametrize("style", ["open", "heldout"])
def test_style_words_cover_every_rendered_word(style):
    grammar, rng = ins.InstructionGrammar(style), np.random.default_rng(0)
    for class_id, slot_names in ins.CLASS_SLOTS.items():
        for _ in range(40):
            slots = {"object": "the red landing pad", "distance": 2.5, "radius": 3.0, "angle": 45.0}
            slots = {n: slots.get(n) for n in slot_names}
            if "side" in slots:
                slots["side"] = str(rng.choice(ins.SIDES_BY_CLASS[class_id]))
            if "direction" in slots:
                slots["direction"] = str(rng.choice(ins.DIRECTIONS[class_id]))
            steps = [(class_id, slots), ("forward", {"distance": 1.0})]
            assert _words(grammar.render_sequence(steps, rng)) <= ins.style_words(style) | OBJECT_WORDS


@pytest.mark.parametrize("vocab_size", [EnvConfig.vocab_size, 16384])
def test_no_heldout_word_hashes_onto_a_trained_word(vocab_size):
    assert not _heldout_ids(vocab_size) & _ids(TRAIN_WORDS | OBJECT_WORDS, vocab_size)


def test_highway_heldout_phrases_share_only_function_words_sides_and_objects():
    def literal_words(phrases):
        return {w for p in phrases for lit, _, _, _ in string.Formatter().parse(p) for w in _words(lit)}

    train = literal_words(p for ps in highway.HIGHWAY_PHRASES.values() for p in ps)
    heldout = literal_words(p for ps in highway.HIGHWAY_HELDOUT_PHRASES.values() for p in ps)
    assert train & heldout == {"a", "at", "by", "on", "the", "to", "left", "right", "car", "lane"}
    assert literal_words(highway.PARKING_PHRASES) & literal_words(highway.PARKING_HELDOUT_PHRASES) == {
        "of", "on", "the"}
    assert set(highway.HIGHWAY_HELDOUT_PHRASES) == set(highway.HIGHWAY_PHRASES)


# -------------------------------------------------------------------------------- training data


def _instruction_ids(core: SimulatorCore, style: str, episode_ids) -> np.ndarray:
    rows = []
    for episode_id in episode_ids:
        core.reset_slots([0], [np.random.default_rng(0)], [{"episode_id": int(episode_id), "instructions": style}])
        rows.append(core.observations()["instruction"][0])
    return np.stack(rows)


@pytest.mark.parametrize("suite", ["uavflow", "indoor"])
def test_stage1_demonstrations_hold_no_heldout_word(tmp_path, suite):
    heldout = _heldout_ids()
    # The check can fail: held-out instructions of the same episodes do hold those ids.
    core = SimulatorCore(EnvConfig.from_kwargs(suite=suite, **ENV), 1)
    assert heldout & set(_instruction_ids(core, "heldout", range(8)).ravel().tolist())
    open_only = _ids(ins.style_words("open"), EnvConfig.vocab_size) - _ids(ins.style_words("fixed") | OBJECT_WORDS,
                                                                         EnvConfig.vocab_size)
    for style in ("fixed", "mixed"):  # the default and the Fixed + train-phrasings mix
        folder = tmp_path / style
        collect_demonstrations(suite, folder, 16, n_envs=4, progress=False, instructions=style, **ENV)
        ids = set(DemoData(folder).instruction.ravel().tolist())
        assert not ids & heldout, style
        assert bool(ids & open_only) == (style == "mixed")  # mixed does draw the train phrasings


def test_grpo_rollouts_hold_no_heldout_word():
    class Ids(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.ids: set[int] = set()

        def _on_step(self) -> bool:
            return True

        def _on_rollout_end(self) -> None:
            buffer = self.model.rollout_buffer
            self.ids |= set(buffer.observations["instruction"][buffer.valid].ravel().tolist())

    env = AerialVLNVecEnv(4, **ENV)
    model = GRPO("MultiInputPolicy", env, group_size=2, n_steps=1, n_rounds=4, batch_size=16, n_epochs=1,
                 reset_options={"instructions": "mixed"}, policy_kwargs=dict(net_arch=[8]), seed=0)
    ids = Ids()
    model.learn(48, callback=ids)
    assert len(ids.ids) > 40  # many episodes' words
    assert not ids.ids & _heldout_ids()


# ---------------------------------------------------------------------------------------- refusals


def test_training_entry_points_refuse_heldout_and_evaluation_accepts_it(tmp_path):
    from sb3_worldvln.evaluation import HoverPolicy, evaluate
    from sb3_worldvln.experiments.compare import CompareConfig

    with pytest.raises(ValueError, match=HELDOUT_REFUSED):
        collect_demonstrations("uavflow", tmp_path / "d", 2, progress=False, instructions="heldout", **ENV)
    assert not (tmp_path / "d").exists()
    with pytest.raises(ValueError, match=r"GRPO reset_options\['instructions'\]='heldout' " + HELDOUT_REFUSED):
        GRPO("MultiInputPolicy", AerialVLNVecEnv(2, **ENV), group_size=2, reset_options={"instructions": "heldout"})
    with pytest.raises(ValueError, match="GRPO's env instructions='heldout' " + HELDOUT_REFUSED):
        GRPO("MultiInputPolicy", AerialVLNVecEnv(2, instructions="heldout", **ENV), group_size=2)
    with pytest.raises(ValueError, match="instructions='heldout' " + HELDOUT_REFUSED):
        CompareConfig(instructions="heldout")
    assert CompareConfig(instructions="mixed", eval_instructions="heldout").eval_instructions == "heldout"
    with pytest.raises(ValueError, match="'poetry' is neither a built-in style"):
        CompareConfig(eval_instructions="poetry")
    summary = evaluate(HoverPolicy(), "indoor", "val", "heldout", episodes=2, progress=False, **ENV).summary()
    assert summary["instructions"] == "heldout" and summary["episodes"] == 2


def test_sft_cli_refuses_heldout_before_collecting(tmp_path, capsys):
    from sb3_worldvln.cli import main

    assert main(["sft", "--out", str(tmp_path / "run"), "--instructions", "heldout", "--episodes", "2"]) == 2
    assert "--instructions='heldout' " + HELDOUT_REFUSED in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("turn: [Face {object}\n")
    assert main(["sft", "--out", str(tmp_path / "run"), "--instructions", str(bad), "--episodes", "2"]) == 2
    assert re.search(r"sft: error: .*bad\.yaml: not valid YAML: line \d+, column \d+", capsys.readouterr().err)
    assert not (tmp_path / "run").exists()


def test_old_open_demonstrations_are_refused(tmp_path):
    import json

    collect_demonstrations("uavflow", tmp_path, 2, n_envs=2, progress=False, instructions="mixed", **ENV)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    assert manifest["phrasing_version"] == ins.PHRASING_VERSION
    del manifest["phrasing_version"]  # as written before the train/held-out split
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="from before the train/held-out split"):
        collect_demonstrations("uavflow", tmp_path, 2, n_envs=2, progress=False, instructions="mixed", **ENV)


def test_single_envs_expose_their_style_and_highway_resets_heldout():
    from stable_baselines3.common.vec_env import DummyVecEnv

    from sb3_worldvln.envs.aerial_vln import AerialVLNEnv

    with pytest.raises(ValueError, match="GRPO's env instructions='heldout'"):
        GRPO("MultiInputPolicy", DummyVecEnv([lambda: AerialVLNEnv(instructions="heldout", **ENV)] * 2), group_size=2)
    env = highway.HighwayInstructEnv(classes=["exit"], instructions="heldout")
    texts = {env.reset(options={"episode_id": i})[1]["instruction_text"] for i in range(6)}
    env.close()
    assert texts <= set(highway.HIGHWAY_HELDOUT_PHRASES["exit"]) and len(texts) > 1
