"""Writes the three notebooks of docs/notebooks from the cells below and executes them, saving the outputs.

    python docs/notebooks/build_notebooks.py            # full size (a few minutes), as committed
    NODE_RL_NOTEBOOK_SMALL=1 python docs/notebooks/build_notebooks.py --no-save   # the test suite's sizes

The cells are kept here, as Python strings, so that a change to a notebook is a
reviewable diff; the .ipynb files are the rendered, executed result.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import nbformat
from nbclient import NotebookClient

HERE = Path(__file__).resolve().parent
SMALL_FLAG = "NODE_RL_NOTEBOOK_SMALL"

PARAMETERS = f'''import os
# The test suite runs every notebook with {SMALL_FLAG}=1: the same code at small sizes.
SMALL = os.environ.get("{SMALL_FLAG}") == "1"'''

SOLVER_COMPARISON = [
    ("markdown", """# Non-stiff solvers: work-precision

Every non-stiff method of `node_rl.solve` on two problems with known solutions, as error against
the number of vector-field evaluations and against wall time. Raw `torchdiffeq.odeint` and
`torchode` called directly run beside ours, so the cost of our single interface is visible.

- **linear**: `y' = A y` with a fixed 4 x 4 matrix `A` (eigenvalues with negative real parts and
  oscillation), exact solution `expm(A t) y0` (scipy);
- **cos**: `y' = cos(t) y`, exact `y0 exp(sin t)`.

