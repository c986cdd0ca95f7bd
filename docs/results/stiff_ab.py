"""Before/after A/B of the stiff bench's single problems, for a change that must not slow them (issue 40's guard).

    git worktree add --detach /tmp/base BASE_COMMIT
    ln -s ../solvers /tmp/base/node_rl/solvers && ln -s ../adapters /tmp/base/node_rl/adapters
    python docs/results/stiff_ab.py /tmp/base .            # run it alone: no training or tests beside it

Two long-lived workers, one importing each checkout, solve the same problem in turn, each pair in
alternating order, so that both see the machine alike: on a shared machine whose speed drifts by 10%
from minute to minute, separate runs of ``python -m node_rl.bench stiff`` cannot resolve a 3% change,
while the ratio within each pair can. Per problem and method it prints the accepted, rejected and
evaluation counts (and stops if the two checkouts' differ), each side's median seconds and the median
of the paired ratios (after / before).
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time

METHODS = ("radau5", "radau5 + jac", "kvaerno5", "kvaerno3")


def serve() -> None:
    """The worker: reads ``problem | method`` lines, answers ``seconds steps rejected nfe``."""
    import torch
    torch.set_num_threads(1)
    import node_rl
    from node_rl.bench.stiff_problems import problems, torch_jacobian
    cases = {}
    for problem in problems():
        for method in METHODS:
            options = {"jac": torch_jacobian(problem.jacobian_numpy)} if method.endswith("jac") else {}
            cases[f"{problem.name} | {method}"] = (problem, method.split()[0], options)
    print("ready", flush=True)
    for line in sys.stdin:
        problem, method, options = cases[line.strip()]
        y0 = torch.tensor(problem.y0, dtype=torch.float64)
        t = torch.tensor([0.0, problem.end], dtype=torch.float64)
        start = time.perf_counter()
        with torch.no_grad():
            _, stats = node_rl.solve(problem.field, y0, t, method, rtol=1e-6, atol=problem.atol, options=options,
                                     return_stats=True)
        print(time.perf_counter() - start, int(stats.steps), int(stats.rejected), int(stats.nfe), flush=True)


class Worker:
    def __init__(self, checkout: str):
        env = dict(os.environ, PYTHONPATH=os.path.abspath(checkout))
        self.process = subprocess.Popen([sys.executable, os.path.abspath(__file__), "--serve"], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, text=True, env=env, cwd=os.path.abspath(checkout))
        if self.process.stdout.readline().strip() != "ready":
            raise SystemExit(f"the worker for {checkout} did not start")

    def solve(self, case: str) -> tuple[float, tuple]:
        self.process.stdin.write(case + "\n")
        self.process.stdin.flush()
        seconds, *counts = self.process.stdout.readline().split()
        return float(seconds), tuple(counts)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before", help="the checkout before the change")
    parser.add_argument("after", help="the checkout after it")
    parser.add_argument("--rounds", type=int, default=7, help="timed pairs per problem and method")
    parser.add_argument("--only", default=None, help="only the cases whose 'problem | method' contains this")
    args = parser.parse_args(argv)
    before, after = Worker(args.before), Worker(args.after)
    from node_rl.bench.stiff_problems import problems
    cases = [f"{problem.name} | {method}" for problem in problems() for method in METHODS]
    status = 0
    for case in [case for case in cases if args.only is None or args.only in case]:
        before.solve(case), after.solve(case)  # warm: the first solve of each pays for imports and caches
        seconds = {before: [], after: []}
        for round_ in range(args.rounds):
            order = (before, after) if round_ % 2 == 0 else (after, before)
            answers = {worker: worker.solve(case) for worker in order}
            if answers[before][1] != answers[after][1]:
                print(f"{case}: the counts differ: before {answers[before][1]}, after {answers[after][1]}")
                status = 1
                break
            for worker, (elapsed, _) in answers.items():
                seconds[worker].append(elapsed)
        else:
            ratios = [a / b for a, b in zip(seconds[after], seconds[before])]
            print(f"{case:45s} counts {' '.join(answers[before][1])} (the same) | median s before "
                  f"{statistics.median(seconds[before]):.4f}, after {statistics.median(seconds[after]):.4f} | "
                  f"after / before, median of {args.rounds} pairs {statistics.median(ratios):.3f} "
                  f"(from {min(ratios):.3f} to {max(ratios):.3f})", flush=True)
    return status


if __name__ == "__main__":
    if sys.argv[1:] == ["--serve"]:
        serve()
    else:
        raise SystemExit(main())
