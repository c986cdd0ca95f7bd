"""The adaptive implicit loop (solvers/implicit/adaptive.py) is written once, over row ops: ``TorchOps`` for a
batch and ``FloatOps`` for the host path's single CPU row (Python floats, NumPy stage kernels). The same row
must take the same steps under both."""

import math

import numpy as np
import pytest
import torch

import node_rl
from node_rl.solvers.implicit import esdirk_tableaux, row_ops
from node_rl.solvers.implicit.esdirk import Esdirk
from node_rl.solvers.implicit.method import host_serves
from node_rl.solvers.implicit.radau import Radau5
from node_rl.solvers.registry import SolveConfig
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
# One problem is sensitive to rounding: on OREGO a few of radau5's error tests land within rounding of 1, and
# NumPy's LAPACK (OpenBLAS) rounds the LU solves otherwise than torch's (MKL) and than the fused iteration's
# inverse, so a rejection or three come and go (measured: 965/43 against 963/40 steps/rejections on the fused
# kernel, 965/42 on torch's split one; the loop before it was written once gave the same). These bounds hold that.
ROUNDING_SENSITIVE = {("OREGO", "radau5"): dict(steps=0.005, rejected=5, nfe=0.01)}
INTEGRATORS = {"radau5": Radau5, "kvaerno5": lambda: Esdirk(esdirk_tableaux.KVAERNO5),
               "kvaerno3": lambda: Esdirk(esdirk_tableaux.KVAERNO3)}


def _run_both(problem, method):
    """The same single row through the loop on FloatOps (the host run) and on TorchOps (the batched run)."""
    field, y0, end, atol = PROBLEMS[problem]
    integrator = INTEGRATORS[method]()
    config = SolveConfig(method=method, rtol=1e-6, atol=atol, step_size=None, options={})
    t = torch.tensor([0.0, end / 2, end], dtype=F64)
    results = []
    for run in (integrator.host_run, integrator.batched_run):
        setup = integrator.setup(field, torch.tensor(y0, dtype=F64), t, config)
        with torch.no_grad():
            results.append(run(setup, t, config, False, integrator.tableau).solve())
    return results


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("problem", list(PROBLEMS))
def test_one_row_takes_the_same_steps_on_float_ops_and_on_torch_ops(problem, method):
    (host, _, host_stats), (torch_outputs, _, torch_stats) = _run_both(problem, method)
    counts = [(int(stats.steps), int(stats.rejected), int(stats.nfe)) for stats in (host_stats, torch_stats)]
    bounds = ROUNDING_SENSITIVE.get((problem, method))
    if bounds is None:
        assert counts[0] == counts[1]
    else:
        (steps, rejected, nfe), (torch_steps, torch_rejected, torch_nfe) = counts
        assert abs(steps - torch_steps) <= bounds["steps"] * torch_steps
        assert abs(rejected - torch_rejected) <= bounds["rejected"]
        assert abs(nfe - torch_nfe) <= bounds["nfe"] * torch_nfe
    assert host.dtype == torch_outputs.dtype and host.shape == torch_outputs.shape
    torch.testing.assert_close(host, torch_outputs, rtol=1e-6, atol=1e-10)


def _solve(problem, method, batch=None):
    field, y0, end, atol = PROBLEMS[problem]
    y0 = torch.tensor(y0, dtype=F64)
    if batch:
        y0 = y0.expand(batch, -1).clone()
    with torch.no_grad():
        return node_rl.solve(field, y0, torch.tensor([0.0, end], dtype=F64), method, rtol=1e-6, atol=atol,
                             return_stats=True)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("problem", ["Robertson", "HIRES"])
def test_a_single_row_equals_the_same_row_solved_by_the_batched_loop(problem, method):
    solo, solo_stats = _solve(problem, method)
    pair, pair_stats = _solve(problem, method, batch=2)  # two rows: the torch loop
    assert pair_stats.steps.tolist() == [int(solo_stats.steps)] * 2
    assert pair_stats.rejected.tolist() == [int(solo_stats.rejected)] * 2
    torch.testing.assert_close(pair[:, 0], solo, rtol=1e-9, atol=1e-14)


def test_which_solves_take_the_host_path():
    def served(y0, **options):
        config = SolveConfig(method="kvaerno5", rtol=1e-6, atol=1e-9, step_size=None, options=options)
        setup = Esdirk(esdirk_tableaux.KVAERNO5).setup(lambda t, y: -y, y0, torch.tensor([0.0, 1.0]), config)
        return host_serves(setup, config)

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


SPECIAL = [0.0, -0.0, 1e-300, 0.5, 1.0, 3.0, 1e300, math.inf, -math.inf, math.nan, -2.0]
BINARY = ["minimum", "maximum", "divide"]  # both sides per row
AGAINST_A_SCALAR = ["clamp_max", "clamp_min", "power"]  # a per-row value against a Python number