Errors are the maximum relative error at `t = 10` over a batch of 32 initial states, float64."""),
    ("code", PARAMETERS),
    ("code", '''import time

import matplotlib.pyplot as plt
import numpy as np
import scipy.linalg
import torch
import torchdiffeq
import torchode

import node_rl
from node_rl import solvers

torch.set_num_threads(1)
dtype = torch.float64
A = torch.tensor([[-0.5, 2.0, 0.0, 0.0], [-2.0, -0.5, 0.0, 0.0], [0.0, 0.0, -1.0, 1.0], [0.0, 0.0, -1.0, -1.0]],
                 dtype=dtype)
T_END = 10.0
y0 = torch.linspace(0.5, 1.5, 32 * 4, dtype=dtype).reshape(32, 4)
t = torch.tensor([0.0, T_END], dtype=dtype)

PROBLEMS = {
    "linear": (lambda t, y: y @ A.T, (y0 @ torch.from_numpy(scipy.linalg.expm(A.numpy() * T_END)).T)),
    "cos": (lambda t, y: torch.cos(t) * y, y0 * np.exp(np.sin(T_END))),
}


def relative_error(y, exact):
    return float(((y - exact).abs() / exact.abs().clamp_min(1e-12)).max())


def timed(call, repeats=3):
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        result = call()
        best = min(best, time.perf_counter() - start)
    return result, best'''),
    ("code", '''FIXED = ["euler", "midpoint", "rk4"]  # in-house, controlled by a step count
# torchdiffeq's own fixed-grid methods (controlled by a step size), multistep Adams methods included.
TORCHDIFFEQ_FIXED = ["torchdiffeq:euler", "torchdiffeq:midpoint", "torchdiffeq:rk4", "torchdiffeq:heun2",
                     "torchdiffeq:heun3", "torchdiffeq:explicit_adams", "torchdiffeq:implicit_adams",
                     "torchdiffeq:fixed_adams"]
# dopri5, bosh3 and tsit5 are in-house (with torchdiffeq's steps); dopri8, fehlberg2 and adaptive_heun are
# torchdiffeq's (the torchdiffeq:<name> spellings are the same code).
ADAPTIVE = ["dopri5", "tsit5", "dopri8", "bosh3", "fehlberg2", "adaptive_heun", "torchode:dopri5", "torchode:tsit5",
            "torchdiffeq:scipy_solver"]
STEPS = [8, 32] if SMALL else [8, 16, 32, 64, 128, 256, 512, 1024]
RTOLS = [1e-4, 1e-6] if SMALL else [1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10]
LOW_ORDER = {"bosh3", "fehlberg2", "adaptive_heun"}  # orders 2-3: tight tolerances cost 1e5+ steps
LOW_ORDER_RTOLS = RTOLS if SMALL else [r for r in RTOLS if r >= 1e-7]
non_stiff = [m for m in solvers.available() if not solvers.info(m).implicit and solvers.info(m).backend != "scipy"]
covered = set(FIXED + TORCHDIFFEQ_FIXED + ADAPTIVE)
same_code = {f"torchdiffeq:{name}" for name in ("dopri8", "fehlberg2", "adaptive_heun")}
# torchdiffeq's own dopri5 is the raw odeint curve below; its bosh3 takes the steps of the in-house one.
same_code |= {"torchdiffeq:dopri5", "torchdiffeq:bosh3"}
print("non-stiff methods:", non_stiff)
print("not drawn separately (the same code or the same steps as a drawn one):", sorted(set(non_stiff) - covered))
assert set(non_stiff) - covered <= same_code

results = {}  # (problem, label) -> list of (nfe, seconds, error)
for problem, (field, exact) in PROBLEMS.items():
    for method in FIXED + TORCHDIFFEQ_FIXED:
        for steps in STEPS:
            controls = {"options": {"steps": steps}} if method in FIXED else {"step_size": T_END / steps}
            (ys, stats), seconds = timed(lambda: node_rl.solve(field, y0, t, method, return_stats=True, **controls))
            results.setdefault((problem, method), []).append((stats.nfe, seconds, relative_error(ys[-1], exact)))
    for method in ADAPTIVE:
        for rtol in (LOW_ORDER_RTOLS if method in LOW_ORDER else RTOLS):
            options = {"solver": "RK45"} if method == "torchdiffeq:scipy_solver" else None
            (ys, stats), seconds = timed(lambda: node_rl.solve(field, y0, t, method, rtol=rtol, atol=rtol * 1e-3,
                                                               options=options, return_stats=True))
            nfe = float(stats.nfe.float().mean()) if torch.is_tensor(stats.nfe) else stats.nfe
            results.setdefault((problem, method), []).append((nfe, seconds, relative_error(ys[-1], exact)))
        # The same request straight to the library, without node_rl in between.
    for rtol in RTOLS:
        calls = {"nfe": 0}

        def counted(t_, y_, field=field):
            calls["nfe"] += 1
            return field(t_, y_)
        ys, seconds = timed(lambda: torchdiffeq.odeint(counted, y0, t, method="dopri5", rtol=rtol, atol=rtol * 1e-3))
        results.setdefault((problem, "raw torchdiffeq dopri5"), []).append(
            (calls["nfe"] / 3, seconds, relative_error(ys[-1], exact)))

        term = torchode.ODETerm(lambda t_, y_, field=field: field(t_[:, None], y_))
        solver = torchode.AutoDiffAdjoint(torchode.Tsit5(term=term),
                                          torchode.IntegralController(atol=rtol * 1e-3, rtol=rtol, term=term))
        problem_ = torchode.InitialValueProblem(y0=y0, t_eval=t.expand(len(y0), -1))
        solution, seconds = timed(lambda: solver.solve(problem_))
        results.setdefault((problem, "raw torchode tsit5"), []).append(
            (float(solution.stats["n_f_evals"].float().mean()), seconds, relative_error(solution.ys[:, -1], exact)))
print(len(results), "curves")'''),
    ("code", '''labels = list(dict.fromkeys(label for _, label in results))
colors = plt.cm.tab20(np.linspace(0, 1, 20))
color_of = {label: colors[i % 20] for i, label in enumerate(labels)}
TOP = 1e3  # errors above this are off the scale (a method that never comes below it is printed instead)
figure, axes = plt.subplots(2, 2, figsize=(14, 11))
for row, problem in enumerate(PROBLEMS):
    for (name, label), points in results.items():
        if name != problem:
            continue
        nfe, seconds, error = np.array(points).T
        if error.min() > TOP:
            print(f"{problem}, {label}: off the scale, errors {np.array2string(error, precision=1)}")
        style = "--" if label.startswith("raw") else (":" if label.startswith("torchdiffeq:") else "-")
        for column, x in enumerate((nfe, seconds * 1e3)):
            axes[row, column].loglog(x, error, style, marker="o", markersize=3, color=color_of[label], label=label)
            axes[row, column].set_ylim(1e-15, TOP)
    axes[row, 0].set(title=f"{problem}: error vs evaluations", xlabel="vector-field evaluations (mean per row)",
                     ylabel="max relative error at t = 10")
    axes[row, 1].set(title=f"{problem}: error vs wall time", xlabel="milliseconds (best of 3)",
                     ylabel="max relative error at t = 10")
axes[0, 0].legend(fontsize=6, ncol=3)
figure.tight_layout()'''),
    ("markdown", """**Reading it.** At equal error, higher order wins: `rk4` beats `midpoint` and `euler` by orders
