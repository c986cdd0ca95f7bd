"""``node_rl.compare`` against stale and broken inputs: evaluations of runs extended since, corrupt
summary.json files, rows mixing budgets, event files of an earlier failed run, bad folders under
``--runs``, and a grid with a bad cell that must be refused before anything trains."""

import hashlib
import json

from node_rl.compare import read_run, run_grid

from ppo_helpers import TINY_CONFIG

BATCH = TINY_CONFIG["num_envs"] * TINY_CONFIG["num_steps"]
TINY_OVERRIDES = {k: v for k, v in TINY_CONFIG.items() if k != "progress"}


def tiny_grid(out, steps, env_ids=("CartPole-v1",), models=("ppo",), seeds=(1,), log=None):
    lines = []
    folders = run_grid(list(env_ids), list(models), list(seeds), out, steps, progress=False,
                       overrides=TINY_OVERRIDES, log=lines.append if log is None else log)
    return folders, lines


def sha256(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# -- stale evaluations ------------------------------------------------------------------------

def test_a_run_extended_since_its_evaluation_is_evaluated_again(tmp_path):
    (folder,), _ = tiny_grid(tmp_path, BATCH)
    read_run(folder)
    cache = folder / "evaluation.json"
    evaluation = json.loads(cache.read_text())
    assert evaluation["checkpoint_sha256"] == sha256(folder / "checkpoint.pt") and evaluation["steps"] == BATCH
    # A marker planted in the cache shows when it is reused: while the checkpoint is the same, it is...
    cache.write_text(json.dumps({**evaluation, "mean_return": -12345.0}))
    assert read_run(folder).eval_return == -12345.0
    # ...but once the grid has extended the run, the table gets a new evaluation of the new policy.
    tiny_grid(tmp_path, 2 * BATCH)
    extended = read_run(folder)
    evaluation = json.loads(cache.read_text())
    assert extended.steps == 2 * BATCH and extended.eval_return != -12345.0
    assert extended.eval_return == evaluation["mean_return"]
    assert evaluation["checkpoint_sha256"] == sha256(folder / "checkpoint.pt") and evaluation["steps"] == 2 * BATCH
