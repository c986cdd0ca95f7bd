"""The stiff bench's optional diffrax anchor (node_rl/bench/stiff_diffrax.py) and its checks table."""

import importlib.util

import numpy as np
import pytest
import scipy.integrate

from node_rl.bench import stiff, stiff_diffrax
from node_rl.bench.stiff_problems import problems


def test_without_jax_the_anchor_says_what_is_missing(monkeypatch):
    real_find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *args: None if name == "jax" else real_find_spec(name, *args))
    reason = stiff_diffrax.unavailable()  # diffrax may be missing too ("jax and diffrax not installed ...")
    assert reason.startswith("jax ") and "not installed" in reason and "node-rl[bench]" in reason


@pytest.mark.skipif(stiff_diffrax.unavailable() is not None, reason="jax and diffrax (the bench extra) not installed")
def test_diffrax_kvaerno5_solves_robertson_as_scipy_does():
    robertson = problems()[0]
    result = stiff_diffrax.solve_problem(robertson, 1e-6, repeats=1)
    reference = scipy.integrate.solve_ivp(robertson.field_numpy, (0.0, robertson.end), robertson.y0, method="Radau",
                                          rtol=1e-10, atol=1e-14, jac=robertson.jacobian_numpy).y[:, -1]
    assert np.max(np.abs(np.array(result["final"]) - reference) / np.abs(reference)) < 1e-4
    assert result["steps"] > 0 and result["seconds"] > 0 and result["nfe"] is None


def test_the_checks_hold_each_method_to_scipy_and_to_its_own_floor():
    def timings(seconds):
        return dict(seconds=seconds, steps=100, rejected=0, error=1e-6)

    results = {"scipy Radau": timings(1.0), "radau5": timings(2.4), "radau5 + jac": timings(2.0),
               "kvaerno5": timings(2.2), "kvaerno3": timings(5.0),
               "floor radau5": dict(seconds=1.0), "floor kvaerno5": dict(seconds=1.0)}
    checks = {name: met for name, _, _, met in stiff.single_problem_checks({"P": results})}
    assert checks["radau5 / scipy Radau wall time, P"] is True  # 2.4 <= 2.5
    assert checks["kvaerno5 / scipy Radau wall time, P"] is False  # 2.2 > 2.0
    floor_checks = [met for name, _, _, met in stiff.single_problem_checks({"P": results}) if "its floor" in name]
    assert floor_checks == [False, False]  # 2.2 and 2.4 times their floors, both above 2.0
