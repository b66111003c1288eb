"""The GloVe table shipped with the model, the pretrained text embedding, and unknown-word reporting."""

import hashlib
from pathlib import Path

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO

import sb3_worldvln.model.text as model_text
from sb3_worldvln.env_util import make_vec_env
from sb3_worldvln.envs import text
from sb3_worldvln.model.config import make_config
from sb3_worldvln.model.text import PretrainedEmbedding, TextEncoder, pretrained_table
from sb3_worldvln.policy import WorldVLNPolicy
from sb3_worldvln.vocabulary import template_texts, unknown_words, warn_unknown_words

TABLE = Path(model_text.__file__).parent / "data" / "glove_6b_50d.npy"
ENV_KWARGS = dict(height=16, width=16, context_frames=4, segment_len=4)


def _glove_config(**kw):
    return make_config("tiny", tokenizer="glove-v1", vocab_size=text.get_tokenizer("glove").vocab_size, **kw)


def test_shipped_table_is_the_pinned_glove_release():
    assert hashlib.sha256(TABLE.read_bytes()).hexdigest() == model_text.PRETRAINED_TABLES["glove"][1]
    raw = np.load(TABLE)
    glove = text.get_tokenizer("glove")
    assert raw.shape == (glove.vocab_size, 50) and raw.dtype == np.float16
    # The first line of Stanford's glove.6B.50d.txt: "the 0.418 0.24968 -0.41242 0.1217 0.34527 ...".
    np.testing.assert_allclose(raw[glove.ids["the"], :5], [0.418, 0.24968, -0.41242, 0.1217, 0.34527], atol=1e-3)
    assert not raw[text.PAD_ID].any() and not raw[text.UNK_ID].any() and raw[text.DIGIT_IDS[7]].any()


def test_glove_neighbours_put_synonyms_closer_than_unrelated_words():
    table, ids = pretrained_table("glove").numpy(), text.get_tokenizer("glove").ids

    def cos(a, b):
        u, v = table[ids[a]], table[ids[b]]
        return float(u @ v / np.linalg.norm(u) / np.linalg.norm(v))

    for word, synonym, unrelated in (("metres", "meters", "sofa"), ("anticlockwise", "counterclockwise", "car"),
                                     ("travel", "fly", "cabinet"), ("ascend", "climb", "red")):
        assert cos(word, synonym) > cos(word, unrelated) + 0.2, (word, synonym, unrelated)


def test_pretrained_embedding_is_frozen_or_finetuned_at_the_scaled_rate():
    table = torch.randn(40, 6)
    frozen = PretrainedEmbedding(table, 8, num_reserved=4)
    assert frozen.offset is None and "table" not in dict(frozen.named_parameters())
    assert "table" not in frozen.state_dict()  # rebuilt from package data, not saved in every zip
    tuned = PretrainedEmbedding(table, 8, num_reserved=4, finetune_scale=0.1)
    optimizer = torch.optim.Adam([tuned.offset], lr=0.01)
    tuned(torch.tensor([[5, 6]])).sum().backward()
    optimizer.step()
    moved = (tuned.table + tuned.finetune_scale * tuned.offset).detach() - table
    np.testing.assert_allclose(moved[5:7].abs().numpy(), 0.001, rtol=1e-3)  # Adam's step, times 0.1
    assert not moved[7:].any()
    # Reserved ids (digits, punctuation) get a trained embedding on top of their GloVe vector.
    x = frozen(torch.tensor([[2, 30]]))
    expected_reserved = frozen.project(table[2]) + frozen.reserved.weight[2]
    torch.testing.assert_close(x[0, 0], expected_reserved)
    torch.testing.assert_close(x[0, 1], frozen.project(table[30]))


def test_config_resolves_auto_and_refuses_a_table_for_other_ids():
    assert _glove_config().text_embedding == "glove"
    assert make_config("tiny").text_embedding == "learned"
    assert _glove_config(text_embedding="learned").text_embedding == "learned"
    with pytest.raises(ValueError, match="reads ids of tokenizer 'glove-v1', but the env's instructions come from "
                                         "'hashed-v1': make the env with tokenizer='glove'"):
        make_config("tiny", text_embedding="glove")
    with pytest.raises(ValueError, match="text_finetune_scale=-1"):
        _glove_config(text_finetune_scale=-1)


def test_trained_ids_record_what_training_showed_and_old_state_dicts_load():
    encoder = TextEncoder(make_config("tiny"))
    encoder.eval()
    encoder(torch.tensor([[40, 41, 0]]))
    assert not encoder.trained_ids.any()  # evaluation teaches nothing
    encoder.train()
    encoder(torch.tensor([[40, 41, 0]]))
    assert encoder.known_ids(torch.tensor([40, 41, 42])).tolist() == [True, True, False]
    state = {k: v for k, v in encoder.state_dict().items() if k != "trained_ids"}
    fresh = TextEncoder(make_config("tiny"))
    fresh.load_state_dict(state)  # strict: a zip saved before the buffer existed
    assert fresh.trained_ids.all()


def test_policy_with_glove_trains_round_trips_and_names_unknown_words(tmp_path, capsys):
    env = make_vec_env("worldvln/UAVFlow-v0", n_envs=2, seed=0, env_kwargs={**ENV_KWARGS, "tokenizer": "glove"})
    model = PPO(WorldVLNPolicy, env, n_steps=2, batch_size=4, n_epochs=1, seed=0, policy_kwargs=dict(preset="tiny"))
    assert isinstance(model.policy.extractor.text_encoder.embedding, PretrainedEmbedding)
    model.learn(4)
    model.save(tmp_path / "glove.zip")
    loaded = PPO.load(tmp_path / "glove.zip", env=env)
    obs = env.reset()
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
    assert unknown_words(loaded.policy, ["Glide anticlockwise past the zorblax"]) == ["zorblax"]
    assert warn_unknown_words(loaded, ["zorblax qwxv"], "--instruction") == ["zorblax", "qwxv"]
    assert "does not know these words of --instruction: zorblax, qwxv" in capsys.readouterr().err
    hashed_env = make_vec_env("worldvln/UAVFlow-v0", n_envs=2, seed=0, env_kwargs=ENV_KWARGS)
    with pytest.raises(ValueError, match="tokenizer='glove-v1'.*tokenizer='hashed-v1'"):
        PPO.load(tmp_path / "glove.zip", env=hashed_env)


def test_hashed_policy_knows_only_the_words_it_trained_on(tmp_path):
    env = make_vec_env("worldvln/UAVFlow-v0", n_envs=2, seed=0, env_kwargs=ENV_KWARGS)
    model = PPO(WorldVLNPolicy, env, n_steps=2, batch_size=4, n_epochs=1, seed=0, policy_kwargs=dict(preset="tiny"))
    assert unknown_words(model.policy, ["fly forward"]) == ["fly", "forward"]  # untrained: knows nothing
    model.learn(4)
    trained_on = torch.as_tensor(model.rollout_buffer.observations["instruction"]).long().unique()
    assert model.policy.extractor.text_encoder.known_ids(trained_on).all()
    hashed = text.get_tokenizer("hashed")
    known = [w for w in ("fly", "the", "to", "of", "face") if hashed.word_ids([w])[0] in trained_on.tolist()]
    assert known and unknown_words(model.policy, ["zorblax " + " ".join(known)]) == ["zorblax"]
    templates = tmp_path / "mine.yaml"
    templates.write_text("retreat:\n  - 'Scram from {object}, zorblax!'\n")
    assert template_texts(templates) == ["Scram from , zorblax!"]
