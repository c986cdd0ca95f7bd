"""Before/after A/B of the solver benches' timed cases, for a change that must not slow them (issue 40's guard).

    git worktree add --detach /tmp/base BASE_COMMIT
    ln -s ../solvers /tmp/base/node_rl/solvers && ln -s ../adapters /tmp/base/node_rl/adapters
    python docs/results/paired_ab.py /tmp/base .                    # the stiff bench's single problems
    python docs/results/paired_ab.py /tmp/base . --suite explicit   # the solver bench's adaptive explicit cases
    python docs/results/paired_ab.py /tmp/base . --suite batched    # the stiff bench's batch and latent block
    # run it alone: no training or tests beside it

The stiff suite solves each problem of ``node_rl.bench stiff`` with radau5 (with and without its
Jacobian), kvaerno5 and kvaerno3 on one row (the host path). The explicit suite times our side of the
timed rows of ``node_rl.bench solvers`` that the in-house adaptive stepper runs: (a) the spiral's
float32 drop-in with backprop and ``solve``'s backsolve, (b) ``odeint`` dopri5 on the MLP field, (c)
``odeint_adjoint``, (d) the per-row and shared-step batch, and a small float64 tsit5 solve whose cost
is the loop's own.

Two long-lived workers, one importing each checkout, solve the same problem in turn, each pair in
alternating order, so that both see the machine alike: on a shared machine whose speed drifts by 10%
from minute to minute, separate runs of ``python -m node_rl.bench stiff`` cannot resolve a 3% change,
while the ratio within each pair can. Per case it prints its counts (accepted, rejected and evaluations, or
the field's calls; it stops if the two checkouts' differ), each side's median seconds and the median of
the paired ratios (after / before).
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import time

METHODS = ("radau5", "radau5 + jac", "kvaerno5", "kvaerno3")
MIN_SAMPLE = 0.3  # seconds of solves per timed sample
EXPLICIT = ("(a) spiral, odeint float32 fwd+bwd", "(a) spiral, solve dopri5 backsolve fwd+bwd",
            "(b) odeint dopri5, MLP 64x16", "(c) odeint_adjoint dopri5, MLP 64x16 fwd+bwd",
            "(d) per-row dopri5, 256 rows", "(d) shared-step dopri5, 256 rows", "tsit5 float64, 1x2 tanh")
BATCHED = ("radau5, batch of 256 scaled Van der Pol", "kvaerno5, batch of 256 scaled Van der Pol",
           "radau5, stiff latent block fwd+bwd", "kvaerno5, stiff latent block fwd+bwd")


def stiff_cases() -> dict:
    """``name -> call``, each call answering ``(seconds, counts)``: the stiff bench's single problems."""
    import torch
    import node_rl
    from node_rl.bench.stiff_problems import problems, torch_jacobian

    def case(problem, method, options):
        def call():
            y0 = torch.tensor(problem.y0, dtype=torch.float64)
            t = torch.tensor([0.0, problem.end], dtype=torch.float64)
            start = time.perf_counter()
            with torch.no_grad():
                _, stats = node_rl.solve(problem.field, y0, t, method, rtol=1e-6, atol=problem.atol, options=options,
                                         return_stats=True)
            return time.perf_counter() - start, (int(stats.steps), int(stats.rejected), int(stats.nfe))
        return call

    cases = {}
    for problem in problems():
        for method in METHODS:
            options = {"jac": torch_jacobian(problem.jacobian_numpy)} if method.endswith("jac") else {}
            cases[f"{problem.name} | {method}"] = case(problem, method.split()[0], options)
    return cases


