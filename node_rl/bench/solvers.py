"""Solver benchmark: ``python -m node_rl.bench solvers``.

Every ratio is measured side by side in this one run, on the CPU with one
thread, for a 2-layer tanh MLP vector field (batch 64, dim 16, hidden 64) and 16
rk4 steps over [0, 1] (64 evaluations). ``node_rl.odeint`` is timed against
``torchdiffeq.odeint`` on the same field, with the same call: rk4, euler and
midpoint with ``step_size`` 1/16; the adaptive pairs' measures (the spiral neural ODE,
dopri5 forward and through ``odeint_adjoint``) are ``adaptive``'s, and the events row
(torchdiffeq's bouncing-ball example through ``odeint_event``, with its backward pass) is
``bouncing_ball``'s. Timings interleave the contenders and report the median over rounds of
the ratio within each round, so a noisy machine moves both sides alike.
Peak memory comes from the PyTorch profiler's allocation events (real CPU
allocator bytes), not from timings.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import re
import statistics
import sys
import tempfile
import time

import torch
import torchdiffeq
from torch.profiler import ProfilerActivity, profile

from ..solvers import solve
from . import adaptive, bouncing_ball
from ..solvers.torchdiffeq_api.odeint import odeint as node_rl_odeint

BATCH, DIM, HIDDEN, STEPS = 64, 16, 64, 16
# torchdiffeq's fixed-grid methods that node_rl.odeint serves in-house, timed against torchdiffeq's own.
ODEINT_FIXED = ("rk4", "euler", "midpoint")


class MLPField(torch.nn.Module):
    """dy/dt = W2 tanh(W1 y + b1) + b2, autonomous."""

    def __init__(self, dim=DIM, hidden=HIDDEN):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(dim, hidden), torch.nn.Tanh(), torch.nn.Linear(hidden, dim))

    def forward(self, t, y):
        return self.net(y)


def interleaved_seconds(contenders: dict, repeats: int, inner: int) -> dict[str, list[float]]:
    """Seconds per call of each contender, one sample per round, the contenders taking turns."""
    seconds = {name: [] for name in contenders}
    for fn in contenders.values():
        fn()  # warm-up (and fills the time-grid cache, as in any training loop)
    for _ in range(repeats):
        for name, fn in contenders.items():
            start = time.perf_counter()
            for _ in range(inner):
                fn()
            seconds[name].append((time.perf_counter() - start) / inner)
    return seconds


def paired_ratio(seconds: dict, numerator: str, denominator: str) -> float:
    """Median over rounds of numerator/denominator within the round.

    Pairing each measurement with the other taken moments before cancels the
    slow drifts of a shared machine.
    """
    return statistics.median(a / b for a, b in zip(seconds[numerator], seconds[denominator]))


# Kineto writes these to stderr itself, at every profiler start and stop: bookkeeping, not news.
PROFILER_NOTICE = re.compile(r"^USDT:.*\] profiler_(start|stop)\s*$")


@contextlib.contextmanager
def profiler_notices_dropped():
    """Sends stderr (the file descriptor: kineto writes from C++) to a file while the profiler runs, then
    passes on every line but the profiler's start and stop notices."""
    sys.stderr.flush()
    saved = os.dup(2)
    with tempfile.TemporaryFile(mode="w+b") as captured:
        os.dup2(captured.fileno(), 2)
        try:
            yield
        finally:
            sys.stderr.flush()
            os.dup2(saved, 2)
            os.close(saved)
            captured.seek(0)
            for line in captured.read().decode(errors="replace").splitlines(keepends=True):
                if not PROFILER_NOTICE.match(line):
                    sys.stderr.write(line)
            sys.stderr.flush()


def peak_bytes(fn) -> int:
    """Peak of live CPU allocator bytes while ``fn`` runs, from the profiler's memory events."""
    with profiler_notices_dropped(), profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    events = sorted((e.start_ns(), e.nbytes()) for e in prof.profiler.kineto_results.events() if e.name() == "[memory]")
    live = peak = 0
    for _, nbytes in events:
        live += nbytes
        peak = max(peak, live)
    return peak


def measure_row(name, value, target=None):
    """``(name, value, target, met)`` as the table prints it; ``target`` is ``"<= x"``, ``">= x"`` or None."""
    if target is None:
        return name, value, "-", None
    bound = float(target.split()[1])
    return name, value, target, value <= bound if target.startswith("<=") else value >= bound


def hand_unrolled_rk4(field, y0, eval_times, h):
    """Classical RK4 written out by hand with the same fused operations: the floor any
    solver with this arithmetic can reach (no registry, no checks, no time grid)."""
    y = y0
    for n in range(STEPS):
        t0, t1, _, t3 = eval_times[4 * n:4 * n + 4]
        k1 = field(t0, y)
        k2 = field(t1, y.add(k1, alpha=h / 2))
        k3 = field(t1, y.add(k2, alpha=h / 2))
        k4 = field(t3, y.add(k3, alpha=h))
        y_next = y.add(k1, alpha=h / 6)
        y_next.add_(k2, alpha=h / 3)
        y_next.add_(k3, alpha=h / 3)
        y_next.add_(k4, alpha=h / 6)
        y = y_next
    return y


