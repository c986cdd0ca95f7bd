"""Every built-in method, put in the registry when ``node_rl.solvers`` is imported.

The in-house explicit methods (euler, midpoint, rk4 and the adaptive dopri5, bosh3 and tsit5) are built at
once: they need nothing but torch. The rest are declared by name and built when one of them is first asked
for (``registry.Provider``), because their modules are slow to import and most programs use none of them:
torchdiffeq's methods (torchdiffeq imports scipy), torchode's (torchode imports sympy), scipy's, and the
in-house implicit methods (the adaptive ones load scipy's LAPACK). ``available()`` and ``info(name)`` give
the same list and records as if all were built at once.
"""

from __future__ import annotations

from . import adaptive_methods, registry
from .backends import torchdiffeq_backend
from .explicit import tableaux
from .explicit.runge_kutta import FIXED_GRID_OPTIONS, FixedGridRK, split_fixed_grid
from .registry import Method, MethodInfo

FIXED_IMPLICIT = ("backward_euler", "implicit_midpoint")
ADAPTIVE_IMPLICIT = ("radau5", "kvaerno5", "kvaerno3")


def register_builtin_methods() -> None:
    in_house = {
        "euler": (tableaux.EULER, "forward Euler, 1 stage"),
        "midpoint": (tableaux.MIDPOINT, "explicit midpoint, 2 stages"),
        "rk4": (tableaux.RK4, "classical Runge-Kutta 4, 4 stages (the paper's eq. 12-16)"),
    }
    for name, (tableau, description) in in_house.items():
        stepper = FixedGridRK(tableau)
        info_record = MethodInfo(name=name, backend="node_rl", order=tableau.order, adaptive=False,
                                 options=FIXED_GRID_OPTIONS, description=description)
        registry.add(Method(info=info_record, integrate=stepper, split=split_fixed_grid, final=stepper.final))
    # The adaptive pairs, each handing what its stepper does not serve to torchdiffeq's own, once asked to.
    for name in adaptive_methods.PAIRS:
        registry.add(adaptive_methods.in_house_method(name))
    registry.provide(torchdiffeq_backend.methods, names=torchdiffeq_backend.PLAIN_NAMES, prefix="torchdiffeq:")
    registry.provide(_torchode_methods, prefix="torchode:")
    registry.provide(_scipy_methods, prefix="scipy:")
    registry.provide(_fixed_implicit_methods, names=FIXED_IMPLICIT)
    registry.provide(_adaptive_implicit_methods, names=ADAPTIVE_IMPLICIT)


def _torchode_methods() -> list:
    from .backends import torchode_backend
    return torchode_backend.methods()


def _scipy_methods() -> list:
    from .backends import scipy_backend
    return scipy_backend.methods()


def _fixed_implicit_methods() -> list:
    from .implicit import tableaux as implicit_tableaux
    from .implicit.fixed import FIXED_IMPLICIT_OPTIONS, FixedStepImplicit

    fixed = {
        "backward_euler": (implicit_tableaux.BACKWARD_EULER, True, "backward Euler: fixed step, first order, L-stable"),
        "implicit_midpoint": (implicit_tableaux.IMPLICIT_MIDPOINT, False,
                              "implicit midpoint: fixed step, second order, A-stable (not L-stable)"),
    }
    methods = []
    for name, (tableau, l_stable, description) in fixed.items():
        integrator = FixedStepImplicit(tableau)
        info_record = MethodInfo(name=name, backend="node_rl", order=tableau.order, adaptive=False, implicit=True,
                                 l_stable=l_stable, options=FIXED_IMPLICIT_OPTIONS, description=description)
        methods.append(Method(info=info_record, integrate=integrator, backsolve=integrator.backsolve,
                              split=split_fixed_grid))
    return methods


def _adaptive_implicit_methods() -> list:
    from .implicit import esdirk_tableaux
    from .implicit.adaptive import DEFAULT_MAX_STEPS
    from .implicit.esdirk import ESDIRK_OPTIONS, Esdirk
    from .implicit.radau import RADAU_OPTIONS, Radau5

    adaptive = {
        "radau5": (Radau5(), 5, RADAU_OPTIONS,
                   "Radau IIA order 5: adaptive, L-stable, each batch row with its own step"),
        "kvaerno5": (Esdirk(esdirk_tableaux.KVAERNO5), 5, ESDIRK_OPTIONS,
                     "Kvaerno 5(4) ESDIRK, 7 stages: adaptive, L-stable, one D x D system per stage, "
                     "each batch row with its own step"),
        "kvaerno3": (Esdirk(esdirk_tableaux.KVAERNO3), 3, ESDIRK_OPTIONS,
                     "Kvaerno 3(2) ESDIRK, 4 stages: adaptive, L-stable, one D x D system per stage, "
                     "each batch row with its own step"),
    }
    methods = []
    for name, (integrator, order, options, description) in adaptive.items():
        info_record = MethodInfo(name=name, backend="node_rl", order=order, adaptive=True, implicit=True,
                                 per_sample=True, l_stable=True, options=options,
                                 budget=("max_steps", DEFAULT_MAX_STEPS), description=description)
        methods.append(Method(info=info_record, integrate=integrator, backsolve=integrator.backsolve))
    return methods
