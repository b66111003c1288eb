"""Command-line options derived from a config dataclass's fields, and the dataclass built back from the
parsed arguments. Base layer: imports neither torch nor the rest of the package.

Each field gets ``--field-name`` with the field's type, default and choices (``metadata["choices"]``),
and help from ``metadata["help"]`` or the first sentence of the class docstring's ``:param field:``
line. A bool that defaults to True becomes ``--no-field-name``; one that defaults to False,
``--field-name``; ``tuple[X, ...]`` takes one or more values; ``X | None`` is optional. A :class:`Flag`
changes what differs for one field (its option name, CLI default, help, or how the value converts)::

    SFT_ARGS = ConfigArgs(SFTConfig, ["minutes", "lr", "teacher"], {"lr": Flag(help="AdamW learning rate")})
    SFT_ARGS.add_to(parser)
    config = SFT_ARGS.build(parser.parse_args(argv), seed=1)
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from typing import Any

_NOTHING: Any = type("_Nothing", (), {"__repr__": lambda self: "<nothing>"})()  # "no CLI default of its own"


@dataclasses.dataclass(frozen=True)
class Flag:
    """How one field appears on the command line where the derived option does not fit.

    :param option: the option string (default ``--field-name``, or ``--no-field-name``).
    :param help: help text (default: the field's ``metadata["help"]`` or docstring; ``%(default)s`` works).
    :param default: the command line's default where it differs from the field's.
    :param choices: the valid values (default: the field's ``metadata["choices"]``).
    :param type: argparse's ``type`` (default: from the field's annotation).
    :param metavar, action, nargs: as :meth:`argparse.ArgumentParser.add_argument`.
    :param invert: a bool field as a flag that sets it to False (``--tokenizer-last`` for keep-best).
    :param convert: parsed value -> field value (e.g. a list of ``(name, value)`` pairs -> dict).
    """

    option: str | None = None
    help: str | None = None
    default: Any = _NOTHING
    choices: Sequence | None = None
    type: Callable[[str], Any] | None = None
    metavar: str | None = None
    action: str | None = None
    nargs: str | None = None
    invert: bool = False
    convert: Callable[[Any], Any] | None = None


def param_docs(cls: type) -> dict[str, str]:
    """``{field: text}`` from the ``:param a, b: text`` lines of ``cls``'s docstring (continuations joined)."""
    docs, names = {}, None
    for line in (cls.__doc__ or "").splitlines():
        match = re.match(r"\s*:param ([\w, ]+):\s*(.*)", line)
        if match:
            names = [n.strip() for n in match.group(1).split(",")]
            for name in names:
                docs[name] = match.group(2)
        elif names and line.strip() and not line.strip().startswith(":"):
            for name in names:
                docs[name] += " " + line.strip()
        else:
            names = None
    return docs


def _first_sentence(text: str) -> str:
    text = re.sub(r":\w+:`~?([^`]+)`", r"\1", text.replace("``", ""))  # Sphinx roles read as their target
    match = re.search(r"\.(\s|$)", text)
    return (text[: match.start()] if match else text).strip().replace("%", "%%")


def _base_type(annotation: Any) -> tuple[Any, bool]:
    """``(X, is_tuple)`` of an annotation ``X``, ``X | None`` or ``tuple[X, ...]``."""
    origin = typing.get_origin(annotation)
    if origin in (typing.Union, types.UnionType):
        (annotation,) = [a for a in typing.get_args(annotation) if a is not type(None)]
        return _base_type(annotation)
    if origin is tuple:
        return typing.get_args(annotation)[0], True
    return annotation, False


class ConfigArgs:
    """The command-line options of some fields of the dataclass ``cls``.

    :param cls: a config dataclass (string annotations from ``from __future__ import annotations`` are fine).
    :param fields: the fields that get an option, in the order of the help.
    :param flags: per field, a :class:`Flag` where the derived option does not fit.
    :raises ValueError: a name in ``fields`` or ``flags`` that is not a field of ``cls``.
    """

    def __init__(self, cls: type, fields: Sequence[str], flags: Mapping[str, Flag] | None = None) -> None:
        self.cls, self.fields, self.flags = cls, tuple(fields), dict(flags or {})
        self._fields = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted((set(self.fields) | set(self.flags)) - set(self._fields))
        if unknown:
            raise ValueError(f"{unknown} are not fields of {cls.__name__}; valid: {sorted(self._fields)}")
        self._hints = typing.get_type_hints(cls)
        self._docs = param_docs(cls)

    def _default(self, name: str) -> Any:
        f = self._fields[name]
        return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default

    def option(self, name: str) -> str:
        """The option string of field ``name``."""
        flag = self.flags.get(name, Flag())
        if flag.option:
            return flag.option
        inverted = self._hints[name] is bool and self._default(name) is True
        return ("--no-" if inverted else "--") + name.replace("_", "-")

    def add_to(self, parser: argparse.ArgumentParser | argparse._ArgumentGroup, *, only_given: bool = False) -> None:
        """Add one option per field to ``parser`` (its ``dest`` is the field's name).

        :param only_given: options left off the command line stay out of the parsed namespace (and so out
            of :meth:`values`), for commands whose flags override a file's values.
        """
        for name in self.fields:
            kwargs = self._argument(name)
            if only_given:  # the help still names the value the field takes when the option is left off
                kwargs["help"] = f"{kwargs['help'] or ''} (default: {self._default(name)})".strip().replace("%", "%%")
                kwargs["default"] = argparse.SUPPRESS
            parser.add_argument(self.option(name), **kwargs)

    def _argument(self, name: str) -> dict[str, Any]:
        flag, f = self.flags.get(name, Flag()), self._fields[name]
        kind, is_tuple = _base_type(self._hints[name])
        doc = f.metadata.get("help") or self._docs.get(name)
        kwargs: dict[str, Any] = {"dest": name, "help": flag.help if flag.help is not None else
                                  (_first_sentence(doc) if doc else None)}
        if kind is bool and not flag.action:
            kwargs.update(action="store_true", default=False)
            return kwargs
        default = self._default(name) if flag.default is _NOTHING else flag.default
        kwargs["default"] = default
        if flag.action:
            kwargs["action"] = flag.action
        if flag.type or kind in (int, float):
            kwargs["type"] = flag.type or kind
        elif kind is not str and not flag.convert:
            raise ValueError(f"{self.cls.__name__}.{name}: a {kind} field needs a Flag with type or convert")
        choices = flag.choices or f.metadata.get("choices")
        if choices:
            kwargs["choices"] = choices
        # The help shows the option's own name (or the choices), not the field's: --eval-every EVAL_EVERY.
        metavar = self.option(name)[2:].upper().replace("-", "_")
        if flag.metavar or (not choices and metavar != name.upper()):
            kwargs["metavar"] = flag.metavar or metavar
        if flag.nargs or is_tuple:
            kwargs["nargs"] = flag.nargs or "+"
        return kwargs

    def values(self, args: argparse.Namespace) -> dict[str, Any]:
        """The fields' values in ``args`` parsed by a parser :meth:`add_to` filled (with ``only_given``: the
        fields given on the command line)."""
        out = {}
        for name in self.fields:
            if not hasattr(args, name):
                continue
            flag, value = self.flags.get(name, Flag()), getattr(args, name)
            kind, is_tuple = _base_type(self._hints[name])
            if kind is bool and not flag.action:
                value = not value if (flag.invert or self.option(name).startswith("--no-")) else value
            elif flag.convert:
                value = flag.convert(value)
            elif is_tuple:
                value = tuple(value)
            out[name] = value
        return out

    def build(self, args: argparse.Namespace, **fields: Any) -> Any:
        """``cls`` from ``args`` and the other ``fields`` (its validation errors propagate)."""
        return self.cls(**self.values(args), **fields)
