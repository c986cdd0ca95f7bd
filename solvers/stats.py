"""Solve statistics, returned by ``solve(..., return_stats=True)``."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Any, Union

import torch

Count = Union[int, torch.Tensor, None]


@dataclass(frozen=True)
class SolveStats:
    """How much work a solve did.

    For methods that step every batch row on its own (``info(name).per_sample``),
    each field is an integer tensor with one entry per row; otherwise a plain int.
    A field is None only where the backend does not report it.

    Attributes:
        nfe: evaluations of the vector field.
        steps: accepted steps.
        rejected: steps tried and rejected by the error control (0 for fixed-step).
        event: with ``solve(..., event=...)``, an ``events.EventRecord`` (event times,
            which rows fired, event states); None otherwise. Not one of the counts.
    """

    nfe: Count = 0
    steps: Count = 0
    rejected: Count = 0
    event: Any = field(default=None, compare=False, repr=False)

    def __getitem__(self, key: str) -> Count:
        # Also readable as a mapping, for code that logs stats generically.
        if key not in self.keys():
            raise KeyError(f"{key!r}: SolveStats has {', '.join(self.keys())}")
        return getattr(self, key)

    def keys(self) -> list[str]:
        return [f.name for f in fields(self) if f.name != "event"]

    def as_dict(self) -> dict[str, Count]:
        return {key: getattr(self, key) for key in self.keys()}


@dataclass(frozen=True)
class ImplicitStats(SolveStats):
    """``SolveStats`` of the in-house implicit methods, with how their Jacobians were made.

    Attributes:
        jacobians: Jacobian evaluations (in the forward solve).
        jacobian_path: ``"torch.func"`` (one vmapped backward pass), ``"reverse passes"``
            (one autograd pass per state component: the fallback for a func that
            ``vmap`` cannot trace), ``"user jac"`` (``options["jac"]``) or ``"jvp"``
            (``options["jvp"]``: no Jacobian, Newton systems solved by GMRES).
    """

    jacobians: Count = None
    jacobian_path: str | None = None
