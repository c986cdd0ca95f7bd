"""``python -m node_rl.compare --ray HOST:PORT`` on a real two-node Ray cluster on the loopback address.

The cluster is a head started with ``ray start --head --num-cpus 1`` and a second node joined with
``ray start --address``, both with a token of their own (Ray's token authentication stays on). Each
``ray start`` runs in a session of its own, and the teardown stops those two sessions' processes only,
never ``ray stop`` (which would stop every Ray process on the machine).
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import pytest

pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'node-rl[ray]')")

from grid_helpers import (GRID_ARGS, MODELS, SEEDS, STEPS, final_returns, finish, kill9, run_folder, start_driver,  # noqa: E402
                          summary, wait_for, worker_after_first_checkpoint)
from test_compare_parallel import table_returns  # noqa: E402

RAY = str(Path(sys.executable).with_name("ray"))
START_TIMEOUT_S = 120


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def ray_start(args, env, log: Path) -> int:
    """Runs ``ray start ARGS`` in a new session; returns the session's id, which its daemons keep."""
    with open(log, "a") as stream:
        starter = subprocess.Popen([RAY, "start", *args], stdout=stream, stderr=subprocess.STDOUT, env=env,
                                   start_new_session=True)
        try:
            status = starter.wait(timeout=START_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            stop_session(starter.pid)
            raise AssertionError(f"ray start {' '.join(args)} ran past {START_TIMEOUT_S} s:\n"
                                 f"{log.read_text()}") from None
    if status != 0:
        stop_session(starter.pid)
        raise AssertionError(f"ray start {' '.join(args)} failed ({status}):\n{log.read_text()}")
    return starter.pid


def session_alive(session: int) -> bool:
    try:
        os.killpg(session, 0)
        return True
    except ProcessLookupError:
        return False


def stop_session(session: int) -> None:
    """SIGTERM to the processes that one ``ray start`` left, then SIGKILL to any that remain after 5 s."""
    for sig, grace_s in ((signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
        try:
            os.killpg(session, sig)
        except ProcessLookupError:
            return
        deadline = time.monotonic() + grace_s
        while session_alive(session) and time.monotonic() < deadline:
            time.sleep(0.2)


@dataclass
class Cluster:
    address: str
    env: dict  # what a driver needs in its environment: the token
    head_session: int
    node_session: int  # the second node's processes (its raylet and the workers it started)


@pytest.fixture(scope="module")
def cluster():
    """A two-node cluster: a head and a second node, one CPU each. The test that kills the second node
    comes last in this module."""
    temp = tempfile.mkdtemp(prefix="nrl-ray-", dir="/tmp")  # Ray's socket paths must stay short
    env = {**os.environ, "RAY_AUTH_TOKEN": secrets.token_hex(32), "RAY_USAGE_STATS_ENABLED": "0"}
    port = free_port()
    address = f"127.0.0.1:{port}"
    log = Path(temp) / "ray-start.log"
    sessions = []
    try:
        sessions.append(ray_start(["--head", "--node-ip-address", "127.0.0.1", "--port", str(port), "--num-cpus", "1",
                                   "--include-dashboard", "false", "--temp-dir", temp, "--disable-usage-stats"],
                                  env, log))
        sessions.append(ray_start(["--address", address, "--node-ip-address", "127.0.0.1", "--num-cpus", "1",
                                   "--disable-usage-stats"], env, log))
        yield Cluster(address, {"RAY_AUTH_TOKEN": env["RAY_AUTH_TOKEN"], "RAY_USAGE_STATS_ENABLED": "0"}, *sessions)
    finally:
        for session in reversed(sessions):
            stop_session(session)
        shutil.rmtree(temp, ignore_errors=True)


def test_a_grid_on_two_ray_nodes_matches_the_serial_grid_and_survives_a_killed_worker(cluster, serial_grid, tmp_path):
    out, log = tmp_path / "grid", tmp_path / "driver.log"
    driver = start_driver([*GRID_ARGS, "--ray", cluster.address, "--out", out], log, cluster.env)
    victim = run_folder(out, "ppo", 1)
    kill9(wait_for(lambda: worker_after_first_checkpoint(victim), 180, "the first checkpoint of ppo seed 1"))
    output = finish(driver, log)
    assert driver.returncode == 0, output
    # Every run finished, each with the final return of the same run trained serially: the table is the same.
    assert final_returns(out) == final_returns(serial_grid)
    assert table_returns(out) == table_returns(serial_grid)
    # The killed run was retried and continued from its checkpoint, not from step 0.
    assert "Acrobot-v1 ppo seed 1: its Ray worker died" in output and "retry 1 of 2" in output, output
    resumed = summary(out, "ppo", 1)
    assert len(resumed["resumes"]) == 1 and 0 < resumed["resumes"][0] < STEPS, resumed
    assert f"Acrobot-v1 ppo seed 1: resumed from step {resumed['resumes'][0]:,}" in output, output
    assert output.count(" started in ") == 4 and output.count(" resumed from step ") == 1, output


def test_an_address_with_no_cluster_is_a_one_line_error_at_once(tmp_path, capsys):  # no cluster needed
    from node_rl.compare.__main__ import main
    base = ["--env-id", "CartPole-v1", "--models", "ppo", "--seeds", "1", "--total-timesteps", "1024"]
    assert main([*base, "--ray", "127.0.0.1:1", "--out", str(tmp_path / "grid")]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("python -m node_rl.compare")]
    assert len(err) == 1 and "--ray 127.0.0.1:1: cannot connect to a Ray cluster" in err[0], err
    assert not (tmp_path / "grid").exists()


def worker_on(folder: Path, session: int):
    """The pid of the worker training ``folder`` once it has a checkpoint, if that worker is in ``session``."""
    pid = worker_after_first_checkpoint(folder)
    try:
        return pid if pid is not None and os.getsid(pid) == session else None
    except ProcessLookupError:
        return None


def test_a_run_on_a_node_that_leaves_the_cluster_is_retried_on_the_others(cluster, serial_grid, tmp_path):
    """Last in the module: the second node does not come back."""
    out, log = tmp_path / "grid", tmp_path / "driver.log"
    driver = start_driver([*GRID_ARGS, "--ray", cluster.address, "--out", out], log, cluster.env)
    folders = {(model, seed): run_folder(out, model, seed) for model in MODELS for seed in SEEDS}
    victim = wait_for(lambda: next((key for key, folder in folders.items()
                                    if worker_on(folder, cluster.node_session)), None),
                      180, "a checkpoint of a run on the second node")
    os.killpg(cluster.node_session, signal.SIGKILL)  # the node's raylet and its workers, at once
    output = finish(driver, log)
    assert driver.returncode == 0, output
    model, seed = victim
    assert f"Acrobot-v1 {model} seed {seed}: its Ray worker died (NodeDiedError" in output, output
    resumed = summary(out, model, seed)
    assert len(resumed["resumes"]) == 1 and 0 < resumed["resumes"][0] < STEPS, resumed
    assert final_returns(out) == final_returns(serial_grid)
