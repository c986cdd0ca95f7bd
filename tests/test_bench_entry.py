"""``python -m node_rl.bench``: one entry point that lists every benchmark and runs one by name."""

import subprocess
import sys


from node_rl.bench.__main__ import BENCHES, main


def run(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=120)


def test_the_list_names_every_bench_module_and_each_module_has_a_main(capsys):
    assert main([]) == 0
    listing = capsys.readouterr().out
    import importlib
    for name, (module, _) in BENCHES.items():
        assert f"  {name} " in listing, listing
        assert callable(importlib.import_module(module).main), module


def test_an_unknown_bench_is_a_one_line_error_listing_them(capsys):
    assert main(["stif"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no benchmark 'stif'" in err and "stiff" in err, err


def test_a_bench_runs_by_name_with_its_own_options_under_the_new_command():
    result = run("node_rl.bench", "stiff", "--help")
    assert result.returncode == 0, result.stderr
    assert result.stdout.startswith("usage: python -m node_rl.bench stiff"), result.stdout
    assert "--no-latent" in result.stdout
