"""Issue 38, items 4 and 5: sizes and counts too large for this machine, and variant names too long for its
file system, are refused in one line before any run folder is made or network built, by
``python -m node_rl.ppo``, ``compare --set`` and compare's variants alike; the paper's settings still pass."""

import dataclasses
from pathlib import Path

import pytest

from node_rl.compare.__main__ import main as compare_main
from node_rl.compare import plan
from node_rl.compare.variants import parse_model
from node_rl.ppo import BadRequest, PPOConfig, checks, size_bounds
from node_rl.ppo.memory_estimate import NETWORKS, Sizes, parts
from node_rl.ppo.size_bounds import check_fits, check_sizes, machine_memory, shapes_of, size_text

from ppo_helpers import TINY, run_cli, stderr_lines

PPO_PREFIX = "python -m node_rl.ppo: error: "
COMPARE_PREFIX = "python -m node_rl.compare: error: "
TINY_SET = ["num_envs=2", "num_steps=16", "num_minibatches=2", "update_epochs=1"]
# A variant of every setting a node-rk4 run learns with, with values as long as a float's repr gets: 561 bytes
# of folder name, more than any common file system's 255.
LONG_VARIANT = (
    "node-rk4@num_envs=2,num_steps=16,num_minibatches=2,update_epochs=1,hidden=64,latent_dim=16,ode_hidden=64,"
    "ode_steps=1,ode_t1=1.0000000000000002,learning_rate=0.00030000000000000003,gamma=0.98999999999999999,"
    "gae_lambda=0.94999999999999996,clip_coef=0.20000000000000001,ent_coef=0.010000000000000002,"
    "vf_coef=0.50000000000000011,max_grad_norm=0.50000000000000011,observation_clip=10.000000000000002,"
    "reward_clip=10.000000000000002,target_kl=0.015000000000000001,anneal_lr=true,norm_adv=true,clip_vloss=true,"
    "normalize_observation=true,normalize_reward=true,separate_torsos=false,preset=classic,max_episode_steps=500")


def one_error_line(capsys, prefix: str) -> str:
    lines = stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1, lines
    assert lines[0].startswith(prefix), lines[0]
    return lines[0]


def ppo_refuses(tmp_path, capsys, flags) -> str:
    run_dir = tmp_path / "run"
    argv = ["--env-id", "CartPole-v1", *TINY, "--total-timesteps", 64, "--run-dir", run_dir, *flags]
    assert run_cli(argv) == 2
    assert not run_dir.exists()  # refused before the run folder was made
    return one_error_line(capsys, PPO_PREFIX)


def compare_refuses(tmp_path, capsys, models, extra=(), seeds=("1",)) -> str:
    out = tmp_path / "grid"
    argv = ["--env-id", "CartPole-v1", "--models", *models, "--seeds", *seeds, "--total-timesteps", "64",
            "--no-progress", "--no-eval", "--set", *TINY_SET, "--out", str(out), *extra]
    assert compare_main(argv) == 2
    assert not out.exists()  # no run folder, no table: nothing was trained or written
    return one_error_line(capsys, COMPARE_PREFIX)


@pytest.fixture
def no_network_built(monkeypatch):
    """Building networks of a size past this machine fails the test: it must be refused before they are built
    (the grid's other cells build theirs as usual)."""
    build = checks.build_agent

    def build_agent(config, *spaces):
        sizes = (config.hidden, config.latent_dim, config.ode_hidden, config.ode_steps or 1, config.num_steps)
        assert max(sizes) <= 10**6, f"the networks were built for {config}, which must be refused first"
        return build(config, *spaces)
    monkeypatch.setattr(checks, "build_agent", build_agent)


# -- item 4: sizes past this machine, from python -m node_rl.ppo ---------------------------------------

@pytest.mark.parametrize("flags, said", [
    (["--ode-steps", "1e20"], "--ode-steps 100,000,000,000,000,000,000 would take about"),
    (["--ode-steps", "1e18"], "--ode-steps 1,000,000,000,000,000,000 would take about"),
    (["--hidden", "1e12"], "--hidden 1,000,000,000,000 would take about"),
    (["--policy", "mlp", "--hidden", "1e12"], "--hidden 1,000,000,000,000 would take about 26.5 YiB for the "
                                              "networks and their optimizer state"),
    (["--latent-dim", "1e9"], "--latent-dim 1,000,000,000 would take about"),
    (["--ode-hidden", "1e9"], "--ode-hidden 1,000,000,000 would take about"),
    (["--num-steps", "1e11", "--total-timesteps", "1e12"], "--num-steps 100,000,000,000 would take about"),
    (["--update-epochs", "1e20"], "--update-epochs 100,000,000,000,000,000,000 would take about"),
])
def test_a_size_past_this_machine_is_one_line_naming_the_bound_and_the_memory(tmp_path, capsys, no_network_built,
                                                                             flags, said):
    line = ppo_refuses(tmp_path, capsys, flags)
    assert said in line and f"more than this machine's {size_text(machine_memory())} of memory" in line, line
    assert "; at most " in line, line


