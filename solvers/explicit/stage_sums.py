"""The weighted sums of a Runge-Kutta step's stages, ``sum_j w_j h k_j``, rounded as torchdiffeq 0.2.5 rounds
them, or fused.

torchdiffeq forms each sum as ``torch.sum(K[..., :m] * (w * dt), dim=-1)``, its stages stacked in the last
dimension of one buffer (``rk_common._runge_kutta_step``): each weight rounded to the state's dtype, times
``dt`` rounded to it, times the stage, each product rounded, then one reduction. In float32 at tight
tolerances the error estimate is mostly rounding, and the same additions in another order move the steps
(issue 39). Three forms, behind one interface (``weights(h)`` once per step, then ``stage`` and ``total``):

- ``TorchdiffeqSums``: that very expression, so torchdiffeq's bits on any device by construction. On the
  CPU it is slow for a large state: it stacks the stages for every sum, and torch reduces a last dimension
  shorter than a vector register with a scalar loop (a step's sums took some six times the fused form's
  time on a state of 8192 entries); for a small one it is the fewer operations (``CHAINED_FROM``).
- ``ChainedSums``: the same bits from elementwise products and adds. On the CPU torch reduces such a short
  contiguous dimension by adding its terms one after another, in an order of its own: four interleaved
  accumulators (``x0 x4 x5 x6 x1 x2 x3`` for seven float32 terms), or a vector register and its tail
  (``x4 x5 x6 x0 x1 x2 x3`` for seven float64 terms on AVX2). ``sum_order`` finds that order by checking
  the orders torch's kernels take against ``torch.sum`` itself, on random terms of wide range; a length for
  which none matches leaves the dtype to ``TorchdiffeqSums``. A zero weight's term is left out: it adds a
  zero, which changes no sum (at most the sign of a zero).
- ``FusedSums``: one ``add`` with ``alpha`` per non-zero weight, into the state itself: the fewest
  operations, each product and sum rounded once as a fused multiply-add, so not torchdiffeq's bits.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

_SCALARS = {torch.float32: np.float32, torch.float64: np.float64}  # the dtypes the adaptive pairs take


def in_dtype(dtype: torch.dtype, value: float):
    """``value`` rounded to ``dtype``, as a numpy scalar of it (which rounds each operation as torch's 0-d
    tensors do): torchdiffeq's ``dt.to(dtype)``."""
    return _SCALARS.get(dtype, np.float64)(value)


class TorchdiffeqSums:
    """torchdiffeq's own expression: a product of the stacked stages with the weights, and ``torch.sum``."""

    torchdiffeq_bits = True

    def __init__(self, rows: list, dtype: torch.dtype, device: torch.device):
        # torchdiffeq's tableaux are float64 tensors, converted to the state's dtype.
        table = torch.tensor([w for row in rows for w in row], dtype=torch.float64).to(device=device, dtype=dtype)
        self.table, self.lengths, self.dtype = table, [len(row) for row in rows], dtype

    def weights(self, h: float) -> tuple:
        """Each row times ``h``, rounded as torchdiffeq's ``beta_i * dt`` (both in the state's dtype)."""
        return self.table.mul(float(in_dtype(self.dtype, h))).split(self.lengths)

    def total(self, k: list, row: int, weights: tuple) -> torch.Tensor:
        """``sum_j w_j h k_j`` over row ``row`` of the table; a new tensor."""
        return torch.sum(torch.stack(k[:self.lengths[row]], dim=-1) * weights[row], dim=-1)

    def stage(self, y: torch.Tensor, k: list, row: int, weights: tuple) -> torch.Tensor:
        """The input of stage ``row + 1``: ``y + sum_j a_j h k_j``."""
        return y + self.total(k, row, weights)


