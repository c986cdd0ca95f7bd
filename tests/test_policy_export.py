"""load_policy and python -m node_rl.export: a trained policy outside the trainer.

Two tiny runs (a few thousand steps): an MLP on CartPole-v1 (Discrete actions) and a
NODE-rk4 on Pendulum-v1 (Box actions). For each:
- ``load_policy(...).act`` equals the action ``evaluate --deterministic`` takes, on
  1,000 observations recorded from evaluate's own episodes;
- the ONNX export, run by onnxruntime, matches ``act`` to 1e-5 for batches of 1 and 64.
"""

import numpy as np
import pytest
import node_rl
import node_rl.evaluate as evaluation
from node_rl.export import main as export_main
from node_rl.ppo.envs import make_env

from ppo_helpers import run_cli

onnxruntime = pytest.importorskip("onnxruntime", reason="the onnx extra (pip install 'node-rl[onnx]') is not installed")

RUNS = {"mlp": ("CartPole-v1", "mlp"), "node-rk4": ("Pendulum-v1", "node", "rk4")}
RECORDED = 1000


def train(run_dir, env_id, policy, solver=None, steps=2048):
    solver_args = [] if solver is None else ["--solver", solver]
    assert run_cli(["--env-id", env_id, "--policy", policy, *solver_args, "--num-envs", 2, "--num-steps", 64,
                    "--num-minibatches", 2, "--update-epochs", 2, "--total-timesteps", steps, "--no-progress",
                    "--run-dir", run_dir]) == 0
    return run_dir


@pytest.fixture(scope="module", params=sorted(RUNS))
def trained(request, tmp_path_factory):
    run_dir = train(tmp_path_factory.mktemp(request.param) / "run", *RUNS[request.param])
    return run_dir, recorded_evaluation(run_dir)


class Recording:
    """Wraps evaluate's environment: every observation the policy saw, and the action it sent."""

    def __init__(self, env, log):
        self.env, self.log, self.obs = env, log, None

    def reset(self, **kwargs):
        self.obs, info = self.env.reset(**kwargs)
        return self.obs, info

    def step(self, action):
        self.log.append((self.obs, np.array(action, copy=True)))
        self.obs, *rest = self.env.step(action)
        return (self.obs, *rest)

    def __getattr__(self, name):
        return getattr(self.env, name)


def recorded_evaluation(run_dir):
    log = []
    original = evaluation.make_env
    evaluation.make_env = lambda *args, **kwargs: Recording(original(*args, **kwargs), log)
    try:
        episodes = 1
        while len(log) < RECORDED:
            log.clear()
            evaluation.evaluate(str(run_dir), episodes=episodes, deterministic=True)
            episodes *= 2
    finally:
        evaluation.make_env = original
    return log[:RECORDED]


def test_act_takes_evaluates_deterministic_actions(trained):
    run_dir, log = trained
    policy = node_rl.load_policy(str(run_dir))
    observations = np.stack([obs for obs, _ in log])
    expected = np.stack([action for _, action in log])
    one_by_one = np.stack([policy.act(obs) for obs in observations])
    np.testing.assert_array_equal(one_by_one, expected)
    # The whole batch at once: the same up to float32 rounding (a batch's matmul kernels sum in another order).
    np.testing.assert_allclose(policy.act(observations), expected, rtol=0, atol=1e-6)
    if policy.config.policy == "node":  # Box actions come back clipped to the space
        space = policy.action_space
        assert np.all(expected >= space.low) and np.all(expected <= space.high)
    values = policy.value(observations[:5])
    assert values.shape == (5,) and np.all(np.isfinite(values))
    assert isinstance(policy.value(observations[0]), float)


def test_onnx_export_matches_act(trained, tmp_path, capsys):
    run_dir, log = trained
    policy = node_rl.load_policy(str(run_dir))
    onnx_file = tmp_path / "policy.onnx"
    assert export_main([str(run_dir), "--onnx", str(onnx_file)]) == 0
    out = capsys.readouterr()
    assert out.out.startswith(f"wrote {onnx_file}") and "onnxruntime agrees" in out.out
    assert out.err == ""  # the exporter's own notices stay out of a user's terminal
    session = onnxruntime.InferenceSession(str(onnx_file), providers=["CPUExecutionProvider"])
    observations = np.stack([obs for obs, _ in log]).astype(np.float32)
    for batch in (1, 64):
        rows = observations[:batch]
        expected = policy.act(rows)
        (exported,) = session.run(None, {"obs": rows})
        assert exported.shape == expected.shape
        np.testing.assert_allclose(exported.astype(np.float64), expected.astype(np.float64), rtol=0, atol=1e-5)


def test_adaptive_solvers_are_refused_with_a_hint(tmp_path, capsys):
    run_dir = train(tmp_path / "dopri5", "Pendulum-v1", "node", "dopri5", steps=128)
    assert export_main([str(run_dir), "--onnx", str(tmp_path / "policy.onnx")]) == 2
    message = capsys.readouterr().err.strip()
    assert len(message.splitlines()) == 1
    assert "dopri5 is adaptive" in message and "--solver rk4" in message
    assert not (tmp_path / "policy.onnx").exists()


def test_bad_run_folders_are_clear_errors(tmp_path, trained):
    with pytest.raises(ValueError, match="nowhere does not exist"):
        node_rl.load_policy(str(tmp_path / "nowhere"))
    with pytest.raises(ValueError, match="not a run folder"):
        node_rl.load_policy(str(tmp_path))
    run_dir, _ = trained
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "config.json").write_text((run_dir / "config.json").read_text())
    (broken / "checkpoint.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="checkpoint"):
        node_rl.load_policy(str(broken))
    policy = node_rl.load_policy(str(run_dir))
    with pytest.raises(ValueError, match="does not fit"):
        policy.act(np.zeros(7))


def test_observation_shapes_of_the_environment_itself(trained):
    run_dir, _ = trained
    policy = node_rl.load_policy(str(run_dir))
    env = make_env(policy.config.env_id)
    obs, _ = env.reset(seed=0)
    action = policy.act(obs)
    assert policy.action_space.contains(action)
    env.close()


def test_the_guides_control_loop_runs(trained):
    """docs/ppo.md's control loop, on a run trained here: the block's own set-up (training a 2,048-step run
    for it to load, so that the block runs as written) is left out, and the loop itself is a dozen lines."""
    from pathlib import Path
    import re
    run_dir, _ = trained
    guide = (Path(__file__).resolve().parents[1] / "docs" / "ppo.md").read_text()
    section = guide.split("## Using a trained policy", 1)[1].split("\n## ", 1)[0]
    (block,) = re.findall(r"```python\n(.*?)```", section, re.S)
    set_up = ("train(", "from node_rl.ppo import")
    loop = "\n".join(line for line in block.splitlines()
                     if line.strip() and not line.lstrip().startswith("#") and not line.startswith(set_up))
    named = re.search(r'load_policy\("([^"]+)"\)', loop).group(1)
    assert len(loop.splitlines()) <= 12
    exec(compile(loop.replace(named, str(run_dir)), "docs/ppo.md", "exec"), {})
