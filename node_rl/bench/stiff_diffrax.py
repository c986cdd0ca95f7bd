"""diffrax's Kvaerno5 beside ours in ``python -m node_rl.bench stiff``: an anchor, never a dependency.

With ``jax`` and ``diffrax`` installed (``pip install 'node-rl[bench]'``), each single problem is solved
by ``diffrax.Kvaerno5`` under ``jax.jit`` in float64, at the bench's rtol and atol, with diffrax's own
PID controller and initial step (``dt0=None``), and the same numpy field the scipy rows use (written
on ``jax.numpy``). The first call compiles; its extra time is reported apart and the timings are of
later calls. Without them, ``unavailable()`` says why and the bench prints that it skipped them.
"""

from __future__ import annotations

import importlib.util
import time


def unavailable() -> str | None:
    """Why diffrax cannot run here (None when it can)."""
    missing = [name for name in ("jax", "diffrax") if importlib.util.find_spec(name) is None]
    if missing:
        return f"{' and '.join(missing)} not installed (pip install 'node-rl[bench]')"
    return None


def solve_problem(problem, rtol: float, repeats: int) -> dict:
    """``steps``, ``rejected``, ``nfe`` (None: diffrax does not count them), ``seconds`` (median of ``repeats``
    calls after the first), ``compile_seconds`` (the first call's extra) and ``final`` (the state at the end)."""
    import statistics

    import jax

    jax.config.update("jax_enable_x64", True)  # before any array is made
    import diffrax
    import jax.numpy as jnp

    term = diffrax.ODETerm(lambda t, y, args: jnp.stack(problem.field_numpy(t, y)))
    controller = diffrax.PIDController(rtol=rtol, atol=problem.atol)

    @jax.jit
    def run(y0):
        return diffrax.diffeqsolve(term, diffrax.Kvaerno5(), t0=0.0, t1=problem.end, dt0=None, y0=y0,
                                   stepsize_controller=controller, max_steps=1_000_000,
                                   saveat=diffrax.SaveAt(t1=True))

    y0 = jnp.asarray(problem.y0, dtype=jnp.float64)
    start = time.perf_counter()
    solution = jax.block_until_ready(run(y0))
    first = time.perf_counter() - start
    seconds = []
    for _ in range(repeats):
        start = time.perf_counter()
        solution = jax.block_until_ready(run(y0))
        seconds.append(time.perf_counter() - start)
    median = statistics.median(seconds)
    stats = solution.stats
    return dict(steps=int(stats["num_accepted_steps"]), rejected=int(stats["num_rejected_steps"]), nfe=None,
                seconds=median, compile_seconds=first - median, final=[float(v) for v in solution.ys[-1]])
