"""The most of each size and count setting a run may ask for, checked before any folder is made or network
built: ``--hidden 1e12`` or ``--ode-steps 1e20`` is one line naming the bound and the memory it would take,
not an allocation that fails (or a torch integer that overflows) after the run folder is written.

Two kinds of bound:

- memory: the sizes (``hidden``, ``latent_dim``, ``ode_hidden``, ``ode_steps``, ``num_envs``, ``num_steps``,
  ``update_epochs``) imply memory for the networks, the rollout and the update (``memory_estimate``); the
  whole must fit in this machine's physical memory, and the refusal names the setting that is furthest
  above what would fit, with the most that would (the others as given);
- plain caps, for counts whose size is time rather than memory (an ODE step is field evaluations on every
  forward pass) or that torch keeps in 64 bits (seeds, thread counts).

``python -m node_rl.ppo``, ``compare --set`` and compare's variants (``NAME@KEY=VALUE``) all reach these
through ``checks.checked``, so one setting is bounded the same way however it was given.
"""

from __future__ import annotations

import decimal
import functools
import os
from fractions import Fraction

from ..adapters.distributions import action_head
from ..adapters.spaces import observation_size
from .outcomes import BadRequest
from .memory_estimate import GROWS_WITH, SIZE_SETTINGS, Shapes, Sizes, parts
from ..dataclass_cli import flag

# A budget beyond any run (a million steps a second for eleven days): a larger one is a typo, such as 1e26.
MAX_TIMESTEPS = 10**12
# When the machine will not say how much memory it has: enough that only an absurd size is refused.
FALLBACK_MEMORY = 2**46  # 64 TiB

# Counts with no memory meaning: (the most allowed, why).
COUNT_CAPS = {
    "total_timesteps": (MAX_TIMESTEPS, "the paper's longest run is 30M"),
    "max_episode_steps": (MAX_TIMESTEPS, "an episode cannot outlast the longest budget"),
    "checkpoint_every": (MAX_TIMESTEPS, "no run has that many updates, and every run writes one at its end"),
    "torch_threads": (1024, "more threads than any machine has cores"),
    "seed": (2**63 - 1, "torch and NumPy keep seeds in 64 bits"),
}
# Sizes that also cost time: above these a run is absurd even where memory would hold it.
SIZE_CAPS = {
    # The paper takes 1 to 16. Each rk4 step is 4 field evaluations on every forward pass: at 10,000 steps the
    # policy takes about a second to act once on a CPU, and at 100,000 a tiny run of 64 steps takes an hour.
    "ode_steps": (10_000, "the most ODE steps a forward pass may take; the paper takes 1 to 16"),
    "num_envs": (4096, "environments are stepped one after another, or in a subprocess each with --vector async"),
    "update_epochs": (10_000, "passes over each batch; the presets take 4 and 10"),
}


@functools.lru_cache(maxsize=1)
def machine_memory() -> int:
    """This machine's physical memory in bytes (``FALLBACK_MEMORY`` where the system does not say)."""
    try:
        memory = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):  # no sysconf (Windows), or a name this system lacks
        return FALLBACK_MEMORY
    return memory if memory > 0 else FALLBACK_MEMORY