class ChainedSums:
    """``TorchdiffeqSums``' bits as a chain of products and adds, in the order ``torch.sum`` adds in."""

    torchdiffeq_bits = True

    def __init__(self, rows: list, dtype: torch.dtype, orders: dict):
        # torchdiffeq's float64 weights rounded to the state's dtype, as numpy scalars of it (they round as torch).
        self.table = np.array([w for row in rows for w in row], dtype=np.float64).astype(_SCALARS[dtype])
        self.dtype = dtype
        # Per row: (stage, index in the table) of each non-zero weight, in the order torch.sum adds them.
        self.terms, start = [], 0
        for row in rows:
            self.terms.append([(j, start + j) for j in orders[len(row)] if row[j] != 0])
            start += len(row)

    def weights(self, h: float) -> list:
        """Every weight times ``h``, rounded in the state's dtype, as Python floats: a tensor times a Python float
        rounds the float to the tensor's dtype (exact here) and the product once, the bits of torchdiffeq's
        ``K * (w * dt)``, without a 0-d tensor made per weight."""
        return (self.table * in_dtype(self.dtype, h)).tolist()

    def total(self, k: list, row: int, weights: tuple) -> torch.Tensor:
        (j, w), *rest = self.terms[row]
        out = k[j].mul(weights[w])
        for j, w in rest:
            out.add_(k[j].mul(weights[w]))
        return out

    def stage(self, y: torch.Tensor, k: list, row: int, weights: tuple) -> torch.Tensor:
        return self.total(k, row, weights).add_(y)  # torchdiffeq's y + sum: the same bits either way round


class FusedSums:
    """One fused ``add`` per non-zero weight (``alpha`` = weight times ``h``, a float64 product)."""

    torchdiffeq_bits = False

    def __init__(self, rows: list):
        self.terms = [[(j, w) for j, w in enumerate(row) if w != 0] for row in rows]

    def weights(self, h: float) -> float:
        return h

    def total(self, k: list, row: int, h: float) -> torch.Tensor:
        (j, w), *rest = self.terms[row]
        out = k[j].mul(w * h)
        for j, w in rest:
            out.add_(k[j], alpha=w * h)
        return out

    def stage(self, y: torch.Tensor, k: list, row: int, h: float) -> torch.Tensor:
        (j, w), *rest = self.terms[row]
        out = y.add(k[j], alpha=w * h)
        for j, w in rest:
            out.add_(k[j], alpha=w * h)
        return out


@functools.lru_cache(maxsize=None)
def sum_order(dtype: torch.dtype, length: int):
    """The order in which ``torch.sum`` adds the ``length`` terms of a contiguous last dimension on the CPU, as
    a tuple of indices; None if it adds them otherwise than one after another in one of the orders its kernels
    take (the candidates below). Checked on random terms of wide range, drawn from a generator of its own."""
    candidates = [tuple(range(length))]
    for lanes in (2, 4, 8, 16):  # one register (or row of accumulators) of lanes, and a tail shorter than it
        if lanes < length < 2 * lanes:
            tail = tuple(range(lanes, length))
            candidates += [(0,) + tail + tuple(range(1, lanes)), tail + tuple(range(lanes))]
    generator = torch.Generator().manual_seed(0)
    terms = torch.randn(4096, length, generator=generator, dtype=torch.float64)
    terms = (terms * 2.0 ** torch.randint(-24, 24, terms.shape, generator=generator)).to(dtype)
    reference = torch.sum(terms, dim=-1)
    for order in candidates:
        chained = terms[:, order[0]].clone()
        for j in order[1:]:
            chained.add_(terms[:, j])
        if torch.equal(chained, reference):
            return order
    return None


# From this many entries of the state on, the chained adds beat the stacked expression on the CPU: below it each
# operation's overhead is the cost, and the stack, one product and one sum per row are fewer operations than a
# product and an add per weight. Measured in-process, one dopri5 step's eight sums in float32, forward and with
# their backward: stacked / chained 0.67 to 0.9 from 2 to 256 entries, about 1 at 1,024, 1.4 to 3.3 at 4,096.
CHAINED_FROM = 1024


def torchdiffeq_sums(rows: list, dtype: torch.dtype, device: torch.device, numel: int = CHAINED_FROM):
    """The faster of the two forms with torchdiffeq's bits for a state of ``numel`` entries: the chained adds on
    the CPU for a large state, where ``torch.sum``'s order is found for every row's length; else torchdiffeq's
    expression (small states; and on a GPU, whose reductions add in trees, one launch per sum beats one per
    term)."""
    if device.type == "cpu" and numel >= CHAINED_FROM:
        orders = {len(row): sum_order(dtype, len(row)) for row in rows}
        if all(order is not None for order in orders.values()):
            return ChainedSums(rows, dtype, orders)
    return TorchdiffeqSums(rows, dtype, device)
