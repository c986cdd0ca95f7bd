"""Solve statistics, returned by ``solve(..., return_stats=True)``."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Optional, Union

import torch

Count = Union[int, torch.Tensor, None]


@dataclass(frozen=True)
class EventRecord:
    """What ``stats.event`` reports. Per-row tensors of shape ``(B,)`` (``(1,)`` for an unbatched state).

    Attributes:
        times: each row's first event time (with gradients), nan where none fired.
        fired: whether the row had an event in ``[t[0], t[-1]]``.
        states: the state at the event (with gradients); the last state where none fired.
        crossings: how many scan intervals had a crossing (for non-terminal events, all of them).
        bracket: the width of the final bracket around each event time (0 where none fired,
            or where ``g`` came out exactly zero).
        nfe: evaluations of ``func`` spent locating the events.
    """

    times: torch.Tensor
    fired: torch.Tensor
    states: torch.Tensor
    crossings: torch.Tensor
    bracket: torch.Tensor
    nfe: object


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
        event: with ``solve(..., event=...)``, an ``EventRecord`` (event times,
            which rows fired, event states); None otherwise. Not one of the counts.
    """

    nfe: Count = 0
    steps: Count = 0
    rejected: Count = 0
    event: Optional[EventRecord] = field(default=None, compare=False, repr=False)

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