def explicit_cases() -> dict:
    """``name -> call``: the adaptive explicit cases of the solver bench (the module's docstring lists them)."""
    import torch
    import node_rl
    from node_rl.bench import adaptive
    from node_rl.bench.solvers import BATCH, DIM, MLPField

    torch.manual_seed(0)
    mlp, mlp_y0 = MLPField(), torch.randn(BATCH, DIM)
    mlp_t = torch.tensor([0.0, 1.0])
    lam = torch.logspace(0, 3, adaptive.PER_ROW_BATCH, dtype=torch.float64)[:, None]
    stiffening = lambda t, y: -lam * (y - torch.cos(t))  # noqa: E731
    rows_y0 = torch.zeros(adaptive.PER_ROW_BATCH, adaptive.PER_ROW_DIM, dtype=torch.float64)
    rows_t = torch.linspace(0.0, 2.0, 3, dtype=torch.float64)
    spiral_y0, spiral_t, target = adaptive.spiral_data()
    torch.manual_seed(0)
    spiral = adaptive.SpiralField()
    small = torch.nn.Sequential(torch.nn.Linear(2, 16), torch.nn.Tanh(), torch.nn.Linear(16, 2)).double()

    def counted(field):
        calls = []
        return calls, lambda t, y: (calls.append(1), field(t, y))[1]

    def timed(run):
        def call():
            start = time.perf_counter()
            counts = run()
            return time.perf_counter() - start, counts
        return call

    def spiral_backprop(predict):
        def run():
            spiral.zero_grad()
            spiral.calls = 0
            loss = (predict(spiral, spiral_y0, spiral_t) - target).square().mean()
            loss.backward()
            return (spiral.calls,)
        return run

    def mlp_forward():
        calls, field = counted(mlp)
        with torch.no_grad():
            node_rl.odeint(field, mlp_y0, mlp_t, rtol=1e-6, atol=1e-8)
        return (len(calls),)

    def mlp_adjoint():
        calls, field = counted(mlp)
        y0 = mlp_y0.clone().requires_grad_(True)
        node_rl.odeint_adjoint(field, y0, mlp_t, rtol=1e-6, atol=1e-8,
                               adjoint_params=tuple(mlp.parameters()))[-1].sum().backward()
        return (len(calls),)

    def batch(options):
        def run():
            with torch.no_grad():
                _, stats = node_rl.solve(stiffening, rows_y0, rows_t, "dopri5", rtol=1e-6, atol=1e-9, options=options,
                                         return_stats=True)
            return tuple(int(torch.as_tensor(n).sum()) for n in (stats.steps, stats.rejected, stats.nfe))
        return run

    def small_solve():
        with torch.no_grad():
            _, stats = node_rl.solve(lambda t, y: small(y) * torch.cos(t),
                                     torch.tensor([[0.3, -0.2]], dtype=torch.float64),
                                     torch.tensor([0.0, 40.0], dtype=torch.float64), "tsit5", rtol=1e-8, atol=1e-10,
                                     return_stats=True)
        return (int(stats.steps), int(stats.rejected), int(stats.nfe))

    runs = (spiral_backprop(lambda f, y0, t: node_rl.odeint(f, y0, t)),
            spiral_backprop(lambda f, y0, t: node_rl.solve(f, y0, t, "dopri5", adjoint="backsolve")),
            mlp_forward, mlp_adjoint, batch({"per_row": True}), batch({}), small_solve)
    return {name: timed(run) for name, run in zip(EXPLICIT, runs)}


def batched_cases() -> dict:
    """``name -> call``: the stiff bench's batched cases (the batch of 256 scaled Van der Pol problems, mu from 100 to
    1000) and its stiff latent block, forward and backward."""
    import numpy as np
    import torch
    import node_rl
    from node_rl.bench import stiff, stiff_latent

    make_field, _, end, atol = stiff.BATCHES["scaled"]
    field = make_field(torch.tensor(np.linspace(100.0, 1000.0, 256), dtype=torch.float64))
    y0 = torch.tensor([[2.0, 0.0]] * 256, dtype=torch.float64)
    t = torch.tensor([0.0, end], dtype=torch.float64)
    torch.manual_seed(1)
    x = torch.randn(stiff_latent.BATCH, stiff_latent.IN_FEATURES)

    def batch(method):
        def call():
            start = time.perf_counter()
            with torch.no_grad():
                _, stats = node_rl.solve(field, y0, t, method, rtol=stiff.RTOL, atol=atol, return_stats=True)
            seconds = time.perf_counter() - start
            return seconds, tuple(int(n.sum()) for n in (stats.steps, stats.rejected, stats.nfe))
        return call

    def latent(method):
        block = stiff_latent.stiff_block(method)

        def call():
            start = time.perf_counter()
            block(x).square().mean().backward()
            seconds = time.perf_counter() - start
            block.zero_grad(set_to_none=True)
            stats = block.last_stats
            return seconds, tuple(f"{float(torch.as_tensor(n).float().mean()):.1f}" for n in (stats.steps, stats.nfe))
        return call

    return dict(zip(BATCHED, (batch("radau5"), batch("kvaerno5"), latent("radau5"), latent("kvaerno5"))))


