"""``from node_rl import odeint`` costs little beyond torch: the backends (torchdiffeq, torchode, scipy), the
implicit methods and the RL side load only when a call needs them (solvers/builtin_methods.py), and the
registry lists and describes the same methods as when everything loaded at once. Each check runs in a fresh
process, since what a process has imported is the point."""

import json
import subprocess
import sys

HEAVY = ("gymnasium", "scipy", "torchode", "tensorboard", "torchdiffeq", "sympy")


def fresh(script: str) -> str:
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


LOADED = f"import sys; print(json.dumps([name for name in {HEAVY!r} if name in sys.modules]))"


def test_the_public_solver_names_import_no_backend_and_no_rl_side():
    out = fresh("import json\nfrom node_rl import odeint, odeint_adjoint, odeint_event, solve\n" + LOADED)
    assert json.loads(out) == []


def test_calls_served_in_house_load_nothing_more_and_a_backend_loads_on_its_first_use():
    script = (
        "import json, sys, torch\n"
        "from node_rl import odeint, solve\n"
        "f = lambda t, y: -y\n"
        "y0, t = torch.ones(3), torch.linspace(0, 1, 4)\n"
        "odeint(f, y0, t); odeint(f, y0, t, method='rk4', options={'step_size': 0.1})\n"
        "solve(f, y0, t, 'rk4'); solve(f, y0, t, 'dopri5'); solve(f, y0, t, 'backward_euler')\n"
        f"print(json.dumps([name for name in {HEAVY!r} if name in sys.modules]))\n"
        "solve(f, y0, t, 'torchode:tsit5')\n"
        "print(json.dumps(['torchode' in sys.modules, 'scipy' in sys.modules]))\n")
    served, after_torchode = out_lines = fresh(script).splitlines()
    assert json.loads(served) == [], out_lines
    assert json.loads(after_torchode) == [True, False]


def test_every_name_and_record_is_what_the_whole_registry_gives():
    """Each record asked for by name (its backend loading then) equals the record of the full listing, and
    every built-in name is declared before its backend loads, so that no user method can take one."""
    listing = json.loads(fresh(
        "import json\nfrom node_rl import solvers\n"
        "print(json.dumps({name: repr(solvers.info(name)) for name in solvers.available()}))"))
    assert {"rk4", "dopri5", "radau5", "torchdiffeq:dopri5", "torchode:tsit5", "scipy:BDF"} <= set(listing)
    script = (
        "import json\nfrom node_rl import solvers\nfrom node_rl.solvers import registry\n"
        f"names = {sorted(listing)!r}\n"
        "pending, eager = registry.pending(), set(registry._METHODS)\n"
        "undeclared = [n for n in names if n not in eager and not any(p.provides(n) for p in pending)]\n"
        "records = {name: repr(solvers.info(name)) for name in names}\n"
        "print(json.dumps([undeclared, records]))")
    undeclared, records = json.loads(fresh(script))
    assert undeclared == []
    assert records == listing


def test_a_user_method_cannot_take_a_built_in_name_before_its_backend_loads():
    script = (
        "import json\nfrom node_rl import solvers\n"
        "refused = []\n"
        "for name in ('radau5', 'backward_euler', 'torchode:dopri5', 'scipy:Radau', 'torchdiffeq:rk4', 'dopri8'):\n"
        "    try:\n"
        "        solvers.register(name, tableau=solvers.tableaux.RK4)\n"
        "    except ValueError as error:\n"
        "        refused.append('built-in' in str(error))\n"
        "print(json.dumps(refused))")
    assert json.loads(fresh(script)) == [True] * 6


def test_the_drop_in_binding_works_before_torchdiffeq_is_imported():
    """``sys.modules['torchdiffeq'] = node_rl`` before anything imported torchdiffeq: a call handed to
    torchdiffeq loads the real package under its own name and leaves the binding as it was."""
    script = (
        "import json, sys, torch, node_rl\n"
        "sys.modules['torchdiffeq'] = node_rl\n"
        "import torchdiffeq as td\n"
        "f = lambda t, y: -y\n"
        "y0, t = torch.ones(2, dtype=torch.float64), torch.tensor([0.0, 1.0], dtype=torch.float64)\n"
        "ys = [td.odeint(f, y0, t, method='dopri8'), node_rl.solve(f, y0, t, 'torchdiffeq:dopri5')]\n"
        "event_t, _ = td.odeint_event(f, y0, t[0], event_fn=lambda t, y: y[0] - 0.5)\n"
        "print(json.dumps([max(abs(y[-1, 0].item() - 0.36787944117144233) for y in ys), event_t.item(),\n"
        "                  sys.modules['torchdiffeq'] is node_rl]))")
    error, event_t, still_bound = json.loads(fresh(script))
    assert error < 1e-4 and abs(event_t - 0.6931471805599453) < 1e-4 and still_bound  # exp(-1); ln 2


def test_the_in_house_pairs_name_torchdiffeqs_own_counterparts():
    """adaptive_methods names each pair's torchdiffeq counterpart rather than looking it up (which would import
    torchdiffeq): the names are torchdiffeq's solvers of the same name, and tsit5 has none in 0.2.5."""
    from torchdiffeq._impl.odeint import SOLVERS

    from node_rl.solvers import adaptive_methods
    expected = {name: f"torchdiffeq:{name}" if name in SOLVERS else None for name in adaptive_methods.PAIRS}
    assert adaptive_methods.TORCHDIFFEQ_COUNTERPARTS == expected
