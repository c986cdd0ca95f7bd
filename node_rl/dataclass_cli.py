"""A command line generated from a dataclass whose fields carry docstrings (CleanRL's style).

Each field ``some_name: T = default`` followed by a string literal becomes the flag
``--some-name`` with that string as its help. ``bool`` fields get ``--flag`` and
``--no-flag``; ``Optional[...]`` fields also accept ``none``. Parsing returns only
the flags that were given, so a caller can tell "left at the default" from "set".
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import decimal
import inspect
import sys
import textwrap
import types
import typing
from typing import Any, Callable, Optional


class OneLineErrorParser(argparse.ArgumentParser):
    """Bad flags exit with status 2 and one line naming the problem (not the whole usage)."""

    def error(self, message: str):
        sys.stderr.write(f"{self.prog}: error: {message} (see --help)\n")
        raise SystemExit(2)


def flag(name: str) -> str:
    """The command-line flag of a field: ``ode_steps`` -> ``--ode-steps``."""
    return "--" + name.replace("_", "-")


def write_error(prog: str, error) -> None:
    """The one line a command prints for a request it refuses (the message's own line breaks folded)."""
    sys.stderr.write(f"{prog}: error: {' '.join(str(error).split())}\n")


def field_docstrings(cls: type) -> dict[str, str]:
    """``{field: docstring}`` from the string literals that follow the fields in ``cls``'s source."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body
    docs = {}
    for node, following in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant)
                and isinstance(following.value.value, str)):
            docs[node.target.id] = " ".join(following.value.value.split())
    return docs


def base_type(annotation) -> tuple[type, bool]:
    """``(T, optional)`` for ``T``, ``Optional[T]`` or ``T | None``; TypeError for other unions."""
    if typing.get_origin(annotation) not in (typing.Union, types.UnionType):
        return annotation, False
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if len(args) != 1 or len(args) == len(typing.get_args(annotation)):
        raise TypeError(f"a command-line field must be T or T | None, got {annotation}")
    return args[0], True


def _whole_number(text: str) -> int:
    """``int(text)``, also for exact scientific notation (``1e6``, ``2.5e5``), as budgets are often written;
    ValueError for anything with a fraction (``2.5``) or not a number."""
    try:
        return int(text)
    except ValueError:
        try:
            value = decimal.Decimal(text.strip())  # exact: float("1e26") would not be 10**26
        except decimal.InvalidOperation:
            raise ValueError(text) from None
        # adjusted() is the exponent: building int(1e999999999) would take minutes; no setting needs 1e100
        if not value.is_finite() or value.adjusted() > 100 or value != value.to_integral_value():
            raise ValueError(text) from None
        return int(value)


def value_parser(kind: type, optional: bool) -> Callable[[str], Any]:
    """The parser of a field of type ``kind`` (``Optional`` when ``optional``) from its command-line text."""
    def parse(text: str):
        if optional and text.lower() == "none":
            return None
        if kind is bool:
            lowered = text.lower()
            if lowered in ("true", "1", "yes"):
                return True
            if lowered in ("false", "0", "no"):
                return False
            raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")
        try:
            return _whole_number(text) if kind is int else kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {kind.__name__}{' or none' if optional else ''}, "
                                             f"got {text!r}") from None
    parse.__name__ = kind.__name__  # argparse names the type in its messages
    return parse


def build_parser(cls: type, prog: str, description: str, defaults_note: Optional[dict[str, str]] = None):
    """An ``argparse`` parser with one flag per field of dataclass ``cls``."""
    docs = field_docstrings(cls)
    hints = typing.get_type_hints(cls)
    # Defaults are suppressed so that parsing returns only what was given; the help text states them.
    # allow_abbrev=False: a mistyped --learning-rat must fail, not quietly set --learning-rate.
    parser = OneLineErrorParser(prog=prog, description=description, argument_default=argparse.SUPPRESS,
                                allow_abbrev=False)
    for field in dataclasses.fields(cls):
        if field.name not in docs:
            raise TypeError(f"{cls.__name__}.{field.name} has no docstring; every flag needs its help")
        kind, optional = base_type(hints[field.name])
        option = flag(field.name)
        help_text = docs[field.name]
        if defaults_note and field.name in defaults_note:
            help_text += f" [{defaults_note[field.name]}]"
        elif field.default is not None:
            help_text += f" [default: {field.default}]"
        if kind is bool:  # --flag / --no-flag (an Optional bool left out keeps its None default)
            parser.add_argument(option, action=argparse.BooleanOptionalAction, help=help_text, dest=field.name)
        else:
            parser.add_argument(option, type=value_parser(kind, optional), help=help_text, dest=field.name,
                                metavar=kind.__name__.upper())
    return parser


def parse_given(parser: argparse.ArgumentParser, argv=None) -> dict[str, Any]:
    """Only the flags present on the command line, as ``{field: value}``."""
    return vars(parser.parse_args(argv))
