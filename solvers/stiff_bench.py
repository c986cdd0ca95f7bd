"""Stiff-solver benchmark: ``python -m node_rl.solvers.stiff_bench``.

Side by side in one run, on the CPU with one thread, at rtol 1e-6:

1. Robertson on [0, 1e5] and Van der Pol (mu = 1000) on [0, 2000]: accepted steps,
   function evaluations, wall time and error at the last time of ``radau5`` (through
   ``node_rl.solve``) and of scipy's ``Radau`` and ``BDF`` (``solve_ivp`` on numpy
   functions with their analytic Jacobians: scipy at its fastest). The error is the
   largest relative error over the components, against scipy Radau at rtol 1e-12.
2. A batch of Van der Pol problems with mu spread evenly over [100, 1000], each over
   the same stretch of its limit cycle (the scaled form on [0, 2], Hairer & Wanner's
   VDPOL): one ``radau5`` call against a Python loop of scipy Radau solves, one per
   problem. ``--unscaled`` adds the same mu on a common unscaled [0, 2000], where
   small-mu rows run many more cycles than the others and the batch waits for them.

Targets: radau5's accepted steps <= 1.5x scipy Radau's on each problem; the batch of
256 at least 10x faster than the loop. Exits non-zero when a target is missed.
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

from . import solve

F64 = torch.float64
RTOL = 1e-6
STEP_RATIO_TARGET = 1.5  # radau5's accepted steps / scipy Radau's, at most


def robertson(t, y):
    y1, y2, y3 = y[..., 0], y[..., 1], y[..., 2]
    return torch.stack([-0.04 * y1 + 1e4 * y2 * y3, 0.04 * y1 - 1e4 * y2 * y3 - 3e7 * y2 ** 2, 3e7 * y2 ** 2], dim=-1)


def robertson_numpy(t, y):
    return [-0.04 * y[0] + 1e4 * y[1] * y[2], 0.04 * y[0] - 1e4 * y[1] * y[2] - 3e7 * y[1] ** 2, 3e7 * y[1] ** 2]


def robertson_jacobian(t, y):
    return [[-0.04, 1e4 * y[2], 1e4 * y[1]], [0.04, -1e4 * y[2] - 6e7 * y[1], -1e4 * y[1]], [0.0, 6e7 * y[1], 0.0]]


def van_der_pol(mu):
    def field(t, y):
        return torch.stack([y[..., 1], mu * (1 - y[..., 0] ** 2) * y[..., 1] - y[..., 0]], dim=-1)
    return field


def van_der_pol_numpy(mu):
    def field(t, y):
        return [y[1], mu * (1 - y[0] ** 2) * y[1] - y[0]]

    def jacobian(t, y):
        return [[0.0, 1.0], [-2 * mu * y[0] * y[1] - 1, mu * (1 - y[0] ** 2)]]
    return field, jacobian


PROBLEMS = {
    # name: (torch field, numpy field, numpy Jacobian, y0, end, atol)
    "Robertson [0, 1e5]": (robertson, robertson_numpy, robertson_jacobian, (1.0, 0.0, 0.0), 1e5, 1e-10),
    "Van der Pol mu=1000 [0, 2000]": (van_der_pol(1000.0), *van_der_pol_numpy(1000.0), (2.0, 0.0), 2000.0, 1e-6),
}


def timed(fn, repeats):
    results, seconds = None, []
    for _ in range(repeats):
        start = time.perf_counter()
        results = fn()
        seconds.append(time.perf_counter() - start)
    return results, statistics.median(seconds)


def relative_error(got, want):
    return float(np.max(np.abs(np.asarray(got) - want) / np.abs(want)))


def compare_single_problems(repeats):
    rows, ratios = [], {}
    for name, (field, field_np, jacobian_np, y0, end, atol) in PROBLEMS.items():
        reference = scipy.integrate.solve_ivp(field_np, (0.0, end), y0, method="Radau", rtol=1e-12, atol=atol * 1e-4,
                                              jac=jacobian_np).y[:, -1]

        def ours(field=field, y0=y0, end=end, atol=atol):  # bound now: timed() calls it inside this iteration
            with torch.no_grad():
                return solve(field, torch.tensor(y0, dtype=F64), torch.tensor([0.0, end], dtype=F64), "radau5",
                             rtol=RTOL, atol=atol, return_stats=True)

        (ys, stats), seconds = timed(ours, repeats)
        error = relative_error(ys[-1].numpy(), reference)
        rows.append((name, "radau5", int(stats.steps), int(stats.nfe), seconds, error))
        steps = {"radau5": int(stats.steps)}
        for method in ("Radau", "BDF"):
            solution, seconds = timed(lambda method=method: scipy.integrate.solve_ivp(
                field_np, (0.0, end), y0, method=method, rtol=RTOL, atol=atol, jac=jacobian_np),  # noqa: B023 (timed() calls it at once)
                repeats)
            steps[method] = len(solution.t) - 1
            rows.append((name, f"scipy {method}", steps[method], solution.nfev, seconds,
                         relative_error(solution.y[:, -1], reference)))
        ratios[name] = steps["radau5"] / steps["Radau"]
    return rows, ratios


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


def compare_batch(kind, batch):
    make_field, make_numpy, end, atol = BATCHES[kind]
    mus = np.linspace(100.0, 1000.0, batch)
    y0 = torch.tensor([[2.0, 0.0]] * batch, dtype=F64)

    def ours():
        with torch.no_grad():
            return solve(make_field(torch.tensor(mus, dtype=F64)), y0, torch.tensor([0.0, end], dtype=F64), "radau5",
                         rtol=RTOL, atol=atol, return_stats=True)

    (ys, stats), batched_seconds = timed(ours, 1)

    def loop():
        finals = []
        for mu in mus:
            field_np, jacobian_np = make_numpy(mu)
            finals.append(scipy.integrate.solve_ivp(field_np, (0.0, end), [2.0, 0.0], method="Radau", rtol=RTOL,
                                                    atol=atol, jac=jacobian_np).y[:, -1])
        return np.array(finals)

    finals, loop_seconds = timed(loop, 1)
    deviation = float(np.max(np.abs(ys[-1].numpy() - finals) / (np.abs(finals) + atol / RTOL)))
    return dict(batch=batch, end=end, batched_seconds=batched_seconds, loop_seconds=loop_seconds,
                speedup=loop_seconds / batched_seconds, steps_min=int(stats.steps.min()),
                steps_max=int(stats.steps.max()), deviation=deviation)


def print_batch(title, result):
    print(f"\n{title}:")
    print(f"  radau5, one call:          {result['batched_seconds']:8.2f} s  (accepted steps per row "
          f"{result['steps_min']} to {result['steps_max']})")
    print(f"  scipy Radau, Python loop:  {result['loop_seconds']:8.2f} s   speedup {result['speedup']:.1f}x")
    print(f"  largest relative difference between the two at the last time: {result['deviation']:.2e}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256, help="problems in the batch comparison (target is for 256)")
    parser.add_argument("--repeats", type=int, default=3, help="timing repeats for the single problems (median)")
    parser.add_argument("--unscaled", action="store_true",
                        help="also time the unscaled problems on a common [0, 2000] (about 90 s more)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print(f"machine: {platform.machine()} {platform.system()}, python {platform.python_version()}, torch "
          f"{torch.__version__}, scipy {scipy.__version__}, threads {torch.get_num_threads()}; rtol {RTOL}")
    rows, ratios = compare_single_problems(args.repeats)
    print(f"\n{'problem':31s} {'method':12s} {'steps':>7s} {'nfe':>7s} {'wall s':>8s} {'rel. error':>11s}")
    for name, method, steps, nfe, seconds, error in rows:
        print(f"{name:31s} {method:12s} {steps:7d} {nfe:7d} {seconds:8.3f} {error:11.2e}")
    scaled = compare_batch("scaled", args.batch)
    print_batch(f"batch of {args.batch} Van der Pol problems, mu in [100, 1000], scaled form on [0, 2] "
                "(each problem over [0, 2 mu])", scaled)
    checks = [(f"radau5 / scipy Radau accepted steps, {name}", ratio, f"<= {STEP_RATIO_TARGET}",
               ratio <= STEP_RATIO_TARGET)
              for name, ratio in ratios.items()]
    checks.append((f"scipy loop / radau5 batch, {args.batch} scaled Van der Pol", scaled["speedup"], ">= 10",
                   scaled["speedup"] >= 10 if args.batch == 256 else None))
    if args.unscaled:
        unscaled = compare_batch("unscaled", args.batch)
        print_batch("(reference) the same mu, unscaled on a common [0, 2000]: rows with small mu run many more "
                    "cycles, and a batch waits for its slowest row", unscaled)
        checks.append(("  (reference) the same, unscaled on [0, 2000]", unscaled["speedup"], "-", None))
    print(f"\n{'measure':62s} {'value':>7s}  {'target':>7s}  met")
    for name, value, target, met in checks:
        verdict = ("" if target == "-" else "n/a (target is for 256)") if met is None else ("yes" if met else "NO")
        print(f"{name:62s} {value:7.2f}  {target:>7s}  {verdict}")
    return 0 if all(met is not False for *_, met in checks) else 1


if __name__ == "__main__":
    raise SystemExit(main())
