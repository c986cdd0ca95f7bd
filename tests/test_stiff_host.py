"""The host path of the adaptive implicit methods (solvers/implicit/host): one small row on the CPU, its
bookkeeping in Python floats and NumPy. It must take the steps the batched torch loop takes."""

import math

import numpy as np
import pytest
import torch

import node_rl
from node_rl.solvers.implicit.host import loop as host
from stiff_problems import (HIRES_END, HIRES_Y0, OREGO_END, OREGO_Y0, ROBERTSON_Y0, VAN_DER_POL_Y0, hires, orego,
                            robertson, van_der_pol)

F64 = torch.float64
METHODS = ["radau5", "kvaerno5", "kvaerno3"]
PROBLEMS = {  # name: (field, y0, end, atol); rtol 1e-6 throughout, as in the stiff bench
    "Robertson": (robertson, ROBERTSON_Y0, 1e5, 1e-10),
    "Van der Pol": (van_der_pol(1000.0), VAN_DER_POL_Y0, 2000.0, 1e-6),
    "OREGO": (orego, OREGO_Y0, OREGO_END, 1e-6),
    "HIRES": (hires, HIRES_Y0, HIRES_END, 1e-6),
}
# (accepted, rejected, nfe) of the batched torch loop before the host path existed (commit a6d42b8, 2-core AMD
# EPYC, torch 2.13.0+cpu): what issue 29 asked to keep while making each step cheaper.
BEFORE = {
    ("Robertson", "radau5"): (188, 4, 1532), ("Robertson", "kvaerno5"): (84, 29, 1866),
    ("Robertson", "kvaerno3"): (656, 2, 4951),
    ("Van der Pol", "radau5"): (613, 29, 5267), ("Van der Pol", "kvaerno5"): (293, 58, 6373),
    ("Van der Pol", "kvaerno3"): (2286, 38, 16936),
    ("OREGO", "radau5"): (962, 39, 8883), ("OREGO", "kvaerno5"): (488, 38, 10949),
    ("OREGO", "kvaerno3"): (3773, 22, 28481),
    ("HIRES", "radau5"): (81, 2, 801), ("HIRES", "kvaerno5"): (47, 7, 1011), ("HIRES", "kvaerno3"): (236, 0, 1794),
}
# The steps are the same decisions in the same order; the evaluations may differ by a Newton iteration or a
# Jacobian here and there, because NumPy's LAPACK/BLAS (OpenBLAS) round the LU solves and norms otherwise than
# torch's (MKL): OREGO radau5 takes one Jacobian more (8884 evaluations). 0.1% bounds that noise.
NFE_NOISE = 1e-3


def _solve(problem, method, batch=None):
    field, y0, end, atol = PROBLEMS[problem]
    y0 = torch.tensor(y0, dtype=F64)
    if batch:
        y0 = y0.expand(batch, -1).clone()
    with torch.no_grad():
        return node_rl.solve(field, y0, torch.tensor([0.0, end], dtype=F64), method, rtol=1e-6, atol=atol,
                             return_stats=True)


@pytest.mark.parametrize("problem,method", list(BEFORE))
def test_the_host_path_takes_the_steps_the_batched_loop_took(problem, method):
    accepted, rejected, nfe = BEFORE[problem, method]
    _, stats = _solve(problem, method)
    assert (int(stats.steps), int(stats.rejected)) == (accepted, rejected)
    assert abs(int(stats.nfe) - nfe) <= NFE_NOISE * nfe


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("problem", ["Robertson", "HIRES"])
def test_a_single_row_equals_the_same_row_solved_by_the_batched_loop(problem, method):
    solo, solo_stats = _solve(problem, method)
    pair, pair_stats = _solve(problem, method, batch=2)  # two rows: the torch loop
    assert pair_stats.steps.tolist() == [int(solo_stats.steps)] * 2
    assert pair_stats.rejected.tolist() == [int(solo_stats.rejected)] * 2
    torch.testing.assert_close(pair[:, 0], solo, rtol=1e-9, atol=1e-14)


def test_which_solves_take_the_host_path():
    from node_rl.solvers.implicit import esdirk_tableaux
    from node_rl.solvers.implicit.esdirk import Esdirk
    from node_rl.solvers.registry import SolveConfig

    def served(y0, **options):
        config = SolveConfig(method="kvaerno5", rtol=1e-6, atol=1e-9, step_size=None, options=options)
        setup = Esdirk(esdirk_tableaux.KVAERNO5).setup(lambda t, y: -y, y0, torch.tensor([0.0, 1.0]), config)
        return host.serves(setup, config)

    assert served(torch.ones(3, dtype=F64)) and served(torch.ones(3)) and served(torch.ones(1, 3))
    assert not served(torch.ones(2, 3))  # a batch: the torch loop, every row with its own step
    assert not served(torch.ones(3), jvp=lambda t, y, v: -v)  # matrix-free: GMRES on torch


def test_a_batch_of_one_row_keeps_its_batch_shape_and_per_row_counts():
    ys, stats = node_rl.solve(van_der_pol(5.0), torch.tensor([VAN_DER_POL_Y0], dtype=F64),
                              torch.tensor([0.0, 1.0, 2.0], dtype=F64), "radau5", rtol=1e-6, atol=1e-8,
                              return_stats=True)
    solo, solo_stats = node_rl.solve(van_der_pol(5.0), torch.tensor(VAN_DER_POL_Y0, dtype=F64),
                                     torch.tensor([0.0, 1.0, 2.0], dtype=F64), "radau5", rtol=1e-6, atol=1e-8,
                                     return_stats=True)
    assert ys.shape == (3, 1, 2) and stats.steps.shape == (1,) and solo_stats.steps.shape == ()
    assert torch.equal(ys[:, 0], solo) and int(stats.steps[0]) == int(solo_stats.steps)


def test_float32_on_the_host_path_matches_the_float64_solution():
    field, y0, end, atol = PROBLEMS["HIRES"]
    t = torch.tensor([0.0, end])
    ys32 = node_rl.solve(field, torch.tensor(y0), t, "radau5", rtol=1e-4, atol=1e-7)
    ys64 = node_rl.solve(field, torch.tensor(y0, dtype=F64), t.double(), "radau5", rtol=1e-8, atol=1e-12)
    assert ys32.dtype == torch.float32
    assert np.max(np.abs(ys32[-1].double().numpy() - ys64[-1].numpy()) / np.abs(ys64[-1].numpy())) < 1e-2


def test_the_helpers_keep_torchs_semantics():
    assert math.isnan(host.nan_min(math.nan, 1.0)) and math.isnan(host.nan_max(2.0, math.nan))
    assert host.power(0.0, -0.25) == math.inf and host.power(16.0, 0.25) == 2.0
    # torch rounds a Python scalar over a tensor as scalar * (1 / tensor): the host path must too
    values = np.random.default_rng(0).uniform(0.1, 10.0, 200)
    expected = (18.9 / torch.from_numpy(values)).tolist()
    assert [host.scalar_over(18.9, v) for v in values] == expected
