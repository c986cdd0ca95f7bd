"""Grids over any training setting: ``--set KEY=VALUE`` for every model, and variants ``NAME@KEY=VALUE,...``
with settings of their own, whose name is their identity (folder, table row, resume, copies)."""

import csv
import json
import shutil

import pytest

from node_rl.compare.__main__ import main
from node_rl.compare.plan import plan_grid
from node_rl.compare.run_records import read_run
from node_rl.compare.variants import canonical, parse_model
from node_rl.ppo import BadRequest

STEPS = 1024  # two updates of 4 envs x 128 steps (the classic preset with --set num_envs=4): a run of seconds
GRID = ["--env-id", "CartPole-v1", "--seeds", "1", "--total-timesteps", str(STEPS), "--no-progress", "--no-eval"]
VARIANT = "node-rk4@ode_steps=2"


def test_a_variant_has_one_name_whatever_its_spelling():
    assert canonical(["ppo", "node-rk4@latent-dim=32,hidden=128", "node-rk4@learning_rate=1e-3,anneal_lr=no"]) == [
        "ppo", "node-rk4@hidden=128,latent_dim=32", "node-rk4@learning_rate=0.001,anneal_lr=false"]
    variant = parse_model("node-rk4@ode_steps=4")
    assert variant.run_settings() == {"policy": "node", "solver": "rk4", "ode_steps": 4,
                                      "variant": "node-rk4@ode_steps=4"}
    assert parse_model("ppo").run_settings()["variant"] is None


@pytest.mark.parametrize("model, message", [
    ("node-rk4@", "has no settings after '@'"),
    ("node-rk4@ode_step=4", "unknown setting 'ode_step'; did you mean ode_steps?"),
    ("node-rk4@ode_steps", "expected KEY=VALUE"),
    ("node-rk4@ode_steps=many", "ode_steps: expected int or none, got 'many'"),
    ("node-rk4@seed=3", "seed is the grid's to set: use --seeds"),
    ("node-rk4@solver=euler", "the model name"),
    ("node-rk4@vector=async", "cannot make a variant; give it to the whole grid with --set"),
    ("node-rk4@hidden=1,hidden=2", "hidden is set more than once"),
    ("lstm@hidden=1", "unknown model 'lstm'"),
])
def test_a_bad_variant_is_refused_saying_what_is_allowed(model, message):
    with pytest.raises(BadRequest, match=message.replace("?", r"\?").replace("(", r"\(").replace(")", r"\)")):
        parse_model(model)


def test_the_plan_gives_each_model_its_settings_and_set_to_every_model_that_reads_it(tmp_path):
    runs = plan_grid(["CartPole-v1"], ["ppo", "node-rk4", "node-rk4@latent_dim=8,hidden=32"], [1], tmp_path, STEPS,
                     overrides={"latent_dim": 12, "learning_rate": 1e-3})
    by_model = {run.model: run for run in runs}
    assert list(by_model) == ["ppo", "node-rk4", "node-rk4@hidden=32,latent_dim=8"]
    ppo, node, variant = (by_model[name].config for name in by_model)
    assert (ppo.learning_rate, node.learning_rate, variant.learning_rate) == (1e-3, 1e-3, 1e-3)
    assert ppo.latent_dim == 16 and node.latent_dim == 12  # a NODE setting skips the MLP baseline
    assert (variant.latent_dim, variant.hidden, variant.variant) == (8, 32, "node-rk4@hidden=32,latent_dim=8")
    assert by_model["node-rk4@hidden=32,latent_dim=8"].folder == (
        tmp_path / "CartPole-v1" / "node-rk4@hidden=32,latent_dim=8" / "seed-1")
    # What a resume checks the run's own settings against: the variant's too.
    assert by_model["node-rk4@hidden=32,latent_dim=8"].task().resume_overrides()["latent_dim"] == 8


