"""Stiff test problems with published or tightly computed reference solutions."""

from __future__ import annotations

import numpy as np
import torch

from node_rl.bench import stiff_problems
# The fields themselves are the stiff bench's (node_rl.bench.stiff_problems); the references below are published.
from node_rl.bench.stiff_problems import (orego, orego_jacobian, orego_numpy, robertson,  # noqa: F401
                                          robertson_numpy, van_der_pol)


ROBERTSON_Y0 = (1.0, 0.0, 0.0)


def van_der_pol_numpy(mu):
    return stiff_problems.van_der_pol_numpy(mu)[0]


VAN_DER_POL_Y0 = (2.0, 0.0)
# mu = 1000 at t = 2000 (the reference value).
VAN_DER_POL_1000_AT_2000 = np.array([1.706167732170469, -8.928097010248125e-4])


def hires(t, y):
    y1, y2, y3, y4, y5, y6, y7, y8 = y.unbind(-1)
    return torch.stack([
        -1.71 * y1 + 0.43 * y2 + 8.32 * y3 + 0.0007,
        1.71 * y1 - 8.75 * y2,
        -10.03 * y3 + 0.43 * y4 + 0.035 * y5,
        8.32 * y2 + 1.71 * y3 - 1.12 * y4,
        -1.745 * y5 + 0.43 * y6 + 0.43 * y7,
        -280 * y6 * y8 + 0.69 * y4 + 1.71 * y5 - 0.43 * y6 + 0.69 * y7,
        280 * y6 * y8 - 1.81 * y7,
        -280 * y6 * y8 + 1.81 * y7,
    ], dim=-1)


HIRES_Y0 = (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0057)
HIRES_END = 321.8122
# Published reference (Hairer & Wanner; the IVP test set of Mazzia and Magherini).
HIRES_AT_END = np.array([0.7371312573325668e-3, 0.1442485726316185e-3, 0.5888729740967575e-4,
                         0.1175651343283149e-2, 0.2386356198831331e-2, 0.6238968252742796e-2,
                         0.2849998395185769e-2, 0.2850001604814231e-2])


OREGO_Y0 = (1.0, 2.0, 3.0)
OREGO_END = 360.0
# Published reference (Hairer & Wanner; the IVP test set of Mazzia and Magherini, orego.F).
OREGO_AT_END = np.array([0.1000814870318523e1, 0.1228178521549917e4, 0.1320554942846706e3])
