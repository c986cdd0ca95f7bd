"""Batches of independent problems as ``(B, D)`` rows, for the methods that need them.

Per-sample and implicit methods work on a flat ``(B, D)`` state: a ``y0`` with two
or more dimensions is a batch along dim 0 (each row flattened), and a 1-D (or 0-d)
``y0`` is a single problem. ``RowwiseField`` calls the user's ``func`` with the
state in its own shape; with ``per_row_time`` each row has its own time, passed
as a ``(B, 1, ...)`` tensor that broadcasts against ``y`` (0-d when unbatched).

``evaluate_many`` evaluates several points per row (the stages of one step) in one
call of ``func`` where ``func`` broadcasts over an extra leading dimension, as
elementwise fields and ``nn.Linear`` layers do: one call instead of ``k`` costs
about a ``k``-th as much on small states, where each torch op's fixed cost
dominates. Whether it does is checked once per solve, on points that differ, by
comparing against separate calls; otherwise (an error, another shape, other
values) the points are evaluated one by one.
"""

from __future__ import annotations

import torch

from .fields_with_autograd import first_evaluation
from .validation import check_derivative


def as_rows(y0: torch.Tensor) -> tuple[torch.Tensor, tuple, bool]:
    """``(rows, state_shape, batched)``: ``y0`` as ``(B, D)`` and what it takes to undo that."""
    batched = y0.ndim >= 2
    state_shape = tuple(y0.shape[1:]) if batched else tuple(y0.shape)
    return y0.reshape(y0.shape[0] if batched else 1, -1), state_shape, batched


def from_rows(rows: torch.Tensor, state_shape: tuple, batched: bool) -> torch.Tensor:
    """Inverse of ``as_rows`` for a ``(..., B, D)`` tensor."""
    lead = rows.shape[:-2]
    return rows.reshape(*lead, rows.shape[-2], *state_shape) if batched else rows.reshape(*lead, *state_shape)


class RowwiseField:
    """``func`` seen as a map of ``(B,)`` (or scalar) times and ``(B, D)`` rows to ``(B, D)`` rows."""

    def __init__(self, func, state_shape, batched: bool, method: str, per_row_time: bool = True,
                 time_dtype: torch.dtype | None = None):
        self.func = func
        # Solvers may keep time in float64; func sees it in the dtype of the user's t.
        self.time_dtype = time_dtype
        self.state_shape = state_shape
        self.batched = batched
        self.method = method
        self.per_row_time = per_row_time
        self._checked = False
        # Whether a graph-free call has decided how func is called (fields_with_autograd): from then on
        # ``self.func`` is the user's own, or, for a field that differentiates inside, it in GradientsInside.
        self._graph_free_known = False
        self.broadcasts: bool | None = None  # over a leading dimension; None: not known yet

    def user_arguments(self, t, y):
        """``(t, y)`` as ``func`` expects them, from ``(B,)`` (or scalar) times and ``(B, D)`` rows."""
        if self.time_dtype is not None:
            t = t.to(self.time_dtype)
        if not self.batched:
            return t.reshape(-1)[0], y.reshape(self.state_shape)
        rows = y.shape[0]
        # Without per-row times every row sits at the same time: func gets it 0-d.
        t_user = t.reshape(rows, *([1] * len(self.state_shape))) if self.per_row_time else t.reshape(-1)[0]
        return t_user, y.reshape(rows, *self.state_shape)

    def __call__(self, t, y):
        t_user, y_user = self.user_arguments(t, y)
        dy = self.func(t_user, y_user) if self._graph_free_known else self._undecided_call(t_user, y_user)
        return dy.reshape(y.shape)

    def _undecided_call(self, t_user, y_user):
        """``func(t_user, y_user)`` until a graph-free call has decided whether func differentiates inside its
        forward and must be given gradients there (``first_evaluation``); the first call is checked."""
        if self._checked and torch.is_grad_enabled():
            return self.func(t_user, y_user)
        self.func, dy = first_evaluation(self.func, t_user, y_user, self.method)
        self._graph_free_known = not torch.is_grad_enabled()
        if not self._checked:
            check_derivative(dy, y_user, self.method)
            self._checked = True
        return dy

    def one_row_time(self, t: float) -> torch.Tensor:
        """The time ``t`` as ``func`` takes it for one row (0-d, or ``(1, 1, ...)`` with per-row times in a batch),
        for ``call_one_row``."""
        shape = (1,) * (1 + len(self.state_shape)) if self.batched and self.per_row_time else ()
        return torch.full(shape, t, dtype=self.time_dtype or torch.float64)

    def call_one_row(self, t_user: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """``f`` of one row ``y`` (``(D,)``) at ``t_user`` (from ``one_row_time``), flat: ``__call__`` for the
        host path (``implicit/host``), which makes each time tensor once, in its final shape and dtype, and
        reuses it through a stage's Newton iterations: there each tensor op costs as much as a small
        field's arithmetic."""
        y_user = y.view(((1,) if self.batched else ()) + tuple(self.state_shape))
        dy = self.func(t_user, y_user) if self._graph_free_known else self._undecided_call(t_user, y_user)
        return dy.reshape(-1)

    def evaluate_many(self, times, states: torch.Tensor) -> torch.Tensor:
        """``(k, B, D)``: ``f`` at ``times[j]`` (each ``(B,)``: a list, or a ``(k, B)`` tensor) and ``states[j]``
        (``(B, D)``), for ``j < k``."""
        if self.broadcasts:
            return self._stacked_call(times, states)
        separate = torch.stack([self(time, states[j]) for j, time in enumerate(times)])
        if self.broadcasts is None and self.per_row_time and _pairwise_distinct(states):
            self.broadcasts = self._stacked_call_agrees(times, states, separate)
        return separate

    def _stacked_call(self, times, states):
        count, rows, dim = states.shape
        t = (times if isinstance(times, torch.Tensor) else torch.stack(times)).to(self.time_dtype or states.dtype)
        lead = (count, rows) if self.batched else (count,)
        t_user, y_user = t.reshape(*lead, *([1] * len(self.state_shape))), states.reshape(*lead, *self.state_shape)
        return self.func(t_user, y_user).reshape(count, rows, dim)

    def _stacked_call_agrees(self, times, states, separate) -> bool:
        try:
            stacked = self._stacked_call(times, states)
        except Exception:  # noqa: BLE001 (any failure means: evaluate the points one by one)
            return False
        if stacked.shape != separate.shape or stacked.dtype != separate.dtype:
            return False
        # Rounding may differ where a batched kernel sums in another order; anything more is another function.
        tolerance = 64 * torch.finfo(separate.dtype).eps * separate.abs().amax().clamp_min(1.0)
        return bool(((stacked - separate).abs() <= tolerance).all())


def _pairwise_distinct(states: torch.Tensor) -> bool:
    """Every row's points differ from one another (so that mixing them would show)."""
    count = states.shape[0]
    return all(bool((states[i] != states[j]).any(dim=-1).all()) for i in range(count) for j in range(i))