of magnitude per evaluation, and `dopri8` / `dopri5` / `tsit5` beat the low-order adaptive pairs
(`bosh3`, `fehlberg2`, `adaptive_heun`) once the tolerance is tight. Our `dopri5` is in-house with
torchdiffeq's steps: it lies on the raw `odeint` curve in evaluations, and each step costs less
(`python -m node_rl.bench solvers` measures how much). The torchode
methods step every row on its own, so their evaluations are a per-row mean and their wall time
includes torchode's per-row bookkeeping; for a batch like this one, whose rows are equally easy,
the shared step of torchdiffeq is cheaper. The raw torchdiffeq count divides the batch-wide calls
by 3 only to be comparable: it counts calls, not rows. torchdiffeq 0.2.5's `explicit_adams` gets
worse as its step shrinks, an upstream bug that `node_rl.solvers.info` flags."""),
]

STIFF_SOLVERS = [
    ("markdown", """# Stiff problems: implicit methods against scipy

Robertson's chemical kinetics, Van der Pol with mu = 1000 and HIRES, solved by our implicit
methods (`radau5` adaptive; `backward_euler` and `implicit_midpoint` fixed step) and by scipy's
`Radau`, `BDF` and `LSODA` through the same `node_rl.solve` call, with the error against a
reference (HIRES: the published one; the others: scipy Radau at rtol 1e-12). Last, what an
explicit method does on the same problem."""),
    ("code", PARAMETERS),
    ("code", '''import time

import matplotlib.pyplot as plt
import numpy as np
import scipy.integrate
import torch

import node_rl
from node_rl.solvers import SolverError

torch.set_num_threads(1)
dtype = torch.float64


def robertson(t, y):
    y1, y2, y3 = y[..., 0], y[..., 1], y[..., 2]
    return torch.stack([-0.04 * y1 + 1e4 * y2 * y3, 0.04 * y1 - 1e4 * y2 * y3 - 3e7 * y2 ** 2, 3e7 * y2 ** 2], -1)


def van_der_pol(t, y, mu=1000.0):
    return torch.stack([y[..., 1], mu * (1 - y[..., 0] ** 2) * y[..., 1] - y[..., 0]], -1)


def hires(t, y):
    y1, y2, y3, y4, y5, y6, y7, y8 = y.unbind(-1)
    return torch.stack([-1.71 * y1 + 0.43 * y2 + 8.32 * y3 + 0.0007, 1.71 * y1 - 8.75 * y2,
                        -10.03 * y3 + 0.43 * y4 + 0.035 * y5, 8.32 * y2 + 1.71 * y3 - 1.12 * y4,
                        -1.745 * y5 + 0.43 * y6 + 0.43 * y7,
                        -280 * y6 * y8 + 0.69 * y4 + 1.71 * y5 - 0.43 * y6 + 0.69 * y7,
                        280 * y6 * y8 - 1.81 * y7, -280 * y6 * y8 + 1.81 * y7], -1)


HIRES_END = 321.8122
HIRES_REFERENCE = np.array([0.7371312573325668e-3, 0.1442485726316185e-3, 0.5888729740967575e-4,
                            0.1175651343283149e-2, 0.2386356198831331e-2, 0.6238968252742796e-2,
                            0.2849998395185769e-2, 0.2850001604814231e-2])


def scipy_reference(field, y0, end):
    numpy_field = lambda t, y: field(torch.tensor(t), torch.from_numpy(y)).numpy()
    solution = scipy.integrate.solve_ivp(numpy_field, (0.0, end), y0, method="Radau", rtol=1e-12, atol=1e-14)
    return solution.y[:, -1]


PROBLEMS = {  # name: (field, y0, end, atol, reference)
    "Robertson": (robertson, [1.0, 0.0, 0.0], 40.0 if SMALL else 1e5, 1e-10, None),
    "Van der Pol mu=1000": (van_der_pol, [2.0, 0.0], 20.0 if SMALL else 2000.0, 1e-6, None),
    "HIRES": (hires, [1.0, 0, 0, 0, 0, 0, 0, 0.0057], HIRES_END, 1e-10, HIRES_REFERENCE),
}
for name, (field, y0, end, atol, reference) in PROBLEMS.items():
    if reference is None:
        PROBLEMS[name] = (field, y0, end, atol, scipy_reference(field, np.array(y0), end))
print({name: problem[4] for name, problem in PROBLEMS.items()})'''),
    ("code", '''RTOL = 1e-6
METHODS = {  # label: (method, controls)
    "radau5": ("radau5", dict(rtol=RTOL)),
    "scipy:Radau": ("scipy:Radau", dict(rtol=RTOL)),
    "scipy:BDF": ("scipy:BDF", dict(rtol=RTOL)),
    "scipy:LSODA": ("scipy:LSODA", dict(rtol=RTOL)),
    "backward_euler (fixed steps)": ("backward_euler", dict(options={"steps": 200 if SMALL else 2000})),
    "implicit_midpoint (fixed steps)": ("implicit_midpoint", dict(options={"steps": 200 if SMALL else 2000})),
}

rows = []
for name, (field, y0, end, atol, reference) in PROBLEMS.items():
    y0_tensor, t = torch.tensor(y0, dtype=dtype), torch.tensor([0.0, end], dtype=dtype)
    for label, (method, controls) in METHODS.items():
        controls = dict(controls)
        if "rtol" in controls:
            controls["atol"] = atol
        start = time.perf_counter()
        try:
            ys, stats = node_rl.solve(field, y0_tensor, t, method, return_stats=True, **controls)
        except SolverError as failure:  # a fixed step too long for Newton's method: reported, not hidden
            rows.append((name, label, None, None, time.perf_counter() - start, str(failure)))
            continue
        seconds = time.perf_counter() - start
        error = np.max(np.abs(ys[-1].numpy() - reference) / np.maximum(np.abs(reference), atol))
        rows.append((name, label, int(stats.steps), int(stats.nfe), seconds, error))

print(f"{'problem':22} {'method':32} {'steps':>7} {'nfe':>8} {'seconds':>8} {'rel. error':>10}")
for name, label, steps, nfe, seconds, error in rows:
    if steps is None:
        print(f"{name:22} {label:32} failed: {error}")
    else:
        print(f"{name:22} {label:32} {steps:7d} {nfe:8d} {seconds:8.3f} {error:10.2e}")'''),
    ("code", '''# What an explicit method does here: dopri5 must keep its step inside the stability region
# of the fast modes, so it needs a step count set by stiffness, not by accuracy.
field, y0, end, atol, reference = PROBLEMS["Van der Pol mu=1000"]
budget = 20_000
try:
    ys, stats = node_rl.solve(field, torch.tensor(y0, dtype=dtype), torch.tensor([0.0, end], dtype=dtype),
                              "dopri5", rtol=RTOL, atol=atol, options={"max_num_steps": budget}, return_stats=True)
    print(f"dopri5 finished with {stats.steps} steps and {stats.nfe} evaluations")
except SolverError as error:
    print(f"dopri5 gave up: {error}")'''),
    ("code", '''field, y0, end, atol, reference = PROBLEMS["Van der Pol mu=1000"]
times = torch.linspace(0.0, end, 400, dtype=dtype)
path = node_rl.solve(field, torch.tensor(y0, dtype=dtype), times, "radau5", rtol=RTOL, atol=atol)
figure, axes = plt.subplots(1, 2, figsize=(12, 4))
axes[0].plot(times, path[:, 0])
axes[0].set(title="Van der Pol mu=1000 by radau5", xlabel="t", ylabel="y1")
by_problem = {}
for name, label, steps, nfe, seconds, error in rows:
    by_problem.setdefault(label, []).append(seconds)
labels = list(by_problem)
for i, name in enumerate(PROBLEMS):
    axes[1].bar(np.arange(len(labels)) + 0.27 * (i - 1), [by_problem[label][i] for label in labels], 0.27, label=name)
axes[1].set_xticks(np.arange(len(labels)), labels, rotation=30, ha="right", fontsize=8)
axes[1].set(title="wall time per solve", ylabel="seconds", yscale="log")
axes[1].legend(fontsize=8)
figure.tight_layout()'''),
    ("markdown", """**Reading it.** `radau5` takes about as many steps and evaluations as scipy's Radau (the same