@pytest.mark.parametrize("name", BINARY + AGAINST_A_SCALAR)
def test_float_ops_answer_as_torch_ops_do_on_special_values(name):
    float_op, torch_op = getattr(row_ops.FloatOps, name), getattr(row_ops.TorchOps, name)
    pairs = [(a, b) for a in SPECIAL for b in SPECIAL if not (name == "power" and a < 0)]  # powers: base >= 0
    got = [float_op(a, b) for a, b in pairs]
    if name in BINARY:
        want = torch_op(torch.tensor([a for a, _ in pairs], dtype=F64), torch.tensor([b for _, b in pairs],
                                                                                   dtype=F64)).tolist()
    else:
        want = [float(torch_op(torch.tensor([a], dtype=F64), b)[0]) for a, b in pairs]
    mismatches = [(pair, g, w) for pair, g, w in zip(pairs, got, want) if not (g == w or (g != g and w != w))]
    assert not mismatches


def test_a_python_number_over_a_row_value_rounds_as_torch_rounds_it():
    # torch divides a Python scalar by a tensor as scalar * (1 / tensor): FloatOps must too
    values = list(np.random.default_rng(0).uniform(0.1, 10.0, 200)) + [0.0, -0.0, math.inf, math.nan]
    want = row_ops.TorchOps.scalar_over(18.9, torch.tensor(values, dtype=F64)).tolist()
    got = [row_ops.FloatOps.scalar_over(18.9, v) for v in values]
    assert np.array_equal(np.array(got), np.array(want), equal_nan=True)


def test_the_newton_monitor_answers_alike_for_one_row_and_for_a_batch():
    from node_rl.solvers.implicit.newton import NewtonMonitor, OneRowMonitor
    norms = [[1e-2, 1e-4, 1e-7, 1e-9], [1.0, 2.0, 0.1, 0.1], [math.nan, 1.0, 1.0, 1.0], [1e-12, 1.0, 1.0, 1.0],
             [1.0, 1.0, 1.0, 1.0], [1.0, 0.9, 0.81, 0.7]]
    rows = len(norms)
    batches = [NewtonMonitor(row_ops.TorchOps, torch.zeros(rows, dtype=torch.bool),
                             torch.full((rows,), math.nan, dtype=F64), tol=1e-3, max_iterations=4),
               NewtonMonitor(row_ops.NumpyOps, np.zeros(rows, dtype=bool), np.full(rows, math.nan), tol=1e-3,
                             max_iterations=4)]
    singles = [NewtonMonitor(row_ops.FloatOps, False, math.nan, tol=1e-3, max_iterations=4) for _ in norms]
    # The host path's kernel: the same tests as branches (newton.OneRowMonitor)
    kernels = [OneRowMonitor(False, tol=1e-3, max_iterations=4) for _ in norms]
    for k in range(4):
        want = [single.observe(k, row[k]) for single, row in zip(singles, norms)]
        assert batches[0].observe(k, torch.tensor([row[k] for row in norms], dtype=F64)).tolist() == want
        assert batches[1].observe(k, np.array([row[k] for row in norms])).tolist() == want
        assert [kernel.observe(k, row[k]) for kernel, row in zip(kernels, norms)] == want
        assert [kernel.done for kernel in kernels] == [single.done for single in singles]
    for kernel, single in zip(kernels, singles):
        assert (kernel.converged, kernel.iterations, kernel.finite) == (single.converged, single.iterations,
                                                                         single.finite)
        assert np.array_equal([kernel.rate, kernel.last_norm], [single.rate, single.last_norm], equal_nan=True)
    for batch in batches:
        assert batch.converged.tolist() == [single.converged for single in singles]
        assert batch.iterations.tolist() == [single.iterations for single in singles]
        assert batch.finite.tolist() == [single.finite for single in singles]
        assert np.array_equal(np.asarray(batch.rate), [single.rate for single in singles], equal_nan=True)
    # the first converges, the second diverges (rate 2), the third is non-finite, the fourth is at the noise
    # floor at once, the fifth stalls (rate 1), the sixth contracts too slowly for the iterations left
    assert [single.converged for single in singles] == [True, False, False, True, False, False]
    assert [single.finite for single in singles] == [True, True, False, True, True, True]


def test_the_host_path_s_one_row_monitor_decides_as_the_shared_monitor_on_random_norms():
    from node_rl.solvers.implicit.newton import NewtonMonitor, OneRowMonitor
    generator = np.random.default_rng(1)
    specials = [0.0, math.inf, math.nan, 1e-5, 1.0]
    for _ in range(500):
        norms = [float(value) for value in 10.0 ** generator.uniform(-8, 1, 6)]
        for slot in generator.choice(6, size=generator.integers(0, 3), replace=False):
            norms[slot] = specials[generator.integers(len(specials))]
        start_done = bool(generator.random() < 0.1)
        shared = NewtonMonitor(row_ops.FloatOps, start_done, math.nan, tol=1e-3)
        kernel = OneRowMonitor(start_done, tol=1e-3)
        for k, norm in enumerate(norms):
            assert shared.all_done() == kernel.all_done()
            if shared.all_done():
                break
            assert shared.observe(k, norm) == kernel.observe(k, norm), norms
        assert (shared.converged, shared.iterations, shared.finite) == (kernel.converged, kernel.iterations,
                                                                         kernel.finite), norms
        assert np.array_equal([shared.rate, shared.last_norm], [kernel.rate, kernel.last_norm], equal_nan=True)
