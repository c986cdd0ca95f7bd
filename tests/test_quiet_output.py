"""Bench and training output is free of notices that mean nothing to a user, and real warnings still show.

Two such notices are dropped, narrowly: kineto's ``USDT ... profiler_start`` / ``profiler_stop``
lines around each profile in ``solvers.bench``, and MuJoCo's ``settotalmass is deprecated``
about gymnasium's own HalfCheetah model, printed on every env creation.
"""

import subprocess
import sys

from node_rl.ppo import envs
from node_rl.bench.solvers import PROFILER_NOTICE, profiler_notices_dropped


def output_of(*args) -> str:
    done = subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=600)
    assert done.returncode in (0, 1), done.stderr  # the bench exits 1 when a target row misses
    return done.stdout + done.stderr


def test_the_bench_prints_no_profiler_notices():
    # No spiral training (the profiler never runs in it): every profiled row runs.
    out = output_of("-m", "node_rl.bench.solvers", "--repeats", "1", "--inner", "1", "--spiral-iterations", "0")
    assert "backsolve gradient peak memory" in out  # the profiled rows ran
    assert "USDT" not in out and "profiler_start" not in out and "profiler_stop" not in out


def test_training_on_mujoco_prints_no_settotalmass_notice(tmp_path):
    out = output_of("-m", "node_rl.ppo", "--env-id", "HalfCheetah-v5", "--total-timesteps", "256", "--num-envs", "2",
                    "--num-steps", "64", "--num-minibatches", "2", "--update-epochs", "1", "--no-progress",
                    "--run-dir", str(tmp_path / "run"))
    assert "finished" in out
    assert "settotalmass" not in out


def test_other_mujoco_warnings_still_print(capsys):
    envs._print_unless_dropped("Nan, Inf or huge value in QACC at DOF 0. The simulation is unstable.")
    envs._print_unless_dropped("compiler attribute 'settotalmass' is deprecated and will be removed")
    err = capsys.readouterr().err
    assert "QACC" in err and "settotalmass" not in err


def test_other_stderr_lines_pass_the_profiler_filter(capfd):
    import os
    with profiler_notices_dropped():
        os.write(2, b"USDT:2026-12-18 03:58:04 19243:19243 SyncActivityProfilerHandler.cpp:52] profiler_start\n")
        os.write(2, b"a real warning\n")
    err = capfd.readouterr().err
    assert err == "a real warning\n"
    assert PROFILER_NOTICE.match("USDT:x] profiler_stop\n") and not PROFILER_NOTICE.match("USDT: something else\n")