method and step-size control) and reaches the reference to about the requested accuracy; BDF and
LSODA take fewer evaluations for less accuracy at the same tolerance. `radau5` runs in PyTorch, so
it is differentiable and batched: many problems in one call cost far less than a loop of scipy
solves (`python -m node_rl.bench stiff`). The fixed-step methods show their limits:
backward Euler is L-stable but first order; implicit midpoint is A-stable but not L-stable, so on
Robertson over [0, 1e5] its stiff components oscillate instead of decaying and the answer is
wrong; and on Van der Pol a fixed step of 1 cannot follow the fast transitions, where Newton's
method fails and the solve stops with a `SolverError` saying so. `dopri5`, an explicit method,
spends its whole step budget of 20,000 before t = 18 of 2000."""),
]

NODE_PPO = [
    ("markdown", """# The neural ODE inside PPO

`LatentODEBlock` is the paper's encoder -> neural ODE -> decoder as one layer. `node_rl.ppo`
trains it as the shared torso of PPO's actor and critic; `node_rl.compare` runs several models
over seeds and writes the paper's Table 1 with intervals. Here on Acrobot-v1 at its paper
budget of 100,352 steps (the test suite runs it at 4,096)."""),
    ("code", PARAMETERS),
    ("code", '''import torch
from node_rl import LatentODEBlock

block = LatentODEBlock(6, 64, latent_dim=16, hidden=64, method="rk4", steps=1)
features = block(torch.randn(8, 6))
print(block)
print("output", tuple(features.shape), "| field evaluations of the last pass:", block.nfe)'''),
    ("code", '''import tempfile
from pathlib import Path

from node_rl.compare import read_run, run_grid, rows
from node_rl.compare import curves, table

out = Path(tempfile.mkdtemp(prefix="node_ppo_notebook_"))
steps = 4096 if SMALL else 100_352
folders = run_grid(["Acrobot-v1"], ["ppo", "node-euler", "node-rk4"], [1], out, total_timesteps=steps, progress=False)
records = [read_run(folder) for folder in folders]
table_rows = rows(records)
print(table.markdown(table_rows))'''),
    ("code", '''from IPython.display import Image, display

curve_path, length_path = curves.write(records, out)
display(Image(filename=str(curve_path)))'''),
    ("markdown", """**Reading a compare table.** Each cell is the mean over seeds with a 95% bootstrap interval