def test_ode_steps_are_bounded_by_their_cap_where_memory_would_hold_them(tmp_path, capsys, no_network_built):
    line = ppo_refuses(tmp_path, capsys, ["--ode-steps", "1e20"])
    assert "at most 10,000 is allowed (the most ODE steps a forward pass may take; the paper takes 1 to 16)" in line
    line = ppo_refuses(tmp_path, capsys, ["--ode-steps", "20000", "--adjoint", "backsolve"])
    assert line == (PPO_PREFIX + "--ode-steps must be at most 10,000 (the most ODE steps a forward pass may take; "
                    "the paper takes 1 to 16); got 20,000")


@pytest.mark.parametrize("flags, said", [
    (["--torch-threads", "1e20"], "--torch-threads must be at most 1,024 (more threads than any machine has cores); "
                                  "got 100,000,000,000,000,000,000"),
    (["--seed", "1e30"], "--seed must be at most 9,223,372,036,854,775,807 (torch and NumPy keep seeds in 64 bits); "
                         "got 1,000,000,000,000,000,000,000,000,000,000"),
    (["--max-episode-steps", "1e20"], "--max-episode-steps must be at most 1,000,000,000,000"),
    (["--checkpoint-every", "1e20"], "--checkpoint-every must be at most 1,000,000,000,000"),
    (["--num-envs", "5000", "--total-timesteps", "1e6"], "--num-envs must be at most 4,096"),
    (["--total-timesteps", "1e13"], "--total-timesteps must be at most 1,000,000,000,000"),
])
def test_a_count_past_its_cap_is_one_line(tmp_path, capsys, no_network_built, flags, said):
    assert said in ppo_refuses(tmp_path, capsys, flags)


def test_the_bound_named_is_the_most_that_fits():
    """On a machine of 64 MiB: the refusal's "at most N fits" is exact (N passes, N + 1 does not)."""
    config, observation_space, action_space = checks.checked(PPOConfig(env_id="CartPole-v1", policy="mlp"))
    shapes = shapes_of(config, observation_space, action_space)
    memory = 64 * 2**20
    with pytest.raises(BadRequest, match="at most ([0-9,]+) fits") as refused:
        check_fits(dataclasses.replace(config, hidden=4096), shapes, memory, explicit={"hidden"})
    most = int(refused.value.args[0].rsplit("at most ", 1)[1].split(" ")[0].replace(",", ""))
    check_fits(dataclasses.replace(config, hidden=most), shapes, memory, explicit={"hidden"})
    with pytest.raises(BadRequest, match=f"--hidden {most + 1:,} would take about"):
        check_fits(dataclasses.replace(config, hidden=most + 1), shapes, memory, explicit={"hidden"})


def test_the_setting_blamed_is_one_the_user_gave():
    """ode_hidden 1e6 with latent_dim 1e6: both are too large; the one given is the one named."""
    config, observation_space, action_space = checks.checked(PPOConfig(env_id="CartPole-v1"))
    shapes = shapes_of(config, observation_space, action_space)
    huge = dataclasses.replace(config, ode_hidden=10**6, latent_dim=10**6)
    for given in ("ode_hidden", "latent_dim"):
        with pytest.raises(BadRequest, match=f"^--{given.replace('_', '-')} 1,000,000 would take"):
            check_fits(huge, shapes, 2**34, explicit={given})


def test_this_machines_memory_has_a_fallback(monkeypatch):
    def no_sysconf(name):
        raise ValueError(name)
    machine_memory.cache_clear()
    monkeypatch.setattr(size_bounds.os, "sysconf", no_sysconf)
    try:
        assert machine_memory() == size_bounds.FALLBACK_MEMORY
    finally:
        machine_memory.cache_clear()


# -- item 4: the same bounds through compare's --set and variants ---------------------------------------

