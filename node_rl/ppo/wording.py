"""How refusals name what they refuse: "only applies" agreeing with a list (a field's flag is
``dataclass_cli.flag``).

Every "X only applies to ..." message in the trainer and in compare is built here, so that one flag and
several flags read the same, and grammatically, wherever they are refused.
"""
from __future__ import annotations


def listed(labels, one: str, several: str) -> str:
    """The labels, then the verb agreeing with their number: ``--seeds sets up``, ``--seeds, --jobs set up``."""
    labels = list(labels)
    return f"{', '.join(labels)} {one if len(labels) == 1 else several}"


def only_apply(labels) -> str:
    """``--rtol only applies`` for one label, ``--rtol, --atol only apply`` for several."""
    return listed(labels, "only applies", "only apply")


def it_or_them(labels) -> str:
    """The pronoun for dropping what was refused: "drop it" or "drop them"."""
    return "it" if len(list(labels)) == 1 else "them"
