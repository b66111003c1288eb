import pytest
import torch

from sb3_worldvln.model.config import make_config
from sb3_worldvln.model.text import TextEncoder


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
