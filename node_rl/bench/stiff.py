"""Stiff-solver benchmark: ``python -m node_rl.bench stiff``.

Side by side in one run, on the CPU with one thread, at rtol 1e-6:

1. Robertson on [0, 1e5], Van der Pol (mu = 1000) on [0, 2000] and OREGO on [0, 360]:
   accepted steps, rejected steps, function evaluations, wall time and error at the
   last time of ``radau5``, ``kvaerno5`` and ``kvaerno3`` (through ``node_rl.solve``,
   Jacobians by autograd), of ``radau5`` given the analytic Jacobian (``options["jac"]``,
   as scipy gets it), and of scipy's ``Radau`` and ``BDF`` (``solve_ivp`` on numpy
   functions with their analytic Jacobians: scipy at its fastest), and, where ``jax`` and
   ``diffrax`` are installed (the ``bench`` extra), of diffrax's ``Kvaerno5`` under ``jax.jit``
   (``stiff_diffrax.py``; its compile time apart). The error is the largest relative error
   over the components, against scipy Radau at rtol 1e-12. Each of radau5 and kvaerno5 has
   its floor: its own calls of ``func`` and its Jacobians, replayed in bare loops.
2. A batch of Van der Pol problems with mu spread evenly over [100, 1000], each over
   the same stretch of its limit cycle (the scaled form on [0, 2], Hairer & Wanner's
   VDPOL): one ``radau5`` call (and one ``kvaerno5`` call) against a Python loop of
   scipy Radau solves, one per problem. ``--unscaled`` adds the same mu on a common
   unscaled [0, 2000], where small-mu rows run many more cycles than the others and
   the batch waits for them.
3. The stiff neural-ODE case (``node_rl.bench.stiff_latent``): a ``LatentODEBlock`` with
   a stiff latent field, forward and backward with dopri5, radau5 and kvaerno5, and
   its Jacobians through ``torch.func`` and through reverse passes.

Targets (the table at the end; exits non-zero when one is missed): radau5's accepted
steps <= 1.5x scipy Radau's on each problem; wall time / scipy Radau's <= 2.0 for
kvaerno5 and <= 2.5 for radau5 on each problem, and each <= 2x its own floor;
kvaerno5's accepted steps <= 1.5x scipy Radau's at a relative error <= 1e-3; the batch
of 256 at least 40x faster than the loop; in the latent case the ``torch.func`` Jacobian
>= 5x faster than reverse passes, and radau5 or kvaerno5 faster than dopri5.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np
import scipy
import scipy.integrate
import torch

from ..solvers import solve
from ..solvers.implicit.jacobian import TORCH_FUNC, func_row_jacobians, row_jacobians
from .stiff_diffrax import solve_problem as solve_diffrax
from .stiff_diffrax import unavailable as diffrax_unavailable
from .stiff_problems import problems, torch_jacobian, van_der_pol, van_der_pol_numpy

F64 = torch.float64
RTOL = 1e-6
STEP_RATIO_TARGET = 1.5  # radau5's (and kvaerno5's) accepted steps / scipy Radau's, at most
# Wall time / scipy Radau's, at most, on each single problem (issue 29), and ours / our own floor.
WALL_RATIO_TARGETS = {"kvaerno5": 2.0, "radau5": 2.5}
FLOOR_RATIO_TARGET = 2.0
FLOORED = ("radau5", "kvaerno5")  # the methods whose floor is measured (their own calls and Jacobians)
ERROR_TARGET = 1e-3  # kvaerno5's relative error, at most, where its steps are counted
BATCH_SPEEDUP_TARGET = 40.0
OURS = ("radau5", "radau5 + jac", "kvaerno5", "kvaerno3")


def timed(fn, repeats):
    results, seconds = None, []
    for _ in range(repeats):
        start = time.perf_counter()
        results = fn()
        seconds.append(time.perf_counter() - start)
    return results, statistics.median(seconds)


def relative_error(got, want):
    return float(np.max(np.abs(np.asarray(got) - want) / np.abs(want)))


class _CountingField:
    """``func`` with a record of the shapes it was called with."""

    def __init__(self, func):
        self.func, self.shapes = func, []

    def __call__(self, t, y):
        self.shapes.append((tuple(t.shape), tuple(y.shape)))
        return self.func(t, y)


def floor_seconds(problem, repeats, method="radau5"):
    """What ``method``'s solve spends in ``func`` and its Jacobians alone: as many calls of the same shapes (one
    stage, or three stacked) and as many autograd Jacobians, timed in bare loops at the initial state."""
    counting = _CountingField(problem.field)
    with torch.no_grad():
        _, stats = solve(counting, torch.tensor(problem.y0, dtype=F64), torch.tensor([0.0, problem.end], dtype=F64),
                         method, rtol=RTOL, atol=problem.atol, return_stats=True)
    y0 = torch.tensor(problem.y0, dtype=F64)
    inputs = {shape: (torch.zeros(shape[0], dtype=F64), y0.expand(shape[1]).clone()) for shape in set(counting.shapes)}

    def calls():
        for t_shape, y_shape in counting.shapes:
            problem.field(*inputs[(t_shape, y_shape)])

    rows, row_field = y0[None], lambda t, y: problem.field(t[0], y[0])[None]
    # The path the solve took, as its stats say.
    jacobian = func_row_jacobians if stats.jacobian_path == TORCH_FUNC else (lambda *a: row_jacobians(*a)[0])

    def jacobians():
        for _ in range(int(stats.jacobians)):
            jacobian(row_field, torch.zeros(1, dtype=F64), rows)

    with torch.no_grad():
        seconds = timed(calls, repeats)[1]
    return seconds + timed(jacobians, repeats)[1], len(counting.shapes), int(stats.jacobians)


def compare_single_problems(repeats, diffrax_skipped):
    """Rows ``(problem, method, steps, rejected, nfe, seconds, error)`` and, per problem, a dict by method."""
    rows, by_problem = [], {}
    for problem in problems():
        reference = scipy.integrate.solve_ivp(problem.field_numpy, (0.0, problem.end), problem.y0, method="Radau",
                                              rtol=1e-12, atol=problem.atol * 1e-4,
                                              jac=problem.jacobian_numpy).y[:, -1]
        results = {}
        for label in OURS:
            method, options = label.split(" + ")[0], {}
            if label.endswith("+ jac"):
                options = {"jac": torch_jacobian(problem.jacobian_numpy)}

            def ours(method=method, options=options, problem=problem):  # bound now: timed() calls it at once
                with torch.no_grad():
                    return solve(problem.field, torch.tensor(problem.y0, dtype=F64),
                                 torch.tensor([0.0, problem.end], dtype=F64), method, rtol=RTOL, atol=problem.atol,
                                 options=options, return_stats=True)

            ours()  # the first call of a solve pays torch.func's one-time set-up
            (ys, stats), seconds = timed(ours, repeats)
            results[label] = dict(steps=int(stats.steps), rejected=int(stats.rejected), nfe=int(stats.nfe),
                                  seconds=seconds, error=relative_error(ys[-1].numpy(), reference))
        for method in ("Radau", "BDF"):
            solution, seconds = timed(lambda method=method, problem=problem: scipy.integrate.solve_ivp(
                problem.field_numpy, (0.0, problem.end), problem.y0, method=method, rtol=RTOL, atol=problem.atol,
                jac=problem.jacobian_numpy), repeats)
            results[f"scipy {method}"] = dict(steps=len(solution.t) - 1, rejected=None, nfe=solution.nfev,
                                              seconds=seconds, error=relative_error(solution.y[:, -1], reference))
        by_problem[problem.name] = results
        rows += [(problem.name, label, r["steps"], r["rejected"], r["nfe"], r["seconds"], r["error"])
                 for label, r in results.items()]
        for method in FLOORED:
            floor, calls, jacobians = floor_seconds(problem, repeats, method)
            results[f"floor {method}"] = dict(seconds=floor, calls=calls, jacobians=jacobians)
        if diffrax_skipped is None:
            result = solve_diffrax(problem, RTOL, repeats)
            result["error"] = relative_error(result.pop("final"), reference)
            results["diffrax Kvaerno5"] = result
            rows.append((problem.name, "diffrax Kvaerno5", result["steps"], result["rejected"], None,
                         result["seconds"], result["error"]))
    return rows, by_problem


def scaled_van_der_pol(epsilon):
    """Hairer & Wanner's VDPOL: y1' = y2, y2' = ((1 - y1^2) y2 - y1) / epsilon, epsilon = 1 / mu^2.

    On [0, 2] every mu covers the same stretch (about 1.2 periods) of its limit cycle:
    it is the unscaled problem on [0, 2 mu]."""
    def field(t, y):
        return torch.stack([y[..., 1], ((1 - y[..., 0] ** 2) * y[..., 1] - y[..., 0]) / epsilon], dim=-1)
    return field


def scaled_van_der_pol_numpy(epsilon):
    def field(t, y):
        return [y[1], ((1 - y[0] ** 2) * y[1] - y[0]) / epsilon]

    def jacobian(t, y):
        return [[0.0, 1.0], [(-2 * y[0] * y[1] - 1) / epsilon, (1 - y[0] ** 2) / epsilon]]
    return field, jacobian


BATCHES = {
    # name: (torch field of the mu tensor, numpy (field, jac) of one mu, end time, atol)
    "scaled": (lambda mu: scaled_van_der_pol(1 / mu ** 2), lambda mu: scaled_van_der_pol_numpy(1 / mu ** 2), 2.0, 1e-6),
    "unscaled": (van_der_pol, van_der_pol_numpy, 2000.0, 1e-6),
}


def compare_batch(kind, batch, methods=("radau5", "kvaerno5")):
    make_field, make_numpy, end, atol = BATCHES[kind]
    mus = np.linspace(100.0, 1000.0, batch)
    y0 = torch.tensor([[2.0, 0.0]] * batch, dtype=F64)

    def loop():
        finals = []
        for mu in mus:
            field_np, jacobian_np = make_numpy(mu)
            finals.append(scipy.integrate.solve_ivp(field_np, (0.0, end), [2.0, 0.0], method="Radau", rtol=RTOL,
                                                    atol=atol, jac=jacobian_np).y[:, -1])
        return np.array(finals)

    finals, loop_seconds = timed(loop, 1)
    results = dict(batch=batch, end=end, loop_seconds=loop_seconds, methods={})
    for method in methods:
        def ours(method=method):
            with torch.no_grad():
                return solve(make_field(torch.tensor(mus, dtype=F64)), y0, torch.tensor([0.0, end], dtype=F64),
                             method, rtol=RTOL, atol=atol, return_stats=True)

        (ys, stats), seconds = timed(ours, 1)
        deviation = float(np.max(np.abs(ys[-1].numpy() - finals) / (np.abs(finals) + atol / RTOL)))
        results["methods"][method] = dict(seconds=seconds, speedup=loop_seconds / seconds,
                                          steps_min=int(stats.steps.min()), steps_max=int(stats.steps.max()),
                                          attempts=int((stats.steps + stats.rejected).max()), deviation=deviation,
                                          floor=batch_floor_seconds(make_field(torch.tensor(mus, dtype=F64)), y0,
                                                                    end, atol, method))
    return results


def batch_floor_seconds(field, y0, end, atol, method):
    """What a batch solve spends in ``func`` and its Jacobians alone (as ``floor_seconds``, for the whole batch:
    every call and Jacobian is of all rows, finished or not, since ``func`` may hold per-row data)."""
    counting = _CountingField(field)
    with torch.no_grad():
        _, stats = solve(counting, y0, torch.tensor([0.0, end], dtype=F64), method, rtol=RTOL, atol=atol,
                         return_stats=True)
    inputs = {shape: (torch.zeros(shape[0], dtype=F64), y0.expand(shape[1]).clone() if shape[1] == y0.shape
                      else y0.expand(shape[1][0], *y0.shape).clone()) for shape in set(counting.shapes)}

    def calls():
        for shape in counting.shapes:
            field(*inputs[shape])

    rows = y0.shape[0]
    times = torch.zeros(rows, 1, dtype=F64)

    def jacobians():
        for _ in range(int(stats.jacobians)):
            row_jacobians(lambda t, y: field(times, y), times[:, 0], y0)

    with torch.no_grad():
        return timed(calls, 1)[1] + timed(jacobians, 1)[1]


def row_cost(row_counts=(256, 32, 2)):
    """Seconds per attempt of one radau5 call on ``n`` identical scaled Van der Pol rows (mu = 1000), for each
    ``n``: every row takes the same steps, so the difference is what the rows themselves cost, and the most
    that dropping finished rows from a batch could save."""
    make_field, _, end, atol = BATCHES["scaled"]
    per_attempt = {}
    for rows in row_counts:
        mu = torch.full((rows,), 1000.0, dtype=F64)
        y0 = torch.tensor([[2.0, 0.0]] * rows, dtype=F64)

        def ours(mu=mu, y0=y0):
            with torch.no_grad():
                return solve(make_field(mu), y0, torch.tensor([0.0, end], dtype=F64), "radau5", rtol=RTOL,
                             atol=atol, return_stats=True)

        (_, stats), seconds = timed(ours, 2)
        per_attempt[rows] = seconds / int((stats.steps + stats.rejected).max())
    return per_attempt


def print_batch(title, result):
    print(f"\n{title}:")
    print(f"  scipy Radau, Python loop:  {result['loop_seconds']:8.2f} s")
    for method, r in result["methods"].items():
        print(f"  {method}, one call:{' ' * (10 - len(method))}{r['seconds']:8.2f} s   speedup {r['speedup']:.1f}x  "
              f"(accepted steps per row {r['steps_min']} to {r['steps_max']}, {r['attempts']} attempts; largest "
              f"relative difference from scipy at the last time {r['deviation']:.2e}); its func calls and Jacobians "
              f"alone {r['floor']:.2f} s")


def single_problem_checks(by_problem):
    checks = []
    for name, results in by_problem.items():
        radau = results["scipy Radau"]
        checks.append((f"radau5 / scipy Radau accepted steps, {name}", results["radau5"]["steps"] / radau["steps"],
                       f"<= {STEP_RATIO_TARGET}", results["radau5"]["steps"] / radau["steps"] <= STEP_RATIO_TARGET))
    for name, results in by_problem.items():
        scipy_seconds = results["scipy Radau"]["seconds"]
        for method, target in WALL_RATIO_TARGETS.items():
            ratio = results[method]["seconds"] / scipy_seconds
            checks.append((f"{method} / scipy Radau wall time, {name}", ratio, f"<= {target}", ratio <= target))
            floor = results[f"floor {method}"]["seconds"]
            checks.append((f"  {method} / its floor (its func calls + Jacobians alone)", results[method]["seconds"]
                           / floor, f"<= {FLOOR_RATIO_TARGET}", results[method]["seconds"] / floor
                           <= FLOOR_RATIO_TARGET))
            checks.append(("  (reference) that floor / scipy Radau", floor / scipy_seconds, "-", None))
        checks.append(("  (reference) radau5 given the analytic jac / scipy Radau", results["radau5 + jac"]["seconds"]
                       / scipy_seconds, "-", None))
        if "diffrax Kvaerno5" in results:
            diffrax, ours = results["diffrax Kvaerno5"], results["kvaerno5"]
            checks.append(("  (reference) diffrax Kvaerno5 (jit) / kvaerno5 wall time", diffrax["seconds"]
                           / ours["seconds"], "-", None))
            per_attempt = ((diffrax["seconds"] / (diffrax["steps"] + diffrax["rejected"]))
                           / (ours["seconds"] / (ours["steps"] + ours["rejected"])))
            checks.append(("  (reference) the same per attempted step", per_attempt, "-", None))
    for name, results in by_problem.items():
        kvaerno = results["kvaerno5"]
        ratio = kvaerno["steps"] / results["scipy Radau"]["steps"]
        checks.append((f"kvaerno5 / scipy Radau accepted steps, {name}", ratio,
                       f"<= {STEP_RATIO_TARGET}", ratio <= STEP_RATIO_TARGET and kvaerno["error"] <= ERROR_TARGET))
    return checks


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256, help="problems in the batch comparison (target is for 256)")
    parser.add_argument("--repeats", type=int, default=3, help="timing repeats (median)")
    parser.add_argument("--unscaled", action="store_true",
                        help="also time the unscaled problems on a common [0, 2000] (about 90 s more)")
    parser.add_argument("--no-latent", action="store_true", help="leave out the stiff neural-ODE case (about 60 s)")
    parser.add_argument("--row-cost", action="store_true",
                        help="also time one radau5 call on 256, 32 and 2 identical rows: what a row costs (about 15 s)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print(f"machine: {platform.machine()} {platform.system()}, python {platform.python_version()}, torch "
          f"{torch.__version__}, scipy {scipy.__version__}, threads {torch.get_num_threads()}; rtol {RTOL}")
    diffrax_skipped = diffrax_unavailable()
    rows, by_problem = compare_single_problems(args.repeats, diffrax_skipped)
    print(f"\n{'problem':31s} {'method':16s} {'steps':>7s} {'rejected':>8s} {'nfe':>7s} {'wall s':>8s} "
          f"{'rel. error':>11s}")
    for name, method, steps, rejected, nfe, seconds, error in rows:
        rejected, nfe = ("-" if value is None else str(value) for value in (rejected, nfe))
        print(f"{name:31s} {method:16s} {steps:7d} {rejected:>8s} {nfe:>7s} {seconds:8.3f} {error:11.2e}")
    if diffrax_skipped:
        print(f"\ndiffrax Kvaerno5: skipped, {diffrax_skipped}")
    else:
        compile_seconds = [r["diffrax Kvaerno5"]["compile_seconds"] for r in by_problem.values()]
        print(f"\ndiffrax Kvaerno5: jax.jit, float64, its PID controller; compile time (first call, not in the table) "
              f"{min(compile_seconds):.1f} to {max(compile_seconds):.1f} s")
    print("\nThe floors: each method's calls of func (as many, of the same shapes) and its Jacobians, in bare loops")
    for name, results in by_problem.items():
        for method in FLOORED:
            floor = results[f"floor {method}"]
            print(f"  {name:31s} {method:9s} {floor['calls']:5d} calls, {floor['jacobians']:4d} Jacobians: "
                  f"{floor['seconds']:7.3f} s (the solve {results[method]['seconds']:.3f} s, scipy Radau "
                  f"{results['scipy Radau']['seconds']:.3f} s)")
    checks = single_problem_checks(by_problem)
    scaled = compare_batch("scaled", args.batch)
    print_batch(f"batch of {args.batch} Van der Pol problems, mu in [100, 1000], scaled form on [0, 2] "
                "(each problem over [0, 2 mu])", scaled)
    speedup = scaled["methods"]["radau5"]["speedup"]
    checks.append((f"scipy loop / radau5 batch, {args.batch} scaled Van der Pol", speedup,
                   f">= {BATCH_SPEEDUP_TARGET:g}", speedup >= BATCH_SPEEDUP_TARGET if args.batch == 256 else None))
    floor = scaled["methods"]["radau5"]["floor"]
    checks.append(("  (reference) scipy loop / radau5 batch's func + Jacobians alone", scaled["loop_seconds"] / floor,
                   "-", None))
    checks.append(("  (reference) scipy loop / kvaerno5 batch", scaled["methods"]["kvaerno5"]["speedup"], "-", None))
    if args.unscaled:
        unscaled = compare_batch("unscaled", args.batch, methods=("radau5",))
        print_batch("(reference) the same mu, unscaled on a common [0, 2000]: rows with small mu run many more "
                    "cycles, and a batch waits for its slowest row", unscaled)
        checks.append(("  (reference) the same, unscaled on [0, 2000]", unscaled["methods"]["radau5"]["speedup"],
                       "-", None))
    if args.row_cost:
        per_attempt = row_cost()
        print("\n(reference) one radau5 call on identical scaled Van der Pol rows (mu 1000), per attempted step: "
              + ", ".join(f"{rows} rows {seconds * 1e3:.2f} ms" for rows, seconds in per_attempt.items()))
    if not args.no_latent:
        # The one place where node_rl.solvers reaches up to the block: the benchmark's CLI, for the case
        # the block's users care about. The solvers themselves import nothing from it.
        from .stiff_latent import run as run_latent

        checks += run_latent(args.repeats)[1]
    print(f"\n{'measure':62s} {'value':>7s}  {'target':>7s}  met")
    for name, value, target, met in checks:
        verdict = ("" if target == "-" else "n/a (target is for 256)") if met is None else ("yes" if met else "NO")
        print(f"{name:62s} {value:7.2f}  {target:>7s}  {verdict}")
    return 0 if all(met is not False for *_, met in checks) else 1


if __name__ == "__main__":
    raise SystemExit(main())
