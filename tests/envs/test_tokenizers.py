"""Named instruction tokenizers and the instruction space that records which one made the ids."""

import pickle

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env

import sb3_worldvln  # noqa: F401  (registers the env ids)
from sb3_worldvln.envs import EnvConfig, text
from sb3_worldvln.envs.spaces import InstructionIds, instruction_tokenizer, observation_space


def test_names_aliases_and_bad_names():
    assert text.get_tokenizer("hashed").name == text.get_tokenizer("hashed-v1").name == "hashed-v1"
    assert text.get_tokenizer("glove").name == text.get_tokenizer("glove-v1").name == "glove-v1"
    with pytest.raises(ValueError, match=r"tokenizer='bert' is not one of \['glove', 'glove-v1', 'hashed'"):
        text.get_tokenizer("bert")
    with pytest.raises(ValueError, match="tokenizer='bert'"):
        EnvConfig(tokenizer="bert")


def test_hashed_tokenizer_is_the_old_tokenize():
    sentence = "Fly 3.5 m to the left of the red car, then turn 90 degrees."
    ids = text.get_tokenizer("hashed", 4096).encode(sentence, 48)
    assert ids.tolist() == text.tokenize(sentence, 48, 4096).tolist()
    assert ids[1] == text.DIGIT_IDS[3] and ids[0] == text.word_id("fly", 4096)
    assert text.get_tokenizer("hashed").unknown_words("fly zorblax") == []  # any word hashes somewhere


def test_glove_vocabulary_ids_and_unknown_words():
    glove = text.get_tokenizer("glove")
    assert glove.vocab_size == text.NUM_RESERVED + 50_018
    ids = glove.encode("Fly anticlockwise 12.5 metres past the zorblax.", 16)
    words = ["fly", "anticlockwise", "metres", "past", "the"]
    assert all(glove.ids[w] >= text.NUM_RESERVED for w in words)
    assert ids[:9].tolist() == [glove.ids["fly"], glove.ids["anticlockwise"], text.DIGIT_IDS[1], text.DIGIT_IDS[2],
                                text.DECIMAL_POINT_ID, text.DIGIT_IDS[5], glove.ids["metres"], glove.ids["past"],
                                glove.ids["the"]]
    assert ids[9] == text.UNK_ID and ids[10] == text.PERIOD_ID and not ids[11:].any()
    assert glove.unknown_words("Fly past the zorblax and the zorblax, then qwxv.") == ["zorblax", "qwxv"]


def test_instruction_space_equality_names_the_tokenizer_and_survives_pickling():
    hashed, glove = InstructionIds(4096, 48, "hashed"), InstructionIds(50050, 48, "glove")
    plain = spaces.Box(0, 4095, (48,), np.int64)  # a zip saved before tokenizers had names
    assert hashed == plain and plain == hashed and instruction_tokenizer(plain) == "hashed-v1"
    assert InstructionIds(4096, 48, "glove-v1") != hashed and hashed != InstructionIds(4096, 48, "glove-v1")
    assert pickle.loads(pickle.dumps(glove)).tokenizer == "glove-v1"
    assert "tokenizer='glove-v1'" in repr(glove)
    space = observation_space(EnvConfig(height=16, width=16, tokenizer="glove"))
    assert space["instruction"] == glove and space["instruction"].high.max() == 50049


def test_glove_env_passes_the_checkers_and_emits_vocabulary_ids():
    env = gym.make("worldvln/UAVFlow-v0", height=16, width=16, context_frames=4, segment_len=4, tokenizer="glove")
    check_env(env.unwrapped, warn=False)
    gym_check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=0, options={"episode_id": 5})
    glove = text.get_tokenizer("glove")
    assert obs["instruction"].tolist() == glove.encode(info["instruction_text"], 48).tolist()
    assert obs["instruction"].max() >= text.NUM_RESERVED and text.UNK_ID not in obs["instruction"]


def test_highway_envs_take_the_tokenizer_too():
    env = gym.make("worldvln/HighwayInstruct-v0", height=32, width=32, context_frames=4, segment_len=4,
                   tokenizer="glove")
    assert env.observation_space["instruction"].tokenizer == "glove-v1"
    obs, info = env.reset(seed=0)
    glove = text.get_tokenizer("glove")
    assert obs["instruction"].tolist() == glove.encode(env.unwrapped.instruction_text, 48).tolist()
    with pytest.raises(ValueError, match="tokenizer='bert'"):
        gym.make("worldvln/HighwayInstruct-v0", tokenizer="bert")
