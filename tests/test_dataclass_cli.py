"""The command line generated from a dataclass: every annotation form a field may use."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Union

import pytest

from node_rl.dataclass_cli import build_parser, parse_given


@dataclass
class Settings:
    new_style: int | None = None
    """an int or none, written the PEP 604 way"""
    old_style: Optional[float] = None
    """a float or none, written with typing.Optional"""
    plain: str = "a"
    """a plain string"""
    switch: bool = False
    """a switch"""


def parse(*argv):
    return parse_given(build_parser(Settings, "prog", "test"), list(argv))


@pytest.mark.parametrize("flag", ["--new-style", "--old-style"])
def test_optional_fields_take_a_value_or_none_in_both_spellings(flag):
    assert parse(flag, "3")[flag[2:].replace("-", "_")] == 3
    assert parse(flag, "none")[flag[2:].replace("-", "_")] is None


def test_a_malformed_value_of_a_pep_604_field_is_one_line(capsys):
    with pytest.raises(SystemExit) as stop:
        parse("--new-style", "2.5")
    assert stop.value.code == 2
    assert "argument --new-style: expected int or none, got '2.5'" in capsys.readouterr().err


def test_only_given_flags_come_back():
    assert parse("--switch", "--plain", "b") == {"switch": True, "plain": "b"}


def test_a_union_of_two_types_is_refused_when_the_parser_is_built():
    @dataclass
    class Ambiguous:
        value: Union[int, str] = 1
        """which one?"""

    with pytest.raises(TypeError, match="must be T or T | None"):
        build_parser(Ambiguous, "prog", "test")
