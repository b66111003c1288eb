"""``sb3-worldvln sft``'s options, derived from SFTConfig (sb3_worldvln.config_args), and its errors."""

import argparse

import pytest
import torch

from sb3_worldvln.cli import main
from sb3_worldvln.commands.sft import SFT_FIELDS, _sft_args, add_arguments
from sb3_worldvln.sft import SFTConfig
from sb3_worldvln.sft.config import PRESETS

# The options `sft --help` listed before its flags were derived from SFTConfig (hand-mapped then).
OPTIONS = ['-h', '--help', '--suite', '--out', '--demos', '--episodes', '--n-envs', '--noise-prob', '--noise-scale',
           '--instructions', '--tokenizer', '--height', '--width', '--minutes', '--preset', '--model', '--batch-size',
           '--lr', '--lr-schedule', '--lr-final-ratio', '--wm-weight', '--act-weight', '--goal-weight',
           '--language-weight', '--min-main-steps', '--decoder-latents', '--no-predicted-grad', '--no-teacher',
           '--tokenizer-last', '--tokenizer-from', '--eval-every', '--eval-episodes', '--final-eval',
           '--checkpoint-minutes', '--snapshot-minutes', '--average-from-minutes', '--average-every',
           '--tokenizer-share', '--teacher-share', '--align-share', '--resume', '--seed', '--demo-seed',
           '--device']  # --device: added since (stage 1 on a GPU)
# Defaults of the command that differ from SFTConfig's: a final 100-episode validation.
CLI_DEFAULTS = {"final_eval_episodes": 100}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sft")
    add_arguments(parser)
    return parser


def test_the_options_are_the_hand_mapped_ones_with_the_configs_defaults():
    parser = _parser()
    assert sorted(o for a in parser._actions for o in a.option_strings) == sorted(OPTIONS)
    config = _sft_args().build(parser.parse_args(["--out", "x"]))
    assert config == SFTConfig(**{**{name: getattr(SFTConfig(), name) for name in SFT_FIELDS}, **CLI_DEFAULTS})
    assert {a.dest: a.choices for a in parser._actions}["preset"] == PRESETS
    from sb3_worldvln.model.config import PRESETS as MODEL_PRESETS

    assert tuple(MODEL_PRESETS) == PRESETS
    flipped = _sft_args().build(parser.parse_args(["--out", "x", "--no-teacher", "--no-predicted-grad",
                                                   "--tokenizer-last", "--eval-every", "2", "--snapshot-minutes",
                                                   "1", "3", "--model", "codebook_size=16", "--final-eval", "0"]))
    assert (flipped.teacher, flipped.predicted_grad, flipped.tokenizer_keep_best) == (False, False, False)
    assert (flipped.eval_every_minutes, flipped.snapshot_minutes, flipped.final_eval_episodes) == (2.0, (1.0, 3.0), 0)
    assert flipped.model_overrides == {"codebook_size": 16}


@pytest.mark.parametrize("argv, message", [
    (["--lr", "-1"], "lr=-1.0 must be > 0"),
    (["--tokenizer-share", "0.7", "--teacher-share", "0.3"], "phase shares sum to 1.04"),
    (["--snapshot-minutes", "3", "1"], "snapshot_minutes=(3.0, 1.0) must be positive and strictly increasing"),
])
def test_a_bad_setting_is_one_line_exit_2_before_any_demonstration(tmp_path, capsys, argv, message):
    assert main(["sft", "--out", str(tmp_path / "run"), *argv]) == 2
    err = capsys.readouterr().err
    assert err == f"sb3-worldvln sft: error: {err.split('error: ', 1)[1]}" and err.count("\n") == 1
    assert message in err
    assert not (tmp_path / "run").exists()


def test_resume_of_an_unreadable_checkpoint_is_one_line_exit_2(tmp_path, capsys):
    out = tmp_path / "run"
    common = ["sft", "--out", str(out), "--episodes", "2", "--n-envs", "2", "--height", "32", "--width", "32",
              "--preset", "tiny", "--final-eval", "0"]
    out.mkdir()
    torch.save({"format": 9}, out / "checkpoint.pt")
    assert main([*common, "--resume"]) == 2
    err = capsys.readouterr().err  # after the demonstrations' progress bar
    line, = [line for line in err.splitlines() if "error:" in line]
    assert "Traceback" not in err and line.startswith("sb3-worldvln sft: error: --resume: ")
    assert line.endswith("(format 9; valid: 1 or 2); start the run afresh without --resume or in another --out")
