"""Solver benchmark: ``python -m node_rl.solvers.bench``.

Every ratio is measured side by side in this one run, on the CPU with one
thread, for a 2-layer tanh MLP vector field (batch 64, dim 16, hidden 64) and 16
rk4 steps over [0, 1] (64 evaluations). Timings interleave the contenders and
report the median over rounds of the ratio within each round, so a noisy
machine moves both sides alike.
Peak memory comes from the PyTorch profiler's allocation events (real CPU
allocator bytes), not from timings.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch
import torchdiffeq
from torch.profiler import ProfilerActivity, profile

from . import solve

BATCH, DIM, HIDDEN, STEPS = 64, 16, 64, 16


class MLPField(torch.nn.Module):
    """dy/dt = W2 tanh(W1 y + b1) + b2, autonomous."""

    def __init__(self, dim=DIM, hidden=HIDDEN):
        super().__init__()
        self.net = torch.nn.Sequential(torch.nn.Linear(dim, hidden), torch.nn.Tanh(), torch.nn.Linear(hidden, dim))

    def forward(self, t, y):
        return self.net(y)


def paired_ratios(contenders: dict, baseline: str, repeats: int, inner: int) -> tuple[dict, dict]:
    """Median over interleaved rounds of (contender time / baseline time in the same round).

    Pairing each measurement with the baseline taken moments before cancels the
    slow drifts of a shared machine; also returns the median seconds per call.
    """
    seconds = {name: [] for name in contenders}
    for fn in contenders.values():
        fn()  # warm-up (and fills the time-grid cache, as in any training loop)
    for _ in range(repeats):
        for name, fn in contenders.items():
            start = time.perf_counter()
            for _ in range(inner):
                fn()
            seconds[name].append((time.perf_counter() - start) / inner)
    ratios = {name: statistics.median(a / b for a, b in zip(values, seconds[baseline]))
              for name, values in seconds.items()}
    return ratios, {name: statistics.median(values) for name, values in seconds.items()}


def peak_bytes(fn) -> int:
    """Peak of live CPU allocator bytes while ``fn`` runs, from the profiler's memory events."""
    with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof:
        fn()
    events = sorted((e.start_ns(), e.nbytes()) for e in prof.profiler.kineto_results.events() if e.name() == "[memory]")
    live = peak = 0
    for _, nbytes in events:
        live += nbytes
        peak = max(peak, live)
    return peak


def run(repeats: int, inner: int) -> list[tuple[str, float, str, bool]]:
    torch.manual_seed(0)
    field = MLPField()
    y0 = torch.randn(BATCH, DIM)
    t = torch.tensor([0.0, 1.0])
    eval_times = torch.linspace(0.0, 1.0, 4 * STEPS).unbind(0)

    def bare_forward():
        y = y0
        for ti in eval_times:
            y = field(ti, y)
        return y

    def rk4_forward():
        return solve(field, y0, t, "rk4", options={"steps": STEPS})

    def torchdiffeq_rk4_forward():
        return torchdiffeq.odeint(field, y0, t, method="rk4", options={"step_size": 1.0 / STEPS})

    def dopri5_ours():
        return solve(field, y0, t, "dopri5", rtol=1e-6, atol=1e-8)

    def dopri5_raw():
        return torchdiffeq.odeint(field, y0, t, method="dopri5", rtol=1e-6, atol=1e-8)

    with torch.no_grad():
        forward, forward_s = paired_ratios(
            {"bare": bare_forward, "rk4": rk4_forward, "torchdiffeq_rk4": torchdiffeq_rk4_forward}, "rk4",
            repeats, inner)
        forward["rk4/bare"] = 1.0 / forward["bare"]
        dopri5, dopri5_s = paired_ratios({"dopri5_raw": dopri5_raw, "dopri5_ours": dopri5_ours}, "dopri5_raw",
                                         repeats, inner)

    y0_grad = y0.clone().requires_grad_(True)

    def bare_backward():
        y = y0_grad
        for ti in eval_times:
            y = field(ti, y)
        y.sum().backward()

    def rk4_backward():
        solve(field, y0_grad, t, "rk4", options={"steps": STEPS})[-1].sum().backward()

    backward, backward_s = paired_ratios({"bare": bare_backward, "rk4": rk4_backward}, "bare", repeats, inner)

    def backsolve_gradient(steps):
        def fn():
            solve(field, y0_grad, t, "rk4", options={"steps": steps}, adjoint="backsolve")[-1].sum().backward()
        return fn

    def backprop_gradient(steps):
        def fn():
            solve(field, y0_grad, t, "rk4", options={"steps": steps})[-1].sum().backward()
        return fn

    backsolve_ratio = peak_bytes(backsolve_gradient(1000)) / peak_bytes(backsolve_gradient(10))
    backprop_ratio = peak_bytes(backprop_gradient(1000)) / peak_bytes(backprop_gradient(10))

    rows = [
        ("rk4 forward / 64 bare f-evals (no grad)", forward["rk4/bare"], "<= 1.20", forward["rk4/bare"] <= 1.20),
        ("rk4 fwd+bwd / 64 bare f-evals fwd+bwd", backward["rk4"], "<= 1.30", backward["rk4"] <= 1.30),
        ("torchdiffeq:rk4 / in-house rk4 (forward)", forward["torchdiffeq_rk4"], ">= 1.5",
         forward["torchdiffeq_rk4"] >= 1.5),
        ("dopri5 via node_rl.solve / raw torchdiffeq.odeint", dopri5["dopri5_ours"], "<= 1.05",
         dopri5["dopri5_ours"] <= 1.05),
        ("backsolve gradient peak memory, 1000 / 10 steps", backsolve_ratio, "<= 1.2", backsolve_ratio <= 1.2),
        ("(control) backprop gradient peak memory, 1000 / 10 steps", backprop_ratio, "-", True),
    ]
    return rows, {**forward_s, **dopri5_s}, backward_s


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=30, help="interleaved timing rounds (median is reported)")
    parser.add_argument("--inner", type=int, default=10, help="calls per timing round")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    rows, forward, backward = run(args.repeats, args.inner)
    print(f"machine: {platform.processor() or platform.machine()}, {platform.system()}, python {platform.python_version()}, "
          f"torch {torch.__version__}, torchdiffeq {torchdiffeq.__version__}, threads {torch.get_num_threads()}")
    print(f"field: 2-layer tanh MLP, batch {BATCH}, dim {DIM}, hidden {HIDDEN}; rk4 with {STEPS} steps")
    print("median ms per call: " + ", ".join(f"{k} {v * 1e3:.3f}" for k, v in forward.items())
          + " | fwd+bwd: " + ", ".join(f"{k} {v * 1e3:.3f}" for k, v in backward.items()))
    print(f"{'measure':58s} {'ratio':>8s}  {'target':>8s}  met")
    for name, ratio, target, met in rows:
        print(f"{name:58s} {ratio:8.3f}  {target:>8s}  {'yes' if met else 'NO'}")
    return 0 if all(met for *_, met in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
