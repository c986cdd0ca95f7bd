"""The speed layer of ``LatentODEBlock`` and its layers: the same ops as the plain modules, in the same order
(so the same bits), at less Python per call.

At a rollout's batch of one, Python costs as much as the arithmetic: each ``nn.Module`` call about 3-5 us,
each ``nn.Module.__getattr__`` about 1 us, as much as a small matmul. So the layers' forwards read their
tensors straight from torch's private ``_parameters``/``_modules`` dicts and call the functional ops; the
``bind_*`` functions (behind each class's ``bound()``) take the weights' transposes once for a solve or a
rollout; ``bind_block`` steps the in-house fixed-grid stepper directly; ``traced_integrate`` is the path
torch.compile traces whole. ``has_hooks`` says when a module must be called after all (it reads torch's
private hook globals, as ``Module.__call__`` does). The model classes keep thin methods that delegate here.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import nn
from torch.nn import functional as F

from .checks import check_rows
from ..solvers.validation import all_finite


def has_hooks(module: nn.Module) -> bool:
    """Whether calling ``module`` would run hooks (its own or global ones), as ``Module.__call__`` checks."""
    from torch.nn.modules import module as module_impl
    return bool(module._forward_hooks or module._forward_pre_hooks or module._backward_hooks
                or module._backward_pre_hooks or module_impl._global_forward_hooks
                or module_impl._global_forward_pre_hooks or module_impl._global_backward_hooks
                or module_impl._global_backward_pre_hooks)


# The layers (layers.py).

def field_forward(field: nn.Module, t: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
    """``TimeDependentField.forward``: ``W2 tanh(W1 h + t w + b1) + b2``."""
    # The solver calls this once per stage, and at small batches Python costs as much as the arithmetic:
    # the layers' tensors are read straight from their dicts (nn.Module.__getattr__ costs about 1 us a
    # lookup, as much as a small matmul) and passed to F.linear instead of calling the layers.
    inner, outer = field._modules["input"]._parameters, field._modules["output"]._parameters
    hidden = torch.addcmul(F.linear(h, inner["weight"], inner["bias"]), t, field._parameters["time"])
    return F.linear(torch.tanh(hidden), outer["weight"], outer["bias"])


def bind_field(field: nn.Module) -> Callable[[torch.Tensor, torch.Tensor], torch.Tensor]:
    """A ``TimeDependentField`` as a plain function of ``(t, h)`` for one solve, with the weights' transposes
    taken once instead of at every stage: ``F.linear`` on a 2-d input is ``addmm(bias, x, weight.t())``, so
    calling ``addmm`` with the transposes made beforehand gives the same bits for less (an RK4 step has four
    stages). Built per solve, so that the transposes are views of the current weights in the current
    autograd graph."""
    inner, outer = field._modules["input"]._parameters, field._modules["output"]._parameters
    first_bias, time_weight, second_bias = inner["bias"], field._parameters["time"], outer["bias"]
    first_t, second_t = inner["weight"].t(), outer["weight"].t()

    def bound_field(t: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        if h.ndim != 2:  # F.linear's other path (matmul, then the bias)
            return field.forward(t, h)
        hidden = torch.addcmul(torch.addmm(first_bias, h, first_t), t, time_weight)
        return torch.addmm(second_bias, torch.tanh(hidden), second_t)
    return bound_field


def linear_tanh_forward(layer: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``LinearTanh.forward``: ``tanh(W x + b)`` with the ``nn.Linear`` child's tensors read from its dict and
    passed to ``F.linear``, without the two child calls (each ``nn.Module`` call costs about 3 us, as much as
    the linear layer at a rollout's batch of one)."""
    linear = layer._modules["0"]._parameters
    return torch.tanh(F.linear(x, linear["weight"], linear["bias"]))


def bind_linear_tanh(layer: nn.Module) -> Callable[[torch.Tensor], torch.Tensor]:
    """A ``LinearTanh`` as a plain function while its weights keep their values (a rollout), with the transpose
    ``F.linear`` takes on every call taken once: ``addmm(bias, x, weight.t())`` is ``F.linear`` on a 2-d input,
    so the bits are the same."""
    linear = layer._modules["0"]._parameters
    weight_t, bias = linear["weight"].t(), linear["bias"]
    return lambda x: torch.tanh(torch.addmm(bias, x, weight_t)) if x.ndim == 2 else layer.forward(x)


# The block (block.py).

def check_block_rows(block: nn.Module, x) -> None:
    """``check_rows`` against the block's encoder weight, read from the dicts (no ``__getattr__``)."""
    check_rows(x, block._modules["encoder"]._modules["0"]._parameters["weight"])


def integrand(block: nn.Module):
    """The block's field as its solve takes it, and the parameters a backsolve adjoint needs (else None)."""
    field = block._modules["field"]
    params = tuple(p for p in field.parameters() if p.requires_grad) if block.adjoint == "backsolve" else None
    # Module.__call__ costs about 5 us, once per stage: call the bound field unless a hook needs the call
    # (or an adjoint, which solves again later, needs the module).
    func = field if block.adjoint is not None or has_hooks(field) else field.bound()
    return func, params


def traced_integrate(block: nn.Module, h0: torch.Tensor) -> torch.Tensor:
    """``h(t1)`` as torch.compile traces it (PPO's --compile), for a block with an in-house fixed-grid stepper:
    the stepper itself, over the grid as Python floats, so that the graph stays whole. The solve's own entry
    would split it twice: reading the times off their tensor and the finiteness check are host syncs. A state
    gone non-finite shows up in what the caller computes from it (PPO checks its loss and the environments'
    observations)."""
    block._last_pass.stats = block._traced_stats
    return block._traceable.traced_advance(block._modules["field"].bound(), h0, 0.0, block.t1,
                                           block._config.options["steps"])


def bind_block(block: nn.Module):
    """A ``LatentODEBlock`` as a plain function of ``x`` while its parameters keep their values (a rollout):
    the layers bound once (see ``bind_linear_tanh``) and, for an in-house fixed-grid method, the stepper called
    directly over the grid ``node_rl.solve`` would use, then checked for finiteness as the solve checks it.
    The same ops as ``forward``, so the same bits, at less Python per call. The block itself where that does
    not hold: other methods, an adjoint, a reconstruction head, hooks."""
    field = block._modules["field"]
    if block._traceable is None or block.reconstruction is not None or has_hooks(field):
        return block
    encode, decode, bound_field = block.encoder.bound(), block.decoder.bound(), field.bound()
    stepper, steps, ends = block._traceable, block._config.options["steps"], {}
    encoder_weight = block._modules["encoder"]._modules["0"]._parameters["weight"]

    def forward(x: torch.Tensor) -> torch.Tensor:
        check_rows(x, encoder_weight)
        h0 = encode(x)
        end = ends.get(h0.dtype)
        if end is None:  # t1 as the solve reads it off the time tensor, in this dtype
            end = ends[h0.dtype] = block._time_span(h0).tolist()[-1]
        latent = stepper.advance(bound_field, h0, 0.0, end, steps, h0)
        if not all_finite(latent):
            return block(x)  # the solve's own path locates the failing step and raises SolverError
        block._last_pass.stats = block._traced_stats
        return decode(latent)
    return forward
