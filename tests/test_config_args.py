"""argparse options derived from a config dataclass (sb3_worldvln.config_args)."""

import argparse
import subprocess
import sys
from dataclasses import dataclass, field

import pytest

from sb3_worldvln.config_args import ConfigArgs, Flag, param_docs


@dataclass
class Example:
    """An example config.

    :param rate: learning rate, per step. Later sentences stay
        out of the help.
    :param on, off, best: three switches.
    :param marks: minutes at which to look; 50% of them.
    :param mode: how.
    :param cap: an optional limit.
    :param table: name -> value pairs.
    """

    rate: float = 0.5
    on: bool = True
    off: bool = False
    best: bool = True
    marks: tuple[float, ...] = ()
    mode: str = field(default="a", metadata={"choices": ("a", "b")})
    cap: int | None = None
    table: dict = field(default_factory=dict)
    hidden: int = 3

    def __post_init__(self):
        if self.rate <= 0:
            raise ValueError(f"rate={self.rate} must be > 0")


def _parser(args: ConfigArgs) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="example")
    args.add_to(parser)
    return parser


ARGS = ConfigArgs(Example, ["rate", "on", "off", "best", "marks", "mode", "cap", "table"], {
    "table": Flag(option="--set", action="append", default=[], type=lambda s: tuple(s.split("=")), convert=dict),
    "best": Flag(option="--last", invert=True, help="the last, not the best"),
})


def test_docstring_params_are_read_per_name_with_continuations():
    docs = param_docs(Example)
    assert docs["rate"] == "learning rate, per step. Later sentences stay out of the help."
    assert docs["on"] == docs["off"] == docs["best"] == "three switches."


def test_options_take_type_default_choices_and_help_from_the_fields():
    parser = _parser(ARGS)
    actions = {a.dest: a for a in parser._actions}
    assert actions["rate"].option_strings == ["--rate"] and actions["rate"].type is float
    assert actions["rate"].default == 0.5 and actions["rate"].help == "learning rate, per step"
    assert actions["on"].option_strings == ["--no-on"]  # a bool that defaults to True turns off
    assert actions["off"].option_strings == ["--off"] and actions["off"].help == "three switches"
    assert actions["best"].option_strings == ["--last"] and actions["best"].help == "the last, not the best"
    assert actions["marks"].nargs == "+" and actions["marks"].type is float
    assert actions["mode"].choices == ("a", "b")
    assert actions["cap"].type is int and actions["cap"].default is None
    assert actions["table"].option_strings == ["--set"]
    assert "50%" in parser.format_help()  # a % in a docstring does not break argparse's formatting


def test_the_dataclass_is_built_back_from_the_parsed_arguments():
    parser = _parser(ARGS)
    assert ARGS.build(parser.parse_args([])) == Example()
    argv = ["--rate", "2", "--no-on", "--off", "--last", "--marks", "1", "2.5", "--mode", "b", "--cap", "4",
            "--set", "x=1", "--set", "y=2"]
    got = ARGS.build(parser.parse_args(argv), hidden=7)
    assert got == Example(rate=2.0, on=False, off=True, best=False, marks=(1.0, 2.5), mode="b", cap=4,
                          table={"x": "1", "y": "2"}, hidden=7)
    with pytest.raises(ValueError, match="rate=-1.0 must be > 0"):
        ARGS.build(parser.parse_args(["--rate", "-1"]))
    with pytest.raises(SystemExit):
        parser.parse_args(["--mode", "c"])


def test_unknown_fields_and_unconvertible_types_are_refused():
    with pytest.raises(ValueError, match=r"\['nope'\] are not fields of Example"):
        ConfigArgs(Example, ["rate", "nope"])
    with pytest.raises(ValueError, match="Example.table: a <class 'dict'> field needs a Flag"):
        _parser(ConfigArgs(Example, ["table"]))


def test_the_module_imports_no_torch():
    code = "import sys, sb3_worldvln.config_args; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_only_given_options_reach_the_values_so_they_can_override_a_file():
    parser = argparse.ArgumentParser()
    ConfigArgs(Example, ["rate", "off", "mode", "cap"]).add_to(parser, only_given=True)
    args = ConfigArgs(Example, ["rate", "off", "mode", "cap"])
    assert args.values(parser.parse_args([])) == {}
    assert args.values(parser.parse_args(["--rate", "0.1", "--off"])) == {"rate": 0.1, "off": True}
    assert "(default: 0.5)" in parser.format_help()
