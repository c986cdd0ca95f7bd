"""Fields that differentiate inside their forward (Hamiltonian and Lagrangian networks), in solves that keep
no graph.

Such a field computes ``torch.autograd.grad(H(y), y, create_graph=True)`` and does not enable gradients
itself, because torchdiffeq never disables them: it evaluates every stage, its first-step probe included,
in the caller's grad mode, on states that are part of ``y0``'s graph. Here some solves keep no graph on
purpose: the forward solve of an adjoint, the implicit methods' Newton iterations, the re-runs that name a
failure, event scans, and any solve the caller runs under ``torch.no_grad()``. There the field's ``H(y)``
has no graph and its ``autograd.grad`` fails.

``first_evaluation`` decides, at a solve's first graph-free evaluation, how that solve calls ``func``:
as it is (no graph at all: the cheapest, and what every other field gets), or, for a field that fails
without gradients and works with them, through ``GradientsInside``, which enables them, hands the field a
state that requires grad (a leaf cut from the solve's state, which has no graph there) and detaches what
it returns. The check costs nothing but the first call of a solve; only a field that needs it pays for a
graph per evaluation. Where another library runs the graph-free solve (torchdiffeq's own adjoint), such a
field cannot be given gradients, and ``differentiates_inside`` lets the caller say so in one line.
"""

from __future__ import annotations

from contextlib import contextmanager

import torch


class GradientsInside:
    """``func`` for a field that differentiates inside: in a graph-free solve, evaluated with gradients on
    and its output detached; with gradients on, called as it is (its graph is the solve's)."""

    def __init__(self, func):
        self.func = func

    def __call__(self, t, y):
        if torch.is_grad_enabled():
            return self.func(t, y)
        return evaluate_with_gradients(self.func, t, y)


@contextmanager
def private_graph():
    """Gradients on for a graph that ends inside the block, even under ``no_grad`` or ``inference_mode``
    (whose tensors cannot enter a graph: pass them through ``graph_input``). Plain saved-tensor hooks
    shield it from an enclosing ``torch.utils.checkpoint``, whose own hooks would take a backward pass
    made inside the block for the checkpoint's recomputation."""
    with torch.inference_mode(False), torch.enable_grad(), torch.autograd.graph.saved_tensors_hooks(_keep, _keep):
        yield


def graph_input(x):
    """``x`` as a graph can take it: an inference tensor copied (inside ``private_graph``), else ``x``."""
    return x.clone() if isinstance(x, torch.Tensor) and x.is_inference() else x


def evaluate_with_gradients(func, t, y):
    """``func(t, y)`` with gradients on, given a leaf copy of ``y`` (a tensor or a tuple of them) that requires
    grad, detached: no graph outlives the call. torchdiffeq's states take part in ``y0``'s graph, so a field
    may differentiate with respect to them; a state computed without a graph is made a leaf for that reason."""
    with private_graph():
        return _detached(func(graph_input(t), _leaf(y)))


def first_evaluation(func, t, y, method: str):
    """``(func, f)``: ``f = func(t, y)``, and ``func`` as the rest of the solve should call it.

    Under gradients this is ``func`` itself. In a graph-free solve, a field that raises without gradients
    and works with them comes back wrapped in ``GradientsInside``. With gradients on and ``y`` outside the
    graph, such a field is refused: what it differentiates needs ``y0.requires_grad``, as in torchdiffeq.
    Any other failure is raised as it was.
    """
    try:
        return func, func(t, y)
    except RuntimeError as failure:
        graph_free = not torch.is_grad_enabled()
        if not graph_free and y.requires_grad:
            raise  # the state is in the graph already: gradients are not what the field lacks
        slope = _slope_with_gradients(func, t, y)
        if slope is None:
            raise
        if graph_free:
            return GradientsInside(func), slope
        raise ValueError(f"{method}: func differentiates with respect to y inside its forward "
                         "(torch.autograd.grad), but y0 does not require grad, so the states are outside the "
                         "autograd graph (torchdiffeq needs this too): pass y0.requires_grad_(), or solve under "
                         "torch.no_grad() for values only") from failure


def differentiates_inside(func, t, y) -> bool:
    """Whether ``func`` fails at ``(t, y)`` without gradients and works with them (one or two evaluations):
    for naming the cause where a solve that keeps no graph is not ours to change."""
    try:
        with torch.no_grad():
            func(t, y)
    except RuntimeError:
        return _slope_with_gradients(func, t, y) is not None
    except Exception:  # noqa: BLE001 (a failure of another kind is not this one)
        return False
    return False


def _slope_with_gradients(func, t, y):
    """``evaluate_with_gradients(func, t, y)``, or None where that fails too (the field's failure is another)."""
    try:
        return evaluate_with_gradients(func, t, y)
    except Exception:  # noqa: BLE001 (the first failure is the one to report)
        return None


def _leaf(y):
    if isinstance(y, tuple):
        return tuple(_leaf(part) for part in y)
    return graph_input(y).detach().requires_grad_(True)


def _keep(tensor):
    return tensor


def _detached(value):
    if isinstance(value, tuple):
        return tuple(_detached(part) for part in value)
    return value.detach() if isinstance(value, torch.Tensor) else value
