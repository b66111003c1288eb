import re

import numpy as np
import pytest
import torch
from torch import nn

from sb3_worldvln.model.config import make_config
from sb3_worldvln.model.text import NUMBER_FEATURES, TextEncoder, number_features, number_values


def test_padding_is_masked_and_ignored():
    torch.manual_seed(0)
    enc = TextEncoder(make_config("tiny", instruction_len=8)).eval()
    ids = torch.tensor([[5, 9, 40, 0, 0, 0, 0, 0]])
    out, mask = enc(ids)
    assert out.shape == (1, 8, 32)
    assert mask.tolist() == [[True] * 3 + [False] * 5]
    assert torch.all(out[0, 3:] == 0)
    # Shorter padding, same words: the real tokens' outputs do not depend on the padding length.
    out_short, _ = enc(ids[:, :4])
    torch.testing.assert_close(out_short[0, :3], out[0, :3])
    # Float ids from an SB3 buffer give the same result.
    torch.testing.assert_close(enc(ids.float())[0], out)


def test_all_padding_is_finite():
    enc = TextEncoder(make_config("tiny", instruction_len=6))
    out, mask = enc(torch.zeros(2, 6, dtype=torch.long))
    assert torch.isfinite(out).all() and not mask.any()


def test_out_of_vocabulary_ids_raise():
    enc = TextEncoder(make_config("tiny", vocab_size=64))
    with pytest.raises(ValueError, match="instruction ids must be in \\[0, 64\\)"):
        enc(torch.tensor([[3, 64]]))


def test_load_pretrained_round_trip(tmp_path):
    config = make_config("tiny")
    a, b = TextEncoder(config), TextEncoder(config)
    torch.save(a.state_dict(), tmp_path / "text.pt")
    b.load_pretrained(tmp_path / "text.pt")
    ids = torch.tensor([[7, 8, 9, 0]])
    torch.testing.assert_close(a.eval()(ids)[0], b.eval()(ids)[0])
    with pytest.raises(FileNotFoundError):
        b.load_pretrained(tmp_path / "missing.pt")
    other = TextEncoder(make_config("tiny", text_width=64, text_heads=2))
    with pytest.raises(ValueError, match="not a TextEncoder state dict"):
        other.load_pretrained(tmp_path / "text.pt")


def _ids(*texts: str, length: int = 48) -> torch.Tensor:
    from sb3_worldvln.envs.text import tokenize

    return torch.from_numpy(np.stack([tokenize(t, length, 4096) for t in texts]))


def test_number_values_parse_digit_runs_like_python():
    texts = ["Rotate in place 60 degrees to the left.", "Fly 3.5 m, then 120 m up and 0.25 more.",
             "no numbers here", "7", "ascend 4096 metres"]
    values, in_number = number_values(_ids(*texts), 2, 12)
    for text, row, mask in zip(texts, values, in_number):
        numbers = [float(x) for x in re.findall(r"\d+(?:\.\d+)?", text)]
        # Every token of a number carries its value; runs are told apart by the words between them.
        got = [v for i, v in enumerate(row[mask].tolist()) if i == 0 or v != row[mask].tolist()[i - 1]]
        assert got == pytest.approx(numbers, rel=1e-6)
        assert torch.all(row[~mask] == 0)


def test_number_defaults_match_the_env_tokenizer():
    from sb3_worldvln.envs import text

    config = make_config("tiny")
    assert config.first_digit_id == text.DIGIT_IDS[0]
    assert list(text.DIGIT_IDS) == list(range(config.first_digit_id, config.first_digit_id + 10))
    assert config.decimal_point_id == text.DECIMAL_POINT_ID
    with pytest.raises(ValueError, match="decimal_point_id=5 is one of the digit ids"):
        make_config("tiny", decimal_point_id=5)


def test_number_embedding_starts_as_identity_and_separates_values():
    torch.manual_seed(0)
    plain = TextEncoder(make_config("tiny")).eval()
    torch.manual_seed(0)
    numeric = TextEncoder(make_config("tiny", number_embedding=True)).eval()
    numeric.load_state_dict({**numeric.state_dict(), **plain.state_dict()})
    ids = _ids("Rotate in place 60 degrees to the left.", "Rotate in place 65 degrees to the left.")
    # Zero-initialised output layer: a fresh number embedding changes nothing.
    torch.testing.assert_close(numeric(ids)[0], plain(ids)[0])
    # Once trained, the first digit of 60 and of 65 enters the transformer differently: the whole
    # value is embedded on every digit, not the digit alone (without it the two inputs are equal).
    nn.init.normal_(numeric.number[-1].weight)
    first_digit = 3  # rotate in place 6 ...
    assert ids[0, first_digit] == ids[1, first_digit]
    for encoder, differs in ((plain, False), (numeric, True)):
        inputs = []
        hook = encoder.blocks[0].register_forward_pre_hook(lambda module, args, seen=inputs: seen.append(args[0]))
        encoder(ids)
        hook.remove()
        assert torch.allclose(inputs[0][0, first_digit], inputs[0][1, first_digit]) is not differs
        assert torch.allclose(inputs[0][0, :first_digit], inputs[0][1, :first_digit])
    features = number_features(torch.tensor([60.0, 65.0]))
    assert features.shape == (2, NUMBER_FEATURES) and not torch.allclose(features[0], features[1])