def test_grid_settings_are_checked_up_front_with_each_cell_named(tmp_path):
    with pytest.raises(BadRequest, match="CartPole-v1 ppo@latent_dim=8: --latent-dim only appl\\w+ to --policy node"):
        plan_grid(["CartPole-v1"], ["node-rk4", "ppo@latent_dim=8"], [1], tmp_path, STEPS)
    with pytest.raises(BadRequest, match="CartPole-v1 node-rk4@learning_rate=-1.0: --learning-rate must be a positive"):
        plan_grid(["CartPole-v1"], ["node-rk4@learning_rate=-1"], [1], tmp_path, STEPS)
    with pytest.raises(BadRequest, match="--set latent_dim only applies to NODE models"):
        plan_grid(["CartPole-v1"], ["ppo"], [1], tmp_path, STEPS, overrides={"latent_dim": 8})
    with pytest.raises(BadRequest, match="--models gives node-rk4@hidden=32 more than once"):
        plan_grid(["CartPole-v1"], ["node-rk4@hidden=32", "node-rk4@hidden=0032"], [1], tmp_path, STEPS)
    assert not any(tmp_path.iterdir())


def test_set_is_refused_with_runs_and_for_fields_the_grid_owns(tmp_path, capsys):
    assert main(["--runs", str(tmp_path), "--set", "hidden=8"]) == 2
    assert "--set sets up a grid to train, but --runs only tabulates" in capsys.readouterr().err
    assert main([*GRID, "--models", "ppo", "--set", "torch_threads=2", "--out", str(tmp_path)]) == 2
    assert "--set: torch_threads is the grid's to set: use --torch-threads" in capsys.readouterr().err


@pytest.fixture(scope="module")
def ablation(tmp_path_factory):
    out = tmp_path_factory.mktemp("ablation")
    assert main([*GRID, "--models", "ppo", VARIANT, "--set", "num_envs=4", "--out", str(out)]) == 0
    return out


def test_a_variant_trains_in_its_own_folder_and_has_its_own_row(ablation):
    folder = ablation / "CartPole-v1" / VARIANT / "seed-1"
    config = json.loads((folder / "config.json").read_text())
    assert (config["variant"], config["ode_steps"], config["num_envs"]) == (VARIANT, 2, 4)
    assert json.loads((ablation / "CartPole-v1" / "ppo" / "seed-1" / "config.json").read_text())["num_envs"] == 4
    with (ablation / "table.csv").open() as stream:
        rows = {row["model"]: row for row in csv.DictReader(stream)}
    assert set(rows) == {"ppo", VARIANT}
    assert rows[VARIANT]["delta_norm_mean"] != ""  # against the ppo row
    assert read_run(folder, evaluate=False).model == VARIANT


def test_the_same_grid_reads_its_runs_and_another_setting_is_refused_up_front(ablation, capsys):
    folder = ablation / "CartPole-v1" / VARIANT / "seed-1"
    before = (folder / "summary.json").stat().st_mtime_ns
    assert main([*GRID, "--models", "ppo", "node-rk4@ode-steps=2", "--set", "num_envs=4", "--out", str(ablation)]) == 0
    assert (folder / "summary.json").stat().st_mtime_ns == before  # read, not trained again
    capsys.readouterr()
    assert main([*GRID, "--models", "ppo", VARIANT, "--out", str(ablation)]) == 2
    err = capsys.readouterr().err
    assert "holds a run trained with num_envs=4, but this grid asks for num_envs=8" in err
    assert (folder / "summary.json").stat().st_mtime_ns == before


def test_copies_of_a_variant_count_once_and_an_edited_name_is_refused(ablation, tmp_path, capsys):
    copy = tmp_path / "copy"
    shutil.copytree(ablation / "CartPole-v1", copy / "CartPole-v1")
    assert main(["--runs", str(ablation), str(copy), "--out", str(tmp_path / "table"), "--no-eval"]) == 0
    assert "is a copy of the run in" in capsys.readouterr().err
    config_path = copy / "CartPole-v1" / VARIANT / "seed-1" / "config.json"
    config = json.loads(config_path.read_text())
    config_path.write_text(json.dumps({**config, "variant": "node-rk4@ode_steps=3"}))
    with pytest.raises(BadRequest, match=r"'variant' 'node-rk4@ode_steps=3' does not match the run's own settings "
                                         r"\(the run has ode_steps=2\)"):
        read_run(config_path.parent, evaluate=False)
