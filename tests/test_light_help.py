"""``python -m node_rl.ppo --help``, ``python -m node_rl.compare --help`` and ``import node_rl`` load no
torch, gymnasium or TensorBoard (seconds of imports that printing the flags does not need), while every
public name still imports. Each check runs
in a fresh interpreter: this one has imported everything long ago."""

import subprocess
import sys

HEAVY = ("torch", "gymnasium", "tensorboard", "node_rl.solvers", "node_rl.ppo.trainer")


def run_python(*args: str) -> subprocess.CompletedProcess:
    done = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    return done


def loaded_after(code: str) -> list[str]:
    """The modules of HEAVY that ``code`` leaves imported."""
    report = f"import sys; print(sorted(name for name in {HEAVY!r} if name in sys.modules))"
    return eval(run_python("-c", f"{code}; {report}").stdout.strip().splitlines()[-1])


def test_building_the_ppo_command_line_imports_nothing_heavy():
    assert loaded_after("from node_rl.ppo.__main__ import parser; parser().format_help()") == []
    assert loaded_after("import node_rl, node_rl.ppo; node_rl.ppo.PPOConfig(); node_rl.__version__") == []


def help_and_imports(module: str) -> tuple[str, set]:
    """``python -m MODULE --help``'s output, and the modules it imported (from ``-X importtime``'s log)."""
    done = run_python("-X", "importtime", "-m", module, "--help")
    imported = {line.rsplit("|", 1)[-1].strip() for line in done.stderr.splitlines() if line.startswith("import time")}
    return done.stdout, imported


def test_ppo_help_prints_every_flag_without_importing_torch():
    shown, imported = help_and_imports("node_rl.ppo")
    assert "--total-timesteps" in shown and "--track" in shown
    assert "node_rl.ppo.config" in imported  # the import log is read right
    assert not imported & {"torch", "gymnasium", "tensorboard"}, sorted(imported & set(HEAVY))


def test_compare_help_prints_every_flag_without_importing_torch():
    """compare's modules read run records (provenance among them), which needs no torch until a run is read."""
    shown, imported = help_and_imports("node_rl.compare")
    assert "--runs" in shown and "--set" in shown
    assert "node_rl.ppo.provenance" in imported  # the import log is read right
    # gymnasium stays (compare checks env ids up front, from its registry; about 0.1 s); torch is seconds
    assert not imported & {"torch", "tensorboard", "node_rl.solvers"}, sorted(imported & set(HEAVY))


def test_every_public_name_still_imports():
    code = ("import node_rl; from node_rl import LatentODEBlock, Policy, SolverError, load_policy, odeint, "
            "odeint_adjoint, odeint_event, solve; from node_rl.ppo import BadRequest, PAPER_BUDGETS, PRESETS, "
            "PPOConfig, TrainingStopped, resumed_config, train; import node_rl.ppo as ppo; "
            "assert set(node_rl.__all__) <= set(dir(node_rl)) and set(ppo.__all__) <= set(dir(ppo)); "
            "assert callable(train) and callable(solve) and node_rl.solve is solve; print('ok')")
    assert run_python("-c", code).stdout.strip() == "ok"
    # every lazily loaded public name resolves to its module (a merged module must take its names along)
    resolve = ("import node_rl, node_rl.ppo, node_rl.compare; "
               "[getattr(package, name) for package in (node_rl, node_rl.ppo, node_rl.compare) "
               "for name in package.__all__]; print('ok')")
    assert run_python("-c", resolve).stdout.strip() == "ok"
    # ``node_rl.solvers`` as an attribute of a bare ``import node_rl``, as when the solvers loaded eagerly
    assert "rk4" in run_python("-c", "import node_rl; print(node_rl.solvers.available())").stdout
