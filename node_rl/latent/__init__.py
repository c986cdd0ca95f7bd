"""``LatentODEBlock`` (encoder -> neural ODE -> decoder) and its parts, one module each: the block itself
(``block``), its layers (``layers``), its input checks (``checks``), its run-time state (``runtime``) and its
speed layer (``fast_paths``). The block imports only ``node_rl.solvers`` of node-rl (an import contract).
"""

from .block import LatentODEBlock
from .fast_paths import has_hooks
from .layers import LinearTanh, TimeDependentField

__all__ = ["LatentODEBlock", "LinearTanh", "TimeDependentField", "has_hooks"]