(one seed here, so no interval). `delta_time` is `(T_model - T_ppo) / T_ppo` and `delta_norm`
is `(R_model - R_ppo) / |R_ppo|`, the paper's formulas, on the seed means. On Acrobot lower
episode lengths are better (the episode ends at the goal). The reproduction with three seeds
per cell, and the paper's numbers beside ours, is in `docs/results.md`."""),
]

NOTEBOOKS = {"solver_comparison.ipynb": SOLVER_COMPARISON, "stiff_solvers.ipynb": STIFF_SOLVERS,
             "node_ppo.ipynb": NODE_PPO}


def build(name: str) -> nbformat.NotebookNode:
    notebook = nbformat.v4.new_notebook()
    notebook.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    for kind, source in NOTEBOOKS[name]:
        cell = nbformat.v4.new_markdown_cell(source) if kind == "markdown" else nbformat.v4.new_code_cell(source)
        notebook.cells.append(cell)
    return notebook


def execute(notebook: nbformat.NotebookNode, timeout_s: int = 1800) -> nbformat.NotebookNode:
    NotebookClient(notebook, timeout=timeout_s, kernel_name="python3", resources={"metadata": {"path": str(HERE)}}
                   ).execute()
    return notebook


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("names", nargs="*", default=list(NOTEBOOKS), help="notebooks to build [default: all]")
    parser.add_argument("--no-save", action="store_true", help="execute only (what the tests do)")
    args = parser.parse_args(argv)
    for name in args.names:
        notebook = execute(build(name))
        if not args.no_save:
            nbformat.write(notebook, HERE / name)
        print(f"{name}: executed{'' if args.no_save else ' and saved'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