def run(repeats: int, inner: int, spiral_iterations: int):
    torch.manual_seed(0)
    field = MLPField()
    y0 = torch.randn(BATCH, DIM)
    t = torch.tensor([0.0, 1.0])
    h = 1.0 / STEPS
    # The times rk4 evaluates at, made once, as the solver's cached grid is.
    eval_times = (torch.arange(STEPS)[:, None] * h + torch.tensor([0.0, 0.5, 0.5, 1.0]) * h).reshape(-1).unbind(0)

    def bare(y0):
        y = y0
        for ti in eval_times:
            y = field(ti, y)
        return y

    def rk4(y0):
        return solve(field, y0, t, "rk4", options={"steps": STEPS})[-1]

    with torch.no_grad():
        forward = interleaved_seconds({
            "bare": lambda: bare(y0),
            "rk4": lambda: rk4(y0),
            "hand_rk4": lambda: hand_unrolled_rk4(field, y0, eval_times, h),
            "torchdiffeq_rk4": lambda: torchdiffeq.odeint(field, y0, t, method="rk4", options={"step_size": h}),
        }, repeats, inner)
        # node_rl.odeint against torchdiffeq.odeint, same call, same method names.
        odeint_calls = {}
        for method in ODEINT_FIXED:
            for name, odeint in (("node_rl", node_rl_odeint), ("torchdiffeq", torchdiffeq.odeint)):
                odeint_calls[f"{name}_{method}"] = (lambda odeint=odeint, method=method:
                                                    odeint(field, y0, t, method=method, options={"step_size": h}))
        odeint_seconds = interleaved_seconds(odeint_calls, repeats, inner)

    y0_grad = y0.clone().requires_grad_(True)
    backward = interleaved_seconds({
        "bare": lambda: bare(y0_grad).sum().backward(),
        "rk4": lambda: rk4(y0_grad).sum().backward(),
        "hand_rk4": lambda: hand_unrolled_rk4(field, y0_grad, eval_times, h).sum().backward(),
    }, repeats, inner)

    def gradient(steps, adjoint):
        return lambda: solve(field, y0_grad, t, "rk4", options={"steps": steps}, adjoint=adjoint)[-1].sum().backward()

    backsolve_memory = peak_bytes(gradient(1000, "backsolve")) / peak_bytes(gradient(10, "backsolve"))
    backprop_memory = peak_bytes(gradient(1000, None)) / peak_bytes(gradient(10, None))

    row = measure_row
    rows = [
        row("rk4 forward / 64 bare f-evals (no grad)", paired_ratio(forward, "rk4", "bare"), "<= 1.20"),
        row("  (reference) hand-unrolled rk4 / 64 bare f-evals", paired_ratio(forward, "hand_rk4", "bare")),
        row("rk4 fwd+bwd / 64 bare f-evals fwd+bwd", paired_ratio(backward, "rk4", "bare"), "<= 1.30"),
        row("  (reference) hand-unrolled rk4 fwd+bwd / bare", paired_ratio(backward, "hand_rk4", "bare")),
        row("torchdiffeq:rk4 / in-house rk4 (forward)", paired_ratio(forward, "torchdiffeq_rk4", "rk4"), ">= 1.5"),
        *(row(f"torchdiffeq.odeint / node_rl.odeint, {method} (step_size)",
              paired_ratio(odeint_seconds, f"torchdiffeq_{method}", f"node_rl_{method}"), ">= 1.5")
          for method in ODEINT_FIXED),
        row("backsolve gradient peak memory, 1000 / 10 steps", backsolve_memory, "<= 1.2"),
        row("  (control) backprop gradient peak memory, 1000 / 10", backprop_memory),
        *adaptive.mlp_rows(field, y0, t, interleaved_seconds, paired_ratio, repeats, inner, row),
        *adaptive.per_row_rows(interleaved_seconds, paired_ratio, repeats, row),
        *(adaptive.spiral_rows(spiral_iterations, row) if spiral_iterations else []),
        *bouncing_ball.rows(interleaved_seconds, paired_ratio, repeats, row),
    ]
    medians = {f"{group}:{name}": statistics.median(values) for group, table in
               (("fwd", forward), ("odeint", odeint_seconds), ("fwd+bwd", backward))
               for name, values in table.items()}
    return rows, medians


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=40, help="interleaved timing rounds (medians are reported)")
    parser.add_argument("--inner", type=int, default=5, help="calls per contender per round")
    parser.add_argument("--spiral-iterations", type=int, default=100,
                        help="Adam iterations of the spiral neural ODE per contender (0 leaves it out)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows, medians = run(args.repeats, args.inner, args.spiral_iterations)
    print(f"machine: {platform.machine()} {platform.system()}, {os.cpu_count()} cores, python "
          f"{platform.python_version()}, torch {torch.__version__}, torchdiffeq {torchdiffeq.__version__}, "
          f"threads {torch.get_num_threads()}")
    print(f"field: 2-layer tanh MLP, batch {BATCH}, dim {DIM}, hidden {HIDDEN}; rk4 with {STEPS} steps over [0, 1]")
    print("median ms per call: " + ", ".join(f"{name} {value * 1e3:.3f}" for name, value in medians.items()))
    print(f"{'measure':56s} {'ratio':>8s}  {'target':>8s}  met")
    for name, value, target, met in rows:
        verdict = "" if met is None else ("yes" if met else "NO")
        print(f"{name:56s} {value:8.3f}  {target:>8s}  {verdict}")
    return 0 if all(met is not False for *_, met in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