@pytest.mark.parametrize("models, extra, seeds, said", [
    (["node-rk4@ode_steps=1e20"], [], ["1"], "CartPole-v1 node-rk4@ode_steps=100000000000000000000: "
                                      "--ode-steps 100,000,000,000,000,000,000 would take about"),
    (["ppo", "node-rk4@hidden=1e12"], [], ["1"], "CartPole-v1 node-rk4@hidden=1000000000000: "
                                          "--hidden 1,000,000,000,000 would take about"),
    (["ppo"], ["--set", "hidden=1e12"], ["1"], "CartPole-v1 ppo: --hidden 1,000,000,000,000 would take about"),
    (["node-rk4"], ["--set", "ode_steps=1e18"], ["1"], "CartPole-v1 node-rk4: --ode-steps 1,000,000,000,000,000,000 "
                                                "would take about"),
    (["ppo"], ["--torch-threads", "100000"], ["1"], "CartPole-v1 ppo: --torch-threads must be at most 1,024"),
    (["ppo"], [], ["1", str(10**30)], "--seeds must be at most 9,223,372,036,854,775,807"),
])
def test_compare_bounds_every_cell_before_anything_trains(tmp_path, capsys, no_network_built, models, extra, seeds,
                                                          said):
    line = compare_refuses(tmp_path, capsys, models, extra, seeds)
    assert said in line, line


# -- item 5: a variant whose folder name the file system cannot hold --------------------------------------

def test_a_variant_too_long_for_a_folder_name_is_refused_before_ppo_trains(tmp_path, capsys):
    name = parse_model(LONG_VARIANT).name
    assert len(name) == 561
    line = compare_refuses(tmp_path, capsys, ["ppo", LONG_VARIANT])
    assert line.startswith(COMPARE_PREFIX + f"CartPole-v1 {name[:57]}...: the variant's folder name would be 561 "
                                            f"bytes long, more than the 255 that a file name may have under --out "
                                            f"{tmp_path / 'grid'}; give the variant fewer settings"), line


def test_the_file_name_limit_is_the_file_systems_with_a_fallback(tmp_path, monkeypatch):
    assert plan.name_max(tmp_path / "not" / "made" / "yet") == 255  # asked of the folder that exists
    assert not (tmp_path / "not").exists()

    def no_pathconf(path, name):
        raise OSError(name)
    monkeypatch.setattr(plan.os, "pathconf", no_pathconf)
    assert plan.name_max(tmp_path) == plan.DEFAULT_NAME_MAX


def test_the_limit_counts_the_folder_names_bytes():
    """255 bytes pass, 256 do not; a character of two bytes counts twice (the limit is the file system's)."""
    prefix = "node-rk4@adjoint="
    plan.check_folder_names(["CartPole-v1"], [prefix + "a" * (255 - len(prefix))], [1], Path("."))
    for too_long, size in ((prefix + "a" * (256 - len(prefix)), 256), (prefix + "é" * 120, len(prefix) + 240)):
        with pytest.raises(BadRequest, match=f"the variant's folder name would be {size} bytes long, more than "
                                             "the 255"):
            plan.check_folder_names(["CartPole-v1"], [too_long], [1], Path("."))


# -- the paper's settings still pass --------------------------------------------------------------------

@pytest.mark.parametrize("ode_steps", [1, 2, 4, 8, 16])
def test_the_paper_settings_pass_and_take_a_few_mebibytes(ode_steps):
    pytest.importorskip("mujoco")
    for policy in ("node", "mlp"):
        config = PPOConfig(env_id="Humanoid-v5", policy=policy, hidden=64,
                           ode_steps=ode_steps if policy == "node" else None)
        config, observation_space, action_space = checks.checked(config)
        assert config.preset == "mujoco" and config.batch_size == 2048
        estimate = parts(Sizes.of(config), shapes_of(config, observation_space, action_space))
        assert sum(estimate.values()) < 16 * 2**20, estimate  # any machine holds them
        assert estimate[NETWORKS] < 2**20
        check_sizes(config, observation_space, action_space, memory=2**30)  # a machine of 1 GiB


def test_a_tiny_run_at_larger_sizes_still_trains(tmp_path):
    run_dir = tmp_path / "run"
    assert run_cli(["--env-id", "CartPole-v1", *TINY, "--total-timesteps", 32, "--hidden", 256, "--ode-steps", 16,
                    "--run-dir", run_dir]) == 0
    assert (run_dir / "summary.json").is_file()
