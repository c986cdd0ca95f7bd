"""What tests/test_wheel.py runs inside the fresh venv, from a folder outside the checkout: ``python wheel_checks.py
REPO``. Each check prints a line; any failure exits non-zero with its traceback."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys
from pathlib import Path

# Modules that need an optional extra (pyproject.toml's optional-dependencies), and the install its error names.
OPTIONAL = {"node_rl.adapters.sb3": "node-rl[sb3]"}


def check_installed_not_the_checkout(repo: Path) -> None:
    import node_rl
    where = Path(node_rl.__file__).resolve()
    assert repo not in where.parents, f"node_rl was imported from the checkout: {where}"
    assert "site-packages" in where.parts, where
    print(f"node_rl {node_rl.__version__} from {where.parent}")


def check_every_module_imports() -> None:
    """Each .py file of the installed package, imported by its name (a command's ``__main__`` left out: importing it
    runs it)."""
    import node_rl
    root = Path(node_rl.__file__).parent
    names = []
    for path in sorted(root.rglob("*.py")):
        parts = path.relative_to(root.parent).with_suffix("").parts
        if parts[-1] == "__main__":
            continue
        names.append(".".join(parts[:-1] if parts[-1] == "__init__" else parts))
    for name in names:
        try:
            importlib.import_module(name)
        except ImportError as error:  # without its extra, a module says which to install
            if name not in OPTIONAL or OPTIONAL[name] not in str(error):
                raise
    print(f"imported {len(names)} modules")


def check_solves() -> None:
    import torch
    import node_rl
    t = torch.linspace(0.0, 1.0, 5, dtype=torch.float64)
    y0 = torch.ones(3, 2, dtype=torch.float64)
    exact = torch.exp(-t)[:, None, None] * y0
    for method, tolerance in (("rk4", 1e-6), ("dopri5", 1e-5), ("radau5", 1e-4)):
        ys = node_rl.solve(lambda t, y: -y, y0, t, method, options={"steps": 50} if method == "rk4" else None)
        assert float((ys - exact).abs().max()) < tolerance, method
    ys = node_rl.odeint(lambda t, y: -y, y0, t, rtol=1e-8, atol=1e-10)
    assert float((ys - exact).abs().max()) < 1e-6
    print("solve (rk4, dopri5, radau5) and odeint against exp(-t)")


def check_commands(work: Path) -> None:
    run = work / "cartpole"
    _command("node_rl.ppo", "--env-id", "CartPole-v1", "--total-timesteps", "2048", "--run-dir", str(run),
             "--no-progress")
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "finished" and summary["total_timesteps"] == 2048, summary
    evaluated = _command("node_rl.evaluate", str(run), "--episodes", "2")
    assert "return" in evaluated.lower(), evaluated
    table = _command("node_rl.compare", "--runs", str(work), "--out", str(work / "table"), "--no-eval")
    assert "CartPole-v1" in table or any((work / "table").iterdir()), table
    listing = _command("node_rl.bench")
    assert "solvers" in listing and "stiff" in listing, listing
    print("python -m node_rl.ppo (2,048 steps of CartPole-v1), evaluate, compare --runs, bench")


def _command(module: str, *args: str) -> str:
    done = subprocess.run([sys.executable, "-m", module, *args], capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, f"python -m {module} {' '.join(args)}: {done.stdout[-2000:]}{done.stderr[-2000:]}"
    return done.stdout + done.stderr


if __name__ == "__main__":
    repo = Path(sys.argv[1]).resolve()
    check_installed_not_the_checkout(repo)
    check_every_module_imports()
    check_solves()
    check_commands(Path.cwd())
    print("all checks passed")
