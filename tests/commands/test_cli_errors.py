"""The console script: ``--help`` and ``--version`` stay light, every sub-command's help is complete, and a bad
value is one error line with exit code 2 while a bug keeps its traceback."""

import json
import subprocess
import sys
import zipfile

import pytest

from sb3_worldvln import __version__
from sb3_worldvln.cli import COMMANDS, build_parser, main
from sb3_worldvln.errors import UsageError

LIGHT = ("import sys\nfrom sb3_worldvln.cli import main\ntry:\n    main({argv!r})\nexcept SystemExit:\n    pass\n"
         "print(json.dumps(sorted(m for m in ('torch', 'stable_baselines3') if m in sys.modules)))\n")


@pytest.mark.parametrize("argv", [["--help"], ["--version"], ["-h"]])
def test_help_and_version_import_neither_torch_nor_sb3(argv):
    code = "import json\n" + LIGHT.format(argv=argv)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         timeout=120).stdout
    assert json.loads(out.splitlines()[-1]) == []
    if argv == ["--version"]:
        assert out.splitlines()[0] == f"sb3-worldvln {__version__}"


def _help(parser, argv, capsys) -> str:
    with pytest.raises(SystemExit) as exit_info:
        parser(argv)
    assert exit_info.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("command", list(COMMANDS))
def test_each_sub_command_help_is_the_full_parsers(command, capsys):
    alone = _help(main, [command, "--help"], capsys)
    full = _help(build_parser().parse_args, [command, "--help"], capsys)
    assert alone == full
    assert "--" in alone or command == "zoo"  # the command's own options are there


def _error_line(argv, capsys) -> str:
    """The one line a bad value prints (stderr, or stdout for eval's own handler), checking exit code 2."""
    try:
        code = main(argv)
    except SystemExit as err:  # argparse's own validation
        code = err.code
    assert code == 2
    captured = capsys.readouterr()
    lines = [line for line in (captured.err + captured.out).splitlines() if "error:" in line]
    assert len(lines) == 1 and "Traceback" not in captured.err
    return lines[0]


def test_imagine_bad_values_are_one_line_errors(tmp_path, capsys):
    out = str(tmp_path / "probe")
    line = _error_line(["imagine", "--model", "hover", "--out", out], capsys)
    assert "--model 'hover': no such file" in line and "WorldVLNPolicy" in line
    line = _error_line(["imagine", "--model", "hover", "--out", out, "--episode-id", "9999"], capsys)
    assert "--episode-id 9999" in line and "valid: 0 to" in line
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    line = _error_line(["imagine", "--model", str(tmp_path / "junk.zip"), "--out", out], capsys)
    assert "is not an SB3 zip" in line
    with zipfile.ZipFile(tmp_path / "corrupt.zip", "w") as archive:
        archive.writestr("data", "{not json")
    line = _error_line(["imagine", "--model", str(tmp_path / "corrupt.zip"), "--out", out], capsys)
    assert "could not be loaded as GRPO or PPO" in line


def test_eval_rejects_a_negative_seed(capsys):
    line = _error_line(["eval", "--model", "hover", "--seeds", "-1", "--episodes", "1"], capsys)
    assert "--seeds [-1]" in line and "[0, 2**32)" in line


@pytest.mark.parametrize("argv, message", [
    (["--resolutions", "32"], "'32' is not HxW"),
    (["--resolutions", "64x64,0x8"], "'0x8' is not HxW"),
    (["--batches", "1,a"], "'1,a' is not comma-separated positive integers"),
])
def test_bench_render_rejects_bad_lists(argv, message, capsys):
    assert message in _error_line(["bench", "render", *argv], capsys)


def test_bench_env_rejects_a_zero_env_count(capsys):
    assert "'0' is not an integer >= 1" in _error_line(["bench", "env", "--n-envs", "0"], capsys)


def test_sft_refuses_a_bad_model_override_in_one_line(tmp_path, capsys):
    line = _error_line(["sft", "--out", str(tmp_path / "run"), "--model", "dead_code_threshold=2"], capsys)
    assert "--model: dead_code_threshold=2" in line and not (tmp_path / "run").exists()
    line = _error_line(["sft", "--out", str(tmp_path / "run"), "--model", "direct_mapping=true"], capsys)
    assert "'true' is not a Python literal" in line and "booleans are True and False" in line


def test_only_usage_errors_are_caught_a_bug_keeps_its_traceback(monkeypatch, capsys):
    import sb3_worldvln.commands.average as command

    def usage_error(args):
        raise UsageError("--x 3 must be < 2")

    def bug(args):
        raise ValueError("a bug")

    argv = ["average", "a.zip", "b.zip", "--out", "c.zip"]
    monkeypatch.setattr(command, "run", usage_error)
    assert main(argv) == 2
    assert capsys.readouterr().err == "sb3-worldvln average: error: --x 3 must be < 2\n"
    monkeypatch.setattr(command, "run", bug)
    with pytest.raises(ValueError, match="a bug"):
        main(argv)


def test_a_missing_or_corrupt_model_zip_is_one_line_for_every_command(tmp_path, capsys):
    (tmp_path / "junk.zip").write_bytes(b"not a zip")
    line = _error_line(["average", str(tmp_path / "missing.zip"), str(tmp_path / "junk.zip"), "--out",
                        str(tmp_path / "out.zip")], capsys)
    assert line.startswith("sb3-worldvln average: error: --model") and "missing.zip': no such file" in line
    line = _error_line(["eval", "--model", str(tmp_path / "junk.zip")], capsys)
    assert "is not an SB3 zip" in line