def size_text(size: int) -> str:
    """``23.5 GiB``; sizes past the units as ``3.2e+25 bytes`` (exact for any int: no float overflow)."""
    for power, unit in enumerate(("bytes", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB", "ZiB", "YiB")):
        if size < 1024 ** (power + 1):
            return f"{size:,} bytes" if power == 0 else f"{size / 1024 ** power:.1f} {unit}"
    return f"{decimal.Decimal(size):.1e} bytes"


def count_text(value: int) -> str:
    """A setting's value as a refusal shows it: with thousands separators, or as ``1.000e+100`` from 40 digits
    on, so that the refusal of a value of thousands of digits stays a line one can read."""
    return f"{value:,}" if value < 10**39 else f"{decimal.Decimal(value):.3e}"


def _over_cap(name: str, value: int, cap: int, why: str) -> BadRequest:
    return BadRequest(f"{flag(name)} must be at most {cap:,} ({why}); got {count_text(value)}")


def check_counts(config) -> None:
    """The plain caps of counts whose size is not memory (set ones only: None is a default)."""
    for name, (cap, why) in COUNT_CAPS.items():
        value = getattr(config, name)
        if value is not None and value > cap:
            raise _over_cap(name, value, cap, why)


def shapes_of(config, observation_space, action_space) -> Shapes:
    """The sizes the environment and the solver fix (ValueError for a space the networks do not take)."""
    head = action_head(action_space)  # a few parameters at most: the space's, not the settings' size
    action_dims = 1
    for dim in head.action_shape:
        action_dims *= dim
    stages = 1
    if config.policy == "node":
        from .. import solvers
        stages = max(1, solvers.info(config.solver).order)  # an explicit method of order p <= 4 has p stages
    return Shapes(observation_size(observation_space), head.param_size, action_dims,
                  sum(p.numel() for p in head.parameters()), stages)


def _settings_of(sizes: Sizes) -> tuple:
    return tuple(name for name in SIZE_SETTINGS if getattr(sizes, name) is not None
                 and not (sizes.policy == "mlp" and name in ("latent_dim", "ode_hidden", "ode_steps")))


def _largest_fitting(sizes: Sizes, shapes: Shapes, name: str, memory: int) -> int:
    """The largest value of ``name`` below its own whose run fits in ``memory``; 0 if even 1 does not."""
    low, high = 0, getattr(sizes, name)  # fits(low) or low == 0; not fits(high)
    while high - low > 1:
        middle = (low + high) // 2
        if sum(parts(sizes._replace(**{name: middle}), shapes).values()) <= memory:
            low = middle
        else:
            high = middle
    return low


def check_fits(config, shapes: Shapes, memory: int = 0, explicit=()) -> None:
    """BadRequest when the run's sizes would take more than ``memory`` (default: this machine's), naming
    the setting furthest above its bound (of those in ``explicit``, the ones the user gave, if any is);
    then the caps of sizes that also cost time."""
    memory = memory or machine_memory()
    sizes = Sizes.of(config)
    estimate = parts(sizes, shapes)
    if sum(estimate.values()) > memory:
        raise _does_not_fit(sizes, shapes, estimate, memory, set(explicit))
    for name, (cap, why) in SIZE_CAPS.items():
        value = getattr(config, name)
        if value is not None and value > cap:
            raise _over_cap(name, value, cap, why)


def _bounds(sizes: Sizes, shapes: Shapes, memory: int) -> dict:
    """``{setting: (its value, the most that fits, its bound)}`` for each setting whose lowering alone
    would fit; the bound is the smaller of what fits and its cap."""
    bounds = {}
    for name in _settings_of(sizes):
        value, fit = getattr(sizes, name), _largest_fitting(sizes, shapes, name, memory)
        if fit >= 1:
            bounds[name] = (value, fit, min(fit, SIZE_CAPS.get(name, (fit,))[0]))
    return bounds


def _does_not_fit(sizes: Sizes, shapes: Shapes, estimate: dict, memory: int, explicit: set) -> BadRequest:
    machine = f"more than this machine's {size_text(memory)} of memory"
    bounds = _bounds(sizes, shapes, memory)
    if not bounds:  # no one setting alone: name the largest part and what it grows with
        part = max(estimate, key=estimate.get)
        lower = [flag(name) for name in GROWS_WITH[part] if name in _settings_of(sizes)]
        return BadRequest(f"these settings would take about {size_text(sum(estimate.values()))} in all "
                          f"({size_text(estimate[part])} for {part}), {machine}; lower {', '.join(lower)}")
    given = [name for name in bounds if name in explicit] or list(bounds)
    name = max(given, key=lambda name: Fraction(bounds[name][0], bounds[name][2]))  # furthest above its bound
    value, fit, bound = bounds[name]
    part = max((part for part in estimate if name in GROWS_WITH[part]), key=estimate.get)
    allowed = (f"at most {fit:,} fits, with the other settings as given" if bound == fit
               else f"at most {bound:,} is allowed ({SIZE_CAPS[name][1]})")
    return BadRequest(f"{flag(name)} {count_text(value)} would take about {size_text(estimate[part])} for {part}, "
                      f"{machine}; {allowed}")


def check_sizes(config, observation_space, action_space, memory: int = 0, explicit=()) -> None:
    """``check_fits`` for a resolved config and its environment's spaces (ValueError for unsupported ones)."""
    check_fits(config, shapes_of(config, observation_space, action_space), memory, explicit)