SUITES = {"stiff": stiff_cases, "explicit": explicit_cases, "batched": batched_cases}


def serve(suite: str) -> None:
    """The worker: reads ``case <tab> repeats`` lines, answers ``seconds count count ...`` (seconds summed over the
    repeats). Both workers run on the same core: on a virtual machine one core can be slower than the other for
    minutes, which alternation does not cancel when each worker keeps to its own core."""
    import torch
    torch.set_num_threads(1)
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})
    cases = SUITES[suite]()
    print("ready", flush=True)
    for line in sys.stdin:
        name, repeats = line.rstrip("\n").split("\t")
        total = 0.0
        for _ in range(int(repeats)):
            seconds, counts = cases[name]()
            total += seconds
        print(total, *counts, flush=True)


class Worker:
    def __init__(self, checkout: str, suite: str):
        env = dict(os.environ, PYTHONPATH=os.path.abspath(checkout))
        self.process = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--serve", suite],
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
                                        cwd=os.path.abspath(checkout))
        if self.process.stdout.readline().strip() != "ready":
            raise SystemExit(f"the worker for {checkout} did not start")

    def solve(self, case: str, repeats: int = 1) -> tuple[float, tuple]:
        self.process.stdin.write(f"{case}\t{repeats}\n")
        self.process.stdin.flush()
        seconds, *counts = self.process.stdout.readline().split()
        return float(seconds), tuple(counts)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before", help="the checkout before the change")
    parser.add_argument("after", help="the checkout after it")
    parser.add_argument("--rounds", type=int, default=7, help="timed pairs per problem and method")
    parser.add_argument("--suite", choices=tuple(SUITES), default="stiff", help="which cases (the docstring says)")
    parser.add_argument("--only", default=None, help="only the cases whose name contains this")
    args = parser.parse_args(argv)
    before, after = Worker(args.before, args.suite), Worker(args.after, args.suite)
    if args.suite == "stiff":
        from node_rl.bench.stiff_problems import problems
        cases = [f"{problem.name} | {method}" for problem in problems() for method in METHODS]
    else:
        cases = list(EXPLICIT) if args.suite == "explicit" else list(BATCHED)
    status = 0
    for case in [case for case in cases if args.only is None or args.only in case]:
        before.solve(case), after.solve(case)  # warm: the first solve of each pays for imports and caches
        # Each timed sample is at least MIN_SAMPLE seconds of solves, so that the timer's and the machine's jitter
        # is small beside it.
        repeats = max(1, math.ceil(MIN_SAMPLE / max(before.solve(case)[0], 1e-6)))
        seconds = {before: [], after: []}
        for round_ in range(args.rounds):
            order = (before, after) if round_ % 2 == 0 else (after, before)
            answers = {worker: worker.solve(case, repeats) for worker in order}
            if answers[before][1] != answers[after][1]:
                print(f"{case}: the counts differ: before {answers[before][1]}, after {answers[after][1]}")
                status = 1
                break
            for worker, (elapsed, _) in answers.items():
                seconds[worker].append(elapsed)
        else:
            ratios = [a / b for a, b in zip(seconds[after], seconds[before])]
            print(f"{case:47s} counts {' '.join(answers[before][1])} (the same) | {repeats} per sample, median s "
                  f"before {statistics.median(seconds[before]):.4f}, after {statistics.median(seconds[after]):.4f} | "
                  f"after / before, median of {args.rounds} pairs {statistics.median(ratios):.3f} "
                  f"(from {min(ratios):.3f} to {max(ratios):.3f})", flush=True)
    return status


if __name__ == "__main__":
    if sys.argv[1:2] == ["--serve"]:
        serve(sys.argv[2])
    else:
        raise SystemExit(main())
