"""The GPU path: solvers, the latent block, PPO training and resume, trained policies and Ray grids on CUDA.

Marker ``cuda``: ``python -m pytest -m cuda`` runs only these. Every test is skipped, saying so, where
torch sees no CUDA device; the default run collects them and, on such a machine, skips them.

- ``node_rl.solve`` on CUDA tensors for each method family (in-house fixed step, torchdiffeq adaptive,
  torchode per-sample, in-house implicit adaptive and fixed step, scipy), in every adjoint mode it supports,
  against the analytic solution and gradients of ``dy/dt = -k (1 + t) y``; kvaerno5 matrix-free too
  (``options['jvp']``: Newton-Krylov, whose batched GMRES solves its least-squares problems with
  ``torch.linalg.lstsq``);
- ``LatentODEBlock`` on CUDA against the same block on the CPU, forward and backward;
- PPO (mlp and node) with ``device='cuda'``: two updates straight, and one update then ``--resume``;
- ``python -m node_rl.evaluate --device cuda`` (a subprocess), ``load_policy(run, device='cuda')`` and
  ``python -m node_rl.export RUN --onnx FILE`` (its ``main``, in-process) of a run trained on CUDA;
- ``python -m node_rl.compare --ray local --gpus-per-run 1`` on a grid of two tiny runs.

Dry run: ``NODE_RL_CUDA_TESTS_DEVICE=cpu python -m pytest -m cuda tests/test_cuda.py`` runs the same bodies
on the CPU (no skip), to check the tests themselves on a machine without a GPU. There the Ray test asks for
``--gpus-per-run 0`` (a run on a GPU is what it checks on CUDA; without one Ray would queue the runs forever).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

import node_rl
from node_rl import solvers
from node_rl.export import main as export_main
from node_rl.ppo import PPOConfig, train
from node_rl.ppo.checkpoint import load_checkpoint

from grid_helpers import start_driver
from ppo_helpers import TINY_CONFIG, read_summary, run_cli

DRY_RUN_VARIABLE = "NODE_RL_CUDA_TESTS_DEVICE"
_requested = os.environ.get(DRY_RUN_VARIABLE, "cuda")
if _requested not in ("cuda", "cpu"):
    raise ValueError(f"{DRY_RUN_VARIABLE}={_requested!r}: set it to 'cpu' to dry-run the CUDA tests on the CPU, "
                     "or leave it unset")
DEVICE = torch.device(_requested)
ON_CUDA = DEVICE.type == "cuda"
DEVICE_NAME = DEVICE.type  # what PPOConfig.device and --device take, and what summary.json records

pytestmark = [pytest.mark.cuda,
              pytest.mark.skipif(ON_CUDA and not torch.cuda.is_available(), reason="torch sees no CUDA device")]


def on_device(tensor: torch.Tensor) -> bool:
    return tensor.device.type == DEVICE.type


def cpu_generator(seed: int = 0) -> torch.Generator:
    """Random inputs are drawn on the CPU and moved: the same values whichever device the test runs on."""
    return torch.Generator().manual_seed(seed)


# -- node_rl.solve -----------------------------------------------------------------------------


class Decay(nn.Module):
    """``dy/dt = -k (1 + t) y`` with a rate per component: ``y(t) = y0 exp(-k s(t))``, ``s = t + t^2 / 2``.

    It reads ``t``, so a time on the wrong device shows (per-sample methods pass one per row, ``(B, 1)``)."""

    def __init__(self, rates: torch.Tensor):
        super().__init__()
        self.k = nn.Parameter(rates)

    def forward(self, t, y):
        return -self.k * (1 + t) * y


class DecayProblem:
    """A batch of 3 rows of 4 components on the test's device in float64, a loss ``sum(c * ys)`` over every
    output time, and the analytic solution and gradients of both."""

    def __init__(self):
        generator = cpu_generator()
        like = dict(dtype=torch.float64, device=DEVICE)
        self.t = torch.tensor([0.0, 0.4, 1.0], **like)
        self.y0 = torch.randn(3, 4, generator=generator, dtype=torch.float64).to(DEVICE).requires_grad_(True)
        self.field = Decay(torch.tensor([0.5, 1.0, 1.5, 2.0], **like))
        self.weights = torch.randn(3, 3, 4, generator=generator, dtype=torch.float64).to(DEVICE)
        with torch.no_grad():
            s = (self.t + self.t ** 2 / 2)[:, None, None]
            k = self.field.k
            self.exact = self.y0 * torch.exp(-k * s)
            self.grad_y0 = (self.weights * torch.exp(-k * s)).sum(0)
            self.grad_k = (self.weights * -s * self.exact).sum((0, 1))

    def loss(self, ys: torch.Tensor) -> torch.Tensor:
        return (self.weights * ys).sum()

    def check(self, ys: torch.Tensor, tolerance: float) -> None:
        """Values and gradients on the device, each within ``tolerance`` of its largest analytic entry."""
        assert ys.shape == (3, 3, 4) and ys.dtype == torch.float64 and on_device(ys), (ys.shape, ys.dtype, ys.device)
        self.loss(ys).backward()
        for name, value, exact in (("y", ys.detach(), self.exact), ("dL/dy0", self.y0.grad, self.grad_y0),
                                   ("dL/dk", self.field.k.grad, self.grad_k)):
            assert value is not None and on_device(value), (name, None if value is None else value.device)
            error = float((value - exact).abs().max() / exact.abs().max())
            assert error <= tolerance, f"{name}: relative error {error:.2e} > {tolerance:.0e}"


# method: (solve keywords, tolerance of values and gradients, relative to the largest analytic entry)
SOLVE_CASES = {
    "euler": (dict(options={"steps": 50}), 2e-2),  # in-house fixed step (measured: 7e-3 with backsolve)
    "rk4": (dict(options={"steps": 8}), 1e-4),  # (5e-6)
    "dopri5": (dict(rtol=1e-8, atol=1e-10), 1e-6),  # torchdiffeq adaptive (8e-9)
    "torchode:dopri5": (dict(rtol=1e-8, atol=1e-10), 1e-6),  # torchode, a step size per row (5e-9)
    "radau5": (dict(rtol=1e-6, atol=1e-8), 1e-4),  # in-house implicit, adaptive, per row (2e-9)
    "kvaerno5": (dict(rtol=1e-6, atol=1e-8), 1e-4),  # in-house ESDIRK (5e-6)
}
# The in-house fixed-step implicit methods, whatever they are: steps and tolerance by order (backward Euler,
# 25 steps: 7e-3; implicit midpoint, 8 steps: 7e-4).
FIXED_IMPLICIT = [name for name in solvers.available()
                  if solvers.info(name).implicit and not solvers.info(name).adaptive
                  and solvers.info(name).backend == "node_rl"]
for _name in FIXED_IMPLICIT:
    SOLVE_CASES[_name] = (dict(options={"steps": 25}), 3e-2) if solvers.info(_name).order == 1 else \
        (dict(options={"steps": 8}), 5e-3)


def test_there_is_a_fixed_step_implicit_method_to_test():
    assert FIXED_IMPLICIT, "no in-house fixed-step implicit method is registered"


@pytest.mark.parametrize("method,adjoint", [(method, adjoint) for method in SOLVE_CASES
                                            for adjoint in solvers.info(method).adjoint_modes],
                         ids=lambda value: str(value))
def test_solve_on_device_matches_the_analytic_solution_and_gradients(method, adjoint):
    keywords, tolerance = SOLVE_CASES[method]
    problem = DecayProblem()
    ys = node_rl.solve(problem.field, problem.y0, problem.t, method, adjoint=adjoint, **keywords)
    problem.check(ys, tolerance)


@pytest.mark.parametrize("adjoint", solvers.info("kvaerno5").adjoint_modes, ids=str)
def test_kvaerno5_matrix_free_newton_on_device(adjoint):
    """``options['jvp']``: the Newton systems (and the gradients' transposed ones) solved by batched GMRES, whose
    small least-squares problems go to ``torch.linalg.lstsq``; on CUDA its only driver (gels) assumes full rank,
    which a row whose Krylov space stops growing (a zero right-hand side: a row done before the others) lacks."""
    problem = DecayProblem()
    rates = problem.field.k.detach()
    ys = node_rl.solve(problem.field, problem.y0, problem.t, "kvaerno5", rtol=1e-6, atol=1e-8, adjoint=adjoint,
                       options={"jvp": lambda t, y, v: -rates * (1 + t) * v})
    problem.check(ys, 1e-4)


def test_scipy_bdf_backsolve_returns_to_the_device_with_gradients():
    """scipy:BDF integrates in numpy on the CPU: the results and gradients come back on the state's device."""
    problem = DecayProblem()
    ys, stats = node_rl.solve(problem.field, problem.y0, problem.t, "scipy:BDF", rtol=1e-7, atol=1e-9,
                              adjoint="backsolve", return_stats=True)
    assert stats.nfe > 0
    problem.check(ys, 1e-5)  # measured: 1.3e-7


def test_scipy_bdf_without_backsolve_is_refused_when_a_gradient_is_wanted_and_solves_otherwise():
    problem = DecayProblem()
    with pytest.raises(ValueError, match="adjoint='backsolve'"):
        node_rl.solve(problem.field, problem.y0, problem.t, "scipy:BDF")
    with pytest.raises(ValueError, match="does not support adjoint='checkpoint'"):
        node_rl.solve(problem.field, problem.y0, problem.t, "scipy:BDF", adjoint="checkpoint")
    with torch.no_grad():
        ys = node_rl.solve(problem.field, problem.y0, problem.t, "scipy:BDF", rtol=1e-7, atol=1e-9)
    assert on_device(ys) and ys.dtype == torch.float64
    torch.testing.assert_close(ys, problem.exact, rtol=0, atol=1e-5)


# -- LatentODEBlock ----------------------------------------------------------------------------

# The fixed-step cases in float32, as PPO runs them; the adaptive ones in float64 at tight tolerances, so that
# a step accepted on one device and rejected on the other cannot move the result beyond the comparison.
BLOCK_CASES = [("rk4", None, torch.float32), ("rk4", "backsolve", torch.float32),
               ("rk4", "checkpoint", torch.float32), ("dopri5", None, torch.float64),
               ("torchode:dopri5", "backsolve", torch.float64), ("radau5", None, torch.float64),
               ("kvaerno5", "checkpoint", torch.float64), ("scipy:BDF", "backsolve", torch.float64)]


@pytest.mark.parametrize("method,adjoint,dtype", BLOCK_CASES, ids=lambda value: str(value).replace("torch.", ""))
def test_latent_block_on_device_matches_the_cpu_block(method, adjoint, dtype):
    adaptive = solvers.info(method).adaptive
    controls = dict(rtol=1e-8, atol=1e-10) if adaptive else dict(steps=4)
    torch.manual_seed(0)
    cpu_block = node_rl.LatentODEBlock(5, 3, latent_dim=4, hidden=8, method=method, adjoint=adjoint,
                                       **controls).to(dtype)
    block = copy.deepcopy(cpu_block).to(DEVICE)
    generator = cpu_generator()
    x_cpu = torch.randn(6, 5, generator=generator, dtype=dtype).requires_grad_(True)
    x = x_cpu.detach().to(DEVICE).requires_grad_(True)
    weights = torch.randn(6, 3, generator=generator, dtype=dtype)
    tolerance = dict(rtol=1e-4, atol=1e-5) if dtype == torch.float32 else dict(rtol=1e-6, atol=1e-7)

    out_cpu, out = cpu_block(x_cpu), block(x)
    assert out.shape == (6, 3) and out.dtype == dtype and on_device(out)
    torch.testing.assert_close(out.detach().cpu(), out_cpu.detach(), **tolerance)
    assert block.nfe > 0 and math.isfinite(block.nfe)

    (out_cpu * weights).sum().backward()
    (out * weights.to(DEVICE)).sum().backward()
    assert x.grad is not None and on_device(x.grad)
    torch.testing.assert_close(x.grad.cpu(), x_cpu.grad, **tolerance)
    for (name, p_cpu), p in zip(cpu_block.named_parameters(), block.parameters()):
        assert p.grad is not None and on_device(p.grad), name
        torch.testing.assert_close(p.grad.cpu(), p_cpu.grad, **tolerance, msg=lambda text, name=name: f"{name}: {text}")

    if method == "rk4" and adjoint is None:  # the rollout's path: the block bound once, under inference mode
        with torch.inference_mode():
            rolled = block.bound()(x.detach())
        assert on_device(rolled)
        torch.testing.assert_close(rolled, out.detach(), rtol=0, atol=0)


# -- PPO ---------------------------------------------------------------------------------------

# Discrete and Box actions; 10-step episodes, so that truncations bootstrap from the critic on the device.
PPO_CASES = {"mlp-cartpole": dict(env_id="CartPole-v1", policy="mlp", max_episode_steps=10),
             "node-rk4-pendulum": dict(env_id="Pendulum-v1", policy="node", solver="rk4", max_episode_steps=10)}
BATCH = TINY_CONFIG["num_envs"] * TINY_CONFIG["num_steps"]


@pytest.mark.parametrize("case", sorted(PPO_CASES))
def test_ppo_on_device_trains_two_updates_and_resumes_where_it_stopped(tmp_path, case):
    config = PPOConfig(**TINY_CONFIG, **PPO_CASES[case], total_timesteps=2 * BATCH, device=DEVICE_NAME, seed=3,
                       checkpoint_every=100)
    straight_dir, split_dir = tmp_path / "straight", tmp_path / "split"
    straight = train(dataclasses.replace(config, run_dir=str(straight_dir)))
    assert straight["status"] == "finished" and straight["iterations"] == 2, straight
    assert straight["device"] == DEVICE_NAME and straight["episodes"] > 0, straight

    stopped = train(dataclasses.replace(config, run_dir=str(split_dir)), stop_after_iterations=1)
    assert stopped["status"] == "interrupted" and stopped["total_timesteps"] == BATCH, stopped
    middle = load_checkpoint(split_dir / "checkpoint.pt")
    assert ("cuda" in middle["rng"]) == ON_CUDA  # the CUDA generator's state is saved for the resume
    assert run_cli(["--resume", split_dir, "--device", DEVICE_NAME, "--no-progress"]) == 0
    resumed = read_summary(split_dir)
    assert resumed["status"] == "finished" and resumed["iterations"] == 2, resumed
    assert resumed["total_timesteps"] == 2 * BATCH and resumed["resumes"] == [BATCH], resumed
    assert resumed["device"] == DEVICE_NAME and resumed["episodes"] == straight["episodes"], resumed

    # The resumed run continued the same run: the second update moved the weights, to where the straight
    # run's moved them (bit for bit on the CPU; to rounding on CUDA, whose kernels promise no more).
    final, reference = load_checkpoint(split_dir / "checkpoint.pt"), load_checkpoint(straight_dir / "checkpoint.pt")
    assert any(not torch.equal(middle["model"][name], final["model"][name]) for name in final["model"])
    for name, tensor in final["model"].items():
        assert torch.isfinite(tensor).all(), name
        torch.testing.assert_close(tensor, reference["model"][name], rtol=1e-5, atol=1e-6,
                                   msg=lambda text, name=name: f"{name}: {text}")


# -- a trained run: evaluate, load_policy, export ----------------------------------------------


@pytest.fixture(scope="module")
def device_run(tmp_path_factory) -> Path:
    """A NODE-rk4 run on Pendulum-v1 (Box actions, observation normalization) trained on the device."""
    run_dir = tmp_path_factory.mktemp("device-run") / "run"
    summary = train(PPOConfig(**TINY_CONFIG, env_id="Pendulum-v1", policy="node", solver="rk4",
                              total_timesteps=2 * BATCH, device=DEVICE_NAME, run_dir=str(run_dir)))
    assert summary["status"] == "finished" and summary["device"] == DEVICE_NAME, summary
    return run_dir


def test_evaluate_cli_runs_a_device_trained_policy_on_the_device(device_run):
    done = subprocess.run([sys.executable, "-m", "node_rl.evaluate", str(device_run), "--episodes", "2",
                           "--deterministic", "--device", DEVICE_NAME], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["episodes"] == 2 and result["lengths"] == [200, 200], result  # Pendulum's own time limit
    assert all(math.isfinite(value) for value in result["returns"]), result
    assert result["mean_return"] == pytest.approx(np.mean(result["returns"]))


def observations(space, count: int) -> np.ndarray:
    space.seed(0)
    return np.stack([space.sample() for _ in range(count)]).astype(np.float64)


def test_load_policy_on_the_device_acts_as_on_the_cpu(device_run):
    policy = node_rl.load_policy(str(device_run), device=DEVICE_NAME)
    assert policy.device.type == DEVICE.type
    assert all(on_device(p) for p in policy.agent.parameters())
    cpu = node_rl.load_policy(str(device_run))
    rows = observations(policy.observation_space, 32)
    actions = policy.act(rows)
    assert actions.shape == (32, *policy.action_space.shape)
    np.testing.assert_allclose(actions, cpu.act(rows), rtol=0, atol=1e-5)
    assert policy.action_space.contains(policy.act(rows[0]))
    np.testing.assert_allclose(policy.value(rows), cpu.value(rows), rtol=1e-5, atol=1e-5)
    assert isinstance(policy.value(rows[0]), float)
    # Sampled on the device from the policy's own generator, which seed() restarts; the caller's stays as it was.
    callers = torch.get_rng_state(), torch.cuda.get_rng_state() if ON_CUDA else None
    policy.seed(7)
    sampled = policy.act(rows, deterministic=False)
    policy.seed(7)
    np.testing.assert_array_equal(policy.act(rows, deterministic=False), sampled)
    assert torch.equal(torch.get_rng_state(), callers[0])
    assert not ON_CUDA or torch.equal(torch.cuda.get_rng_state(), callers[1])
    space = policy.action_space
    assert np.all(sampled >= space.low) and np.all(sampled <= space.high)  # clipped to the bounds
    assert not np.array_equal(sampled, actions)


def test_onnx_export_of_a_device_trained_run_matches_the_device_policy(device_run, tmp_path):
    onnxruntime = pytest.importorskip("onnxruntime", reason="the onnx extra (pip install 'node-rl[onnx]') is "
                                                            "not installed")
    onnx_file = tmp_path / "policy.onnx"
    assert export_main([str(device_run), "--onnx", str(onnx_file)]) == 0  # python -m node_rl.export RUN --onnx FILE
    session = onnxruntime.InferenceSession(str(onnx_file), providers=["CPUExecutionProvider"])
    policy = node_rl.load_policy(str(device_run), device=DEVICE_NAME)
    rows = observations(policy.observation_space, 16)
    (exported,) = session.run(None, {"obs": rows.astype(np.float32)})
    expected = policy.act(rows.astype(np.float32))
    np.testing.assert_allclose(exported.astype(np.float64), expected.astype(np.float64), rtol=0, atol=1e-5)


# -- compare on Ray ----------------------------------------------------------------------------

GRID_STEPS = 2048  # two updates of the classic preset's 8 x 128 steps
RAY_TIMEOUT_S = 300
NO_GPU_WARNING = "GPUs, and the cluster has"  # RayPool's warning: the runs would wait for GPUs forever


def test_compare_on_ray_local_trains_each_run_on_a_gpu(tmp_path):
    """``--ray local`` starts a Ray instance on this machine, with token authentication on (a token of its own in
    RAY_AUTH_TOKEN) and on the loopback address; each run is a Ray task that asks for a GPU and so trains on
    cuda. Dry run: no GPU asked for, the runs train on the CPU."""
    pytest.importorskip("ray", reason="the ray extra is not installed (pip install 'node-rl[ray]')")
    gpus = "1" if ON_CUDA else "0"
    out, log = tmp_path / "grid", tmp_path / "driver.log"
    ray_temp = tempfile.mkdtemp(prefix="nrl-ray-", dir="/tmp")  # Ray's socket paths must stay short
    env = {"RAY_AUTH_TOKEN": secrets.token_hex(32), "RAY_USAGE_STATS_ENABLED": "0", "RAY_TMPDIR": ray_temp,
           # Ray's single-machine mode (its default on macOS and Windows): every Ray server listens on 127.0.0.1
           # only, not on every interface (ray.init turns a node IP of 127.0.0.1 into the machine's address).
           "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    args = ["--env-id", "CartPole-v1", "--models", "ppo", "node-rk4", "--seeds", "1", "--total-timesteps",
            GRID_STEPS, "--ray", "local", "--gpus-per-run", gpus, "--no-progress", "--out", out]
    driver = start_driver(args, log, env)
    try:
        deadline = time.monotonic() + RAY_TIMEOUT_S
        while driver.poll() is None:
            text = log.read_text()
            assert NO_GPU_WARNING not in text, f"Ray found no GPU on this machine:\n{text}"
            assert time.monotonic() < deadline, f"the driver ran past {RAY_TIMEOUT_S} s:\n{text}"
            time.sleep(0.5)
    finally:
        # Whatever is left of the session this test started (the driver and the Ray processes it spawned).
        try:
            os.killpg(driver.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        driver.wait()
        shutil.rmtree(ray_temp, ignore_errors=True)
    output = log.read_text()
    assert driver.returncode == 0, output
    for model in ("ppo", "node-rk4"):
        folder = out / "CartPole-v1" / model / "seed-1"
        summary = read_summary(folder)
        assert summary["status"] == "finished" and summary["total_timesteps"] == GRID_STEPS, summary
        assert summary["device"] == DEVICE_NAME, summary
        assert json.loads((folder / "worker.json").read_text())["attempt"] == 1
    table = (out / "table.md").read_text()  # each run evaluated on the driver's CPU from its device checkpoint
    assert "| CartPole-v1 | ppo | 1 |" in table and "| CartPole-v1 | node-rk4 | 1 |" in table, table
