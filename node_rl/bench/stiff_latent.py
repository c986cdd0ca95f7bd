"""The stiff neural-ODE case of ``python -m node_rl.bench stiff``.

Also on its own: ``python -m node_rl.bench stiff-latent``.

A ``LatentODEBlock`` (latent 64, hidden 64, batch 256, float32, rtol 1e-3 and atol 1e-4:
the block's defaults) whose latent field is made stiff: ``dh/dt = K h + f_theta(t, h)``,
with ``K`` a fixed symmetric matrix whose eigenvalues run from -1 to -1e4 (log-spaced, in
a random orthonormal basis) and ``f_theta`` the block's own MLP field. Side by side:

1. one forward and backward pass of the block with ``dopri5`` (torchdiffeq), ``radau5``
   and ``kvaerno5``: wall time, evaluations of the field (mean over rows for the
   per-row methods) and accepted steps;
2. the field's row Jacobians at the initial latent state, ``(256, 64, 64)``, through
   ``torch.func`` and through 64 reverse passes (the fallback), beside the arithmetic
   floor of any autodiff Jacobian here: the matmuls of one batched pullback of the
   ``D`` basis vectors, timed alone; and the same at batch 8, where the passes' fixed
   cost rather than arithmetic dominates.

Each time is the median of ``repeats`` runs on one thread, except dopri5's pass: it
takes about 3000 steps here and is run once.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torch import nn

from ..latent import LatentODEBlock, TimeDependentField
from ..solvers.implicit.jacobian import func_row_jacobians, row_jacobians

LATENT, HIDDEN, BATCH, IN_FEATURES, OUT_FEATURES = 64, 64, 256, 16, 8
STIFFNESS = 1e4  # the largest eigenvalue magnitude of K
METHODS = ("dopri5", "radau5", "kvaerno5")
JACOBIAN_SPEEDUP_TARGET = 5.0


class StiffLatentField(nn.Module):
    """``K h + f_theta(t, h)``: a fixed stiff linear part (a buffer, not trained) plus a learned field."""

    def __init__(self, learned: TimeDependentField, latent_dim: int, stiffness: float, seed: int = 0):
        super().__init__()
        generator = torch.Generator().manual_seed(seed)
        basis, _ = torch.linalg.qr(torch.randn(latent_dim, latent_dim, generator=generator, dtype=torch.float64))
        rates = -torch.logspace(0.0, float(torch.log10(torch.tensor(stiffness))), latent_dim, dtype=torch.float64)
        self.register_buffer("linear", (basis * rates) @ basis.T)  # symmetric: h @ K is K h for each row
        self.learned = learned

    def forward(self, t, h):
        return h @ self.linear.to(h.dtype) + self.learned(t, h)

    def bound(self):
        learned, linear = self.learned.bound(), self.linear

        def field(t, h):
            return torch.addmm(learned(t, h), h, linear.to(h.dtype))
        return field


def stiff_block(method: str, seed: int = 0) -> LatentODEBlock:
    """The same block (same weights for every method) with the stiff latent field."""
    torch.manual_seed(seed)
    block = LatentODEBlock(IN_FEATURES, OUT_FEATURES, latent_dim=LATENT, hidden=HIDDEN, method=method)
    block.field = StiffLatentField(block.field, LATENT, STIFFNESS, seed)
    return block


def _median_seconds(fn, repeats):
    seconds, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        seconds.append(time.perf_counter() - start)
    return result, statistics.median(seconds)


def pullback_floor(field: StiffLatentField, h0: torch.Tensor, repeats: int) -> float:
    """Seconds of the matmuls that one batched pullback of the ``D`` basis vectors must do (the linear part,
    then back through both layers), on tensors made beforehand: what any autodiff Jacobian costs here."""
    rows, dim = h0.shape
    basis = torch.eye(dim, dtype=h0.dtype)[:, None, :].expand(dim, rows, dim).reshape(dim * rows, dim).contiguous()
    learned = field.learned
    inner, outer = learned.input.weight.detach(), learned.output.weight.detach()
    linear = field.linear.to(h0.dtype)
    slope = (1 - torch.tanh(h0 @ inner.T) ** 2).repeat(dim, 1)

    def matmuls():
        return basis @ linear + ((basis @ outer) * slope) @ inner
    return _median_seconds(matmuls, repeats)[1]


def forward_backward(method: str, x: torch.Tensor, repeats: int) -> dict:
    block = stiff_block(method)

    def run():
        start = time.perf_counter()
        out = block(x)
        middle = time.perf_counter()
        out.square().mean().backward()
        block.zero_grad(set_to_none=True)
        return out.detach(), middle - start, time.perf_counter() - middle

    runs = [run() for _ in range(repeats)]
    stats = block.last_stats
    nfe, steps = stats.nfe, stats.steps
    mean = (lambda v: float(v.float().mean())) if isinstance(nfe, torch.Tensor) else float
    return dict(method=method, output=runs[-1][0], forward=statistics.median(r[1] for r in runs),
                backward=statistics.median(r[2] for r in runs), nfe=mean(nfe), steps=mean(steps),
                jacobian_path=getattr(stats, "jacobian_path", None))


def jacobian_times(x: torch.Tensor, repeats: int) -> dict:
    block = stiff_block("kvaerno5")
    with torch.no_grad():
        h0 = block.encoder(x)
    field, t = block.field.bound(), torch.zeros(x.shape[0], 1, dtype=x.dtype)
    by_func, func_seconds = _median_seconds(lambda: func_row_jacobians(field, t, h0), repeats)
    (by_passes, _), passes_seconds = _median_seconds(lambda: row_jacobians(field, t, h0), repeats)
    with torch.no_grad():
        floor = pullback_floor(block.field, h0, repeats)
    return dict(func=func_seconds, passes=passes_seconds, speedup=passes_seconds / func_seconds, floor=floor,
                difference=float((by_func - by_passes).abs().max()))


def run(repeats: int = 3) -> tuple[list, list]:
    """Prints the latent case's tables; returns its rows and its checks (name, value, target, met)."""
    torch.manual_seed(1)
    x = torch.randn(BATCH, IN_FEATURES)
    print(f"\nstiff latent field: LatentODEBlock latent {LATENT}, hidden {HIDDEN}, batch {BATCH}, float32, "
          f"dh/dt = K h + f_theta(t, h), eig(K) from -1 to -{STIFFNESS:g}; rtol 1e-3, atol 1e-4, t in [0, 1]")
    results = [forward_backward(method, x, 1 if method == "dopri5" else repeats) for method in METHODS]
    reference = results[0]["output"]
    print(f"  {'method':10s} {'forward s':>10s} {'backward s':>11s} {'total s':>8s} {'nfe':>9s} {'steps':>7s} "
          f"{'Jacobians by':>15s} {'vs dopri5':>10s}")
    for r in results:
        deviation = float((r["output"] - reference).abs().max())
        print(f"  {r['method']:10s} {r['forward']:10.3f} {r['backward']:11.3f} {r['forward'] + r['backward']:8.3f} "
              f"{r['nfe']:9.1f} {r['steps']:7.1f} {r['jacobian_path'] or '-':>15s} {deviation:10.1e}")
    jac = jacobian_times(x, repeats)
    small = jacobian_times(x[:8], repeats)
    for rows, times in ((BATCH, jac), (8, small)):
        print(f"  row Jacobians ({rows}, {LATENT}, {LATENT}) at h(0): torch.func {times['func'] * 1e3:.2f} ms, "
              f"{LATENT} reverse passes {times['passes'] * 1e3:.2f} ms, speedup {times['speedup']:.2f}x; "
              f"the pullback's matmuls alone {times['floor'] * 1e3:.2f} ms (largest difference "
              f"{times['difference']:.1e})")
    total = {r["method"]: r["forward"] + r["backward"] for r in results}
    best = min(total["radau5"], total["kvaerno5"])
    checks = [
        ("latent 64, batch 256: reverse passes / torch.func Jacobian time", jac["speedup"],
         f">= {JACOBIAN_SPEEDUP_TARGET:g}", jac["speedup"] >= JACOBIAN_SPEEDUP_TARGET),
        ("  (reference) the same at batch 8", small["speedup"], "-", None),
        ("stiff latent: dopri5 / best of radau5, kvaerno5 (fwd + bwd)", total["dopri5"] / best, "> 1",
         total["dopri5"] / best > 1),
    ]
    return results, checks


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    _, checks = run(args.repeats)
    for name, value, target, met in checks:
        print(f"{name:62s} {value:7.2f}  {target:>7s}  {'' if met is None else 'yes' if met else 'NO'}")
    return 0 if all(met is not False for *_, met in checks) else 1


if __name__ == "__main__":
    raise SystemExit(main())
